"""Track initialisation from the first measurement(s).

* :func:`initialize_paper` — the paper's: the measured entries (relative x, y) from the first
  measurement, every unmeasured entry zero. The paper gives no initial covariance; egotrack uses
  R for the measured entries and :func:`egotrack.defaults.unmeasured_sigma` for the others.
* :func:`initialize_two_point` — what a user would pick: the ego-frame velocity by differencing
  two position measurements; the model's own coordinate map turns position and velocity into
  its state (:meth:`egotrack.symbolic.derive.RelativeDynamics.state_from_motion`: the velocity
  over ground with the ego's motion added back, the target model's state for it, the map to
  relative coordinates), and the covariance is propagated from R to first order, with the
  components the motion does not determine (acceleration, turn rate) at their unmeasured prior.
"""

from __future__ import annotations

import weakref
from typing import NamedTuple

import numpy as np

from .. import validation as check
from ..compiled.relative import RelativeModel, checked_model
from ..defaults import unmeasured_sigma
from ..errors import InputError, ModelError
from ._two_point import two_point_covariance
from .core import Gaussian, reset_to_prior, symmetric


def _position_only(z, R, name: str = "z") -> tuple[np.ndarray, np.ndarray]:
    z = check.batch(name, z, 2)
    R = check.covariance("R", R, 2, 1, definite=True)[0]
    return z, R


def initialize_paper(model: RelativeModel, z, R) -> Gaussian:
    """The paper's initialisation: x from the first relative position, every other entry zero.

    Parameters
    ----------
    model : RelativeModel
        The relative model whose state the estimate is in (its first two components are the
        relative position).
    z : array_like, shape (N, 2)
        The first relative position measurement of each track (m, ego axes).
    R : array_like, shape (2, 2)
        Its noise covariance (symmetric positive definite).

    Returns
    -------
    Gaussian
        Mean (N, n): z, then zeros; covariance (N, n, n): R, then ``unmeasured_sigma(name)**2``
        on the diagonal.

    Raises
    ------
    InputError
        If z is not (N, 2) and finite, or R is not symmetric positive definite.

    Examples
    --------
    >>> import numpy as np, egotrack as et
    >>> from egotrack.filters import initialize_paper
    >>> start = initialize_paper(et.relative_model("C"), [[20.0, 1.5]], np.eye(2))
    >>> start.x.round(1).tolist()
    [[20.0, 1.5, 0.0, 0.0, 0.0, 0.0]]
    """
    checked_model(model)
    z, R = _position_only(z, R)
    n = z.shape[0]
    x = np.zeros((n, model.n))
    x[:, :2] = z
    P = np.zeros((n, model.n, model.n))
    P[:, :2, :2] = R
    for i, name in enumerate(model.state_names[2:], start=2):
        P[:, i, i] = unmeasured_sigma(name) ** 2
    return Gaussian(x, P, state_space=model.state_space)


def initialize_two_point(model: RelativeModel, z0, z1, dt: float, x_ego, R) -> Gaussian:
    """Start tracks at the time of *z1* from two relative positions *dt* apart.

    Parameters
    ----------
    model : RelativeModel
        The relative model; its target model must define ``from_motion`` (wnj, wna, ctra and
        ctrv do).
    z0, z1 : array_like, shape (N, 2)
        Relative positions (m, ego axes) at the two times.
    dt : float
        The time between them (s), > 0.
    x_ego : array_like, shape (N, n_ego)
        The ego estimate at the time of *z1* (its yaw rate and velocity are used).
    R : array_like, shape (2, 2)
        The noise covariance of each position measurement.

    Returns
    -------
    Gaussian
        The relative state for the position *z1* and the differenced velocity
        ``(z1 - z0) / dt`` (the mean velocity over the interval), with their covariance
        ``J C J^T`` (``C`` of (z1, (z1 - z0)/dt) from R) plus the unmeasured prior of the other
        components of the target's state mapped into relative coordinates. A component whose
        variance would exceed its unmeasured prior (a heading from a velocity near zero) is
        reset to that prior.

    Raises
    ------
    InputError
        On bad shapes, non-finite values, dt <= 0 or R not positive definite.
    ModelError
        If the target model defines no ``from_motion``.
    """
    checked_model(model)
    z0, R = _position_only(z0, R, "z0")
    z1, _ = _position_only(z1, R, "z1")
    if z0.shape != z1.shape:
        raise InputError(f"z0, z1: expected the same shape (one row per track), got {z0.shape} and {z1.shape}")
    if isinstance(dt, bool) or not isinstance(dt, int | float | np.floating | np.integer) or not np.isfinite(dt) \
            or not 0 < dt <= check.MAX_STEP_S:
        raise InputError(f"dt: expected one finite number of seconds in (0, {check.MAX_STEP_S:g}], got {dt!r}")
    if not hasattr(model.kernels, "from_motion"):
        raise ModelError(f"two-point initialisation needs the target model {model.dynamics.target.name!r} to "
                         "define from_motion (the state for a position and velocity over ground)")
    xe = check.batch("x_ego", x_ego, model.n_ego, z1.shape[0])
    return two_point_estimate(model, z0, z1, float(dt), xe, R)


