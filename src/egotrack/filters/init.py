"""Track initialisation from the first measurement(s).

* :func:`initialize_paper` — the paper's: the measured entries (relative x, y) from the first
  measurement, every unmeasured entry zero. The paper gives no initial covariance; egotrack uses
  R for the measured entries and the standard deviations of :data:`UNMEASURED_SIGMA` (chosen to
  cover road traffic: over-ground speeds up to ~30 m/s, accelerations ~5 m/s^2) for the others.
* :func:`initialize_two_point` — what a user would pick: velocity by differencing two
  position measurements, converted into the model's coordinates with the ego's motion
  (pure relative: as measured; mixed: over ground, in ego axes, adding back the ego velocity
  and the frame rotation; mixed CTRA: speed and relative heading of that over-ground velocity),
  with covariances propagated from R to first order.
"""

from __future__ import annotations

import numpy as np

from .. import validation as check
from ..compiled.relative import RelativeModel
from ..errors import InputError, ModelError
from .core import Gaussian

#: Initial standard deviations of unmeasured components, by state name.
UNMEASURED_SIGMA = {
    "x_dot": 30.0, "y_dot": 30.0, "x_ddot": 5.0, "y_ddot": 5.0,
    "psi_rel": np.pi, "psi_dot": 0.5, "v": 30.0, "a": 5.0,
}


def _position_only(model: RelativeModel, z, R, name: str = "z") -> tuple[np.ndarray, np.ndarray]:
    z = check.batch(name, z, 2)
    R = check.covariance("R", R, 2, 1, definite=True)[0]
    return z, R


def initialize_paper(model: RelativeModel, z, R) -> Gaussian:
    """x from the first relative position z (N, 2), every other entry zero."""
    z, R = _position_only(model, z, R)
    n = z.shape[0]
    x = np.zeros((n, model.n))
    x[:, :2] = z
    P = np.zeros((n, model.n, model.n))
    P[:, :2, :2] = R
    for i, name in enumerate(model.state_names[2:], start=2):
        P[:, i, i] = UNMEASURED_SIGMA.get(name, 10.0) ** 2
    return Gaussian(x, P)


def initialize_two_point(model: RelativeModel, z0, z1, dt: float, x_ego, R) -> Gaussian:
    """Initialise at the time of ``z1`` from two relative positions ``dt`` apart; ``x_ego`` is
    the ego estimate (N, 6) at that time (yaw rate and speed are used)."""
    z0, R = _position_only(model, z0, R, "z0")
    z1, _ = _position_only(model, z1, R, "z1")
    if z0.shape != z1.shape:
        raise InputError(f"z0, z1: expected the same shape (one row per track), got {z0.shape} and {z1.shape}")
    if np.ndim(dt) != 0 or not np.isfinite(dt) or not dt > 0:
        raise InputError(f"dt: expected one finite step > 0 s, got {dt!r}")
    n = z1.shape[0]
    xe = check.batch("x_ego", x_ego, model.n_ego, n)
    w, v_e = xe[:, 3], xe[:, 4]
    v_rel = (z1 - z0) / dt  # d/dt of the ego-frame position: the pure relative velocity
    cov_p, cov_v, cov_pv = R, 2 * R / dt**2, R / dt  # cov(p1), cov(v_rel), cov(p1, v_rel)
    frame = model.dynamics.frame.name
    x = np.zeros((n, model.n))
    P = np.zeros((n, model.n, model.n))
    x[:, :2], P[:, :2, :2] = z1, cov_p
    # Over-ground velocity in ego axes: v_rel - omega J p + (v_ego, 0), J = [[0, 1], [-1, 0]].
    v_g = v_rel - w[:, None] * np.column_stack([z1[:, 1], -z1[:, 0]]) + np.column_stack([v_e, np.zeros(n)])
    if frame == "pure_relative":
        vel, J = v_rel, np.broadcast_to(np.eye(2), (n, 2, 2))
    elif frame == "mixed":
        vel, J = v_g, np.broadcast_to(np.eye(2), (n, 2, 2))
    elif frame == "mixed_ctra":
        speed = np.hypot(v_g[:, 0], v_g[:, 1])
        heading = np.arctan2(v_g[:, 1], v_g[:, 0])
        vel = np.column_stack([heading, speed])
        s = np.maximum(speed, 1e-3)
        J = np.stack([np.column_stack([-v_g[:, 1] / s**2, v_g[:, 0] / s**2]),
                      np.column_stack([v_g[:, 0] / s, v_g[:, 1] / s])], axis=1)
    else:
        raise ModelError(f"two-point initialisation knows the paper's maps, not {frame!r}")
    # cov of velocity-like entries, ignoring the (small) dependence through p1 in the omega term
    idx = [model.state_names.index(nm) for nm in (("psi_rel", "v") if frame == "mixed_ctra" else ("x_dot", "y_dot"))]
    x[:, idx] = vel
    P[:, np.ix_(idx, idx)[0], np.ix_(idx, idx)[1]] = J @ cov_v @ np.swapaxes(J, 1, 2)
    P[:, :2, idx] = cov_pv @ np.swapaxes(J, 1, 2)
    P[:, idx, :2] = np.swapaxes(P[:, :2, idx], 1, 2)
    for i, name in enumerate(model.state_names):
        if i >= 2 and i not in idx:
            P[:, i, i] = UNMEASURED_SIGMA.get(name, 10.0) ** 2
    return Gaussian(x, P)
