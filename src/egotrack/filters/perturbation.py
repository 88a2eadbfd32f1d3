"""White perturbations of global states after each step, in a relative model's coordinates.

The study's reference trajectories add white noise to the heading of the target and of the ego
after every step (section "Simulation setup": "noise was added to the psi component"); the
paper's filters do not model it. A perturbation ``delta ~ N(0, W)`` of global state components
of the target (``p_t``) and of the ego (``p_ego``), applied after the step, moves the relative
state by the conjugation through the coordinate map m (eq_general_relative_state)

    xi_rel' = m(p_t(m^-1(xi_rel; ego), delta_t); ego(p_ego(xi_ego, delta_ego))),

and to first order ``xi_rel' = xi_rel + Gamma delta`` with ``Gamma = d xi_rel' / d delta`` at
``delta = 0``, derived symbolically from the model's own map and compiled with
:mod:`egotrack.codegen`. :class:`PerturbationNoise` adds ``Gamma W Gamma^T``, evaluated at the
predicted mean and the predicted ego state, to a filter's Q through
``RelativeProcess(extra_noise=...)``: a *matched* filter (docs/bounds.md).

What can be perturbed, per vehicle, by name:

* ``"heading"`` — a rotation of the vehicle's motion about its reference point by delta: for a
  heading-type model (CTRA, CTRV) ``psi += delta``; for a Cartesian chain (white-noise jerk) every
  derivative block (velocity, acceleration, ...) is rotated by delta, which is exactly what a
  CTRA heading perturbation does to the velocity and acceleration over ground;
* any component of the vehicle's global state by its name (``"v"``, ``"psi_dot"``, ``"x_dot"``, ...):
  ``component += delta``.

Several perturbations of one vehicle are applied one after the other; to first order (all that
Gamma keeps) the order does not matter.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from functools import cache

import numpy as np
import sympy as sp

from .. import validation as check
from ..codegen.generate import cached_functions, kernel
from ..compiled.global_model import GlobalTransition
from ..compiled.relative import RelativeModel
from ..errors import InputError, ModelError
from ..symbolic.models import GlobalModel

#: The name of the rotation of a vehicle's motion (see the module docstring).
HEADING = "heading"


def rotate_motion(model: GlobalModel, x: sp.Matrix, angle: sp.Expr) -> sp.Matrix:
    """The state *x* of *model* with its motion rotated by *angle* about its reference point.

    Raises
    ------
    ModelError
        For a model whose layout is neither heading-type nor a Cartesian chain.
    """
    out = sp.Matrix(x)
    if model.layout.kind == "heading":  # (x, y, psi, ...): the rest is invariant under rotation
        out[2] = out[2] + angle
        return out
    if model.layout.kind == "cartesian":
        c, s = sp.cos(angle), sp.sin(angle)
        for block in range(1, model.layout.order):
            u, w = out[2 * block], out[2 * block + 1]
            out[2 * block], out[2 * block + 1] = c * u - s * w, s * u + c * w
        return out
    raise ModelError(f"model {model.name!r} (layout {model.layout.kind}): a heading perturbation needs a "
                     "heading-type model or a Cartesian chain; perturb a state component by name instead")


def _perturb(model: GlobalModel, x: sp.Matrix, name: str, delta: sp.Symbol) -> sp.Matrix:
    if name == HEADING:
        return rotate_motion(model, x, delta)
    out = sp.Matrix(x)
    out[model.state_names.index(name)] += delta
    return out


def _check_names(who: str, model: GlobalModel, spec: Mapping[str, float] | None) -> list[tuple[str, float]]:
    if spec is None:
        return []
    if not isinstance(spec, Mapping):
        raise InputError(f"{who}: expected a mapping of perturbed components to variances, got {type(spec).__name__}")
    allowed = (HEADING, *model.state_names)
    out = []
    for name, var in spec.items():
        if name not in allowed:
            raise InputError(f"{who}: {model.name!r} has no component {name!r}; perturb one of {', '.join(allowed)}")
        v = check.number(f"{who}[{name!r}]", var)
        if not np.isfinite(v) or v < 0:
            raise InputError(f"{who}: the variance of {name!r} must be finite and >= 0, got {var!r}")
        out.append((name, v))
    return out


class PerturbationNoise:
    """The process noise of white global perturbations after each step, for one relative model.

    Parameters
    ----------
    model : RelativeModel
        The compiled relative model whose coordinates the perturbation is mapped into.
    target, ego : mapping of str to float, optional
        Perturbed components of the target's and of the ego's global state (``"heading"`` or a
        state name, see the module docstring) and their variances (rad^2, or the component's
        unit squared), applied after every step.

    Raises
    ------
    InputError
        For an unknown component name or a negative or non-finite variance.
    ModelError
        For a heading perturbation of a model that has no heading or Cartesian layout.

    Examples
    --------
    The study's heading perturbation (sigma = 8e-4 rad on both vehicles) for model C, plugged
    into its filter:

    >>> import numpy as np, egotrack as et
    >>> from egotrack.filters import ExtendedKalmanFilter, RelativeProcess
    >>> from egotrack.filters.perturbation import PerturbationNoise
    >>> model = et.relative_model("C")
    >>> noise = PerturbationNoise(model, target={"heading": 8e-4**2}, ego={"heading": 8e-4**2})
    >>> ekf = ExtendedKalmanFilter(RelativeProcess(model, np.diag([1.0, 25, 1, 25]), extra_noise=noise))
    """

    def __init__(self, model: RelativeModel, *, target: Mapping[str, float] | None = None,
                 ego: Mapping[str, float] | None = None):
        if not isinstance(model, RelativeModel):
            raise InputError(f"model: expected a RelativeModel, got {type(model).__name__}")
        dyn = model.dynamics
        self.model = model
        parts = [("target", *p) for p in _check_names("target", dyn.target, target)]
        parts += [("ego", *p) for p in _check_names("ego", dyn.ego, ego)]
        if not parts:
            raise InputError("PerturbationNoise: nothing is perturbed; give target= and/or ego= components")
        #: ``"target:heading"``, ``"ego:v"``, ... in the order of the columns of Gamma.
        self.names = tuple(f"{who}:{name}" for who, name, _ in parts)
        #: W, the (diagonal) covariance of the perturbations.
        self.W = np.diag([v for _, _, v in parts])
        spec = [(who, name) for who, name, _ in parts]
        # dyn.key carries the generator fingerprint, and this file is one of the generator sources
        key = "perturbation-" + hashlib.sha256(
            "\n".join([dyn.key("exact"), repr(spec)]).encode()).hexdigest()[:20]
        fns = cached_functions(key, lambda: self._build(spec), ("perturb", "gamma"), backend=model.backend)
        self._perturb, self._gamma = fns["perturb"], fns["gamma"]
        self._ego = _ego_transition(dyn.ego, model.backend)

    def _build(self, spec: list[tuple[str, str]]) -> list:
        dyn = self.model.dynamics
        deltas = [sp.Symbol(f"delta_{i}", real=True) for i in range(len(spec))]
        xt = dyn.coordinates.inverse(dyn.target, dyn.state, dyn.ego.kinematics(dyn.ego_state))
        xe = sp.Matrix(dyn.ego_state)
        for (who, name), d in zip(spec, deltas, strict=True):
            if who == "target":
                xt = _perturb(dyn.target, xt, name, d)
            else:
                xe = _perturb(dyn.ego, xe, name, d)
        moved = dyn.coordinates.forward(dyn.target, xt, dyn.ego.kinematics(xe))
        gamma = moved.jacobian(sp.Matrix(deltas)).xreplace(dict.fromkeys(deltas, 0))
        inputs = [("xr", list(dyn.state)), ("xe", list(dyn.ego_state))]
        return [kernel("perturb", [*inputs, ("d", deltas)], [("F", moved)]), kernel("gamma", inputs, [("G", gamma)])]

    @property
    def n_perturbations(self) -> int:
        return len(self.names)

    def _args(self, x_rel, x_ego):
        xr = check.batch("x_rel", x_rel, self.model.n)
        return xr, check.batch("x_ego", x_ego, self.model.n_ego, xr.shape[0])

    def apply(self, x_rel, x_ego, delta) -> np.ndarray:
        """The relative state (N, n) after the perturbations *delta* (N, n_perturbations) of the
        target and ego at *x_rel*, *x_ego* (exact, not linearised)."""
        xr, xe = self._args(x_rel, x_ego)
        d = check.batch("delta", delta, self.n_perturbations, xr.shape[0])
        return self._perturb(xr, xe, d)[0]

    def jacobian(self, x_rel, x_ego) -> np.ndarray:
        """Gamma = d xi_rel' / d delta at delta = 0, shape (N, n, n_perturbations)."""
        return self._gamma(*self._args(x_rel, x_ego))[0].reshape(-1, self.model.n, self.n_perturbations)

    def covariance(self, x_rel, x_ego) -> np.ndarray:
        """Gamma W Gamma^T at *x_rel*, *x_ego*, shape (N, n, n)."""
        g = self.jacobian(x_rel, x_ego)
        return g @ self.W @ np.swapaxes(g, 1, 2)

    def __call__(self, x: np.ndarray, x_ego: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """The ``extra_noise`` hook of :class:`~egotrack.filters.RelativeProcess`: Gamma W Gamma^T
        at the end of the step (the predicted mean and ego state), where the perturbation acts.
        The arrays are the filter's, already validated."""
        x1 = self.model.kernels.mean(x, x_ego, dt)[0]
        xe1 = self._ego.kernels.transition(x_ego, dt, np.zeros((x_ego.shape[0], self._ego.n_noise)))[0]
        g = self._gamma(x1, xe1)[0].reshape(-1, self.model.n, self.n_perturbations)
        return g @ self.W @ np.swapaxes(g, 1, 2)


@cache
def _ego_transition(model: GlobalModel, backend: str) -> GlobalTransition:
    """The ego's compiled model, built once per process (its construction hashes the model)."""
    return GlobalTransition(model, backend)


def heading_perturbation(model: RelativeModel, variance: float) -> PerturbationNoise:
    """The study's perturbation: white noise of *variance* (rad^2) on the heading of the target
    and of the ego after every step (``Scenario.heading_perturbation_std_rad`` squared)."""
    return PerturbationNoise(model, target={HEADING: variance}, ego={HEADING: variance})


__all__ = ["HEADING", "PerturbationNoise", "heading_perturbation", "rotate_motion"]