def two_point_estimate(model: RelativeModel, z0: np.ndarray, z1: np.ndarray, dt: float, x_ego: np.ndarray,
                       R: np.ndarray) -> Gaussian:
    """:func:`initialize_two_point` on inputs already checked (float arrays of the right shapes,
    dt > 0, R positive definite, a model with ``from_motion``): the tracker's births, which
    check a scan's detections and the sensor's R once."""
    x, J, M = model.kernels.from_motion(z1, (z1 - z0) / dt, x_ego)
    priors = _two_point_priors(model)
    if model.backend == "numba":  # the algebra below in one compiled call
        x, P = two_point_covariance(x, J, M, np.ascontiguousarray(R, dtype=float), dt, priors.unmeasured,
                                    priors.unmeasured_variance, priors.cap, priors.prior)
        return Gaussian(x, P, state_space=model.state_space)
    # cov of (z1, v = (z1 - z0)/dt) with z0, z1 independent, each with covariance R
    C = np.empty((4, 4))
    C[:2, :2] = R
    C[:2, 2:] = C[2:, :2] = R / dt
    C[2:, 2:] = 2 * R / dt**2
    P = J @ C @ np.swapaxes(J, 1, 2)
    if priors.unmeasured.size:
        Mu = M[:, :, priors.unmeasured]
        P = P + Mu @ np.diag(priors.unmeasured_variance) @ np.swapaxes(Mu, 1, 2)
    x, P, _ = reset_to_prior(x, symmetric(P), priors.cap, priors.prior)
    return Gaussian(x, P, state_space=model.state_space)


class _Priors(NamedTuple):
    """What two-point starts take of a model's unmeasured priors (:func:`_two_point_priors`)."""

    unmeasured: np.ndarray  # (k,) the target components the motion does not determine
    unmeasured_variance: np.ndarray  # (k,) their prior variances
    prior: np.ndarray  # (n,) the relative state's prior variances
    cap: np.ndarray  # (n,) the variance above which a component is reset to its prior


_PRIORS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _two_point_priors(model: RelativeModel) -> _Priors:
    """Once per model: the target components the motion does not determine and their prior
    variances; the relative state's prior variances, and the caps above which a component is
    reset to them (a component known worse than its prior, or not at all: 0/0 at zero speed;
    never the measured position)."""
    if model not in _PRIORS:
        unmeasured = np.array([i for i in range(len(model.target_state_names)) if i not in model.motion_components],
                              dtype=np.intp)
        variance = np.array([unmeasured_sigma(model.target_state_names[i]) ** 2 for i in unmeasured])
        prior = np.array([unmeasured_sigma(s) ** 2 for s in model.state_names])
        cap = prior.copy()
        cap[:2] = np.inf
        priors = _Priors(unmeasured, variance, prior, cap)
        for a in priors:
            a.setflags(write=False)
        _PRIORS[model] = priors
    return _PRIORS[model]
