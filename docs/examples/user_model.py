"""Bring your own vehicle model: a unicycle whose speed relaxes to a cruise speed.

Run it with ``python docs/examples/user_model.py``; ``tests/test_docs.py`` runs it too.
The model goes through the same pipeline as the paper's: derivation of the relative field
(eq_cont_dynamics), the field with the ego trajectory inserted (eq_cont_dynamics_general), and
a compiled discrete transition with Jacobians for an EKF.
"""

import numpy as np
import sympy as sp

import egotrack as et

# 1. The global model: state (x, y, psi, v), noise (w_psi: yaw rate, w_v: speed disturbance).
x, y, psi, v = sp.symbols("x y psi v", real=True)
w_psi, w_v = sp.symbols("w_psi w_v", real=True)
tau, v_cruise = sp.Integer(5), sp.Integer(25)
unicycle = et.GlobalModel.from_expressions(
    "unicycle",
    states=[x, y, psi, v],
    noises=[w_psi, w_v],
    field=[v * sp.cos(psi), v * sp.sin(psi), w_psi, (v_cruise - v) / tau + w_v],
    layout=et.Layout("heading"),  # starts with (x, y, psi): the mixed CTRA map can act on it
)

# 2. Relative dynamics against the paper's CTRA ego, in mixed CTRA coordinates.
dyn = et.derive(target=unicycle, ego="ctra", coordinates="mixed_ctra")
print("relative state:", dyn.state_names)
for name, component in zip(dyn.state_names, dyn.field_general, strict=True):
    print(f"  d/dt {name} = {component}")

# 3. Compiled: the discrete transition (no closed form given, so a Lie series of order 6)
#    with Jacobians, batched over targets.
model = et.RelativeModel(dyn)
x_rel = np.array([[20.0, 3.0, 0.1, 20.0], [-8.0, 1.5, 3.0, 12.0]])
x_ego = np.array([[0.0, 0.0, 0.5, 0.1, 15.0, 0.0]] * 2)
F, A, B, G = model.linearize(x_rel, x_ego, 0.04)
print("predicted:", np.round(F, 4))
print("A[0] diagonal:", np.round(np.diagonal(A[0]), 6))
assert np.allclose(F[:, 3], 25 - (25 - x_rel[:, 3]) * np.exp(-0.04 / 5), rtol=1e-12)
