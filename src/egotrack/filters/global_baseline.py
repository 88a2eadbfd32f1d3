"""The global-frame baseline of eq_target_dyn_global: target and ego estimated jointly over ground.

The joint state is (target CTRA, ego CTRA), 12 components over ground; proprioceptive sensors
see the ego half, the relative position measurement r(psi_ego) (p_t - p_ego) sees both. Without
GPS the ego's position and heading are unobservable, so the joint covariance — the target's
global position included — grows without bound, while the relative models' covariance stays
bounded on the same data (tests/test_global_baseline.py, `egotrack observability`). This is the
paper's argument for relative coordinates.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import sympy as sp

from ..defaults import PAPER_CTRA_NOISE
from ..sensors import Sensor, compile_sensor, diagonal_covariance
from ..symbolic.coordinates import rotation
from ..symbolic.models import CTRA, GlobalModel, Layout
from .ekf import ExtendedKalmanFilter, global_ekf


@cache
def pair_model() -> GlobalModel:
    """The joint (target CTRA, ego CTRA) model over ground, built on first use (its SymPy solution
    is a tenth of a second that an import should not pay)."""
    xt, nt = CTRA.symbols("_t")
    xe, ne = CTRA.symbols("_ego")
    t = sp.Symbol("t", positive=True)
    field = [*CTRA.field(xt, nt), *CTRA.field(xe, ne)]
    solution = [*CTRA.solution(xt, t, nt), *CTRA.solution(xe, t, ne)]
    return GlobalModel.from_expressions(
        "ctra_target_and_ego", [*xt, *xe], [*nt, *ne], field, solution=solution, time=t, layout=Layout("custom"),
        angular_noises=[nt[0], ne[0]], description="target CTRA and ego CTRA over ground, jointly")


def joint_sensor(position_sigma, ego_sensor: Sensor) -> Sensor:
    """Relative position of the target plus the ego's proprioceptive channels, on the joint state;
    ``position_sigma`` (m): one value for x and y, or two."""
    sig = [float(position_sigma)] * 2 if np.ndim(position_sigma) == 0 else [float(s) for s in position_sigma]
    x = [sp.Symbol(n, real=True) for n in pair_model().state_names]
    xt, xe = sp.Matrix(x[:6]), sp.Matrix(x[6:])
    p = rotation(xe[2]) * (xt[0:2, :] - xe[0:2, :])
    _, _, _, w, v, a = xe
    channels = {"yaw_rate": w, "speed": v, "longitudinal_acceleration": a, "lateral_acceleration": v * w}
    names = ["x", "y", *ego_sensor.component_names]
    exprs = [*p, *(channels[c] for c in ego_sensor.component_names)]
    R = np.zeros((len(names), len(names)))
    R[:2, :2] = diagonal_covariance("position_sigma", sig)
    R[2:, 2:] = ego_sensor.R
    return compile_sensor("joint_global", names, exprs, x, [], R, state_space=pair_model().key())


def joint_global_ekf(V_target=None, V_ego=None) -> ExtendedKalmanFilter:
    """EKF over (target, ego) in global coordinates; V_* default to the paper's diag(PAPER_CTRA_NOISE)."""
    vt = np.diag(PAPER_CTRA_NOISE) if V_target is None else np.asarray(V_target, float)
    ve = np.diag(PAPER_CTRA_NOISE) if V_ego is None else np.asarray(V_ego, float)
    return global_ekf(pair_model(), np.block([[vt, np.zeros((2, 2))], [np.zeros((2, 2)), ve]]))
