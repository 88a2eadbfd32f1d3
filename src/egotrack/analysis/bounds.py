"""The bound of relative tracking from a moving, uncertain ego: the error covariance of the filter
linearised along the true trajectory (the posterior Cramér–Rao bound, PCRB, of a linear-Gaussian
model; for a nonlinear one an approximation of it, not a guaranteed lower bound: see below).

For x_{k+1} = F(x_k) + w_k, z_k = h(x_k) + v_k the PCRB (Tichavský, Muravchik, Nehorai 1998)
propagates the information J_k by

    J_{k+1} = D22 - D21 (J_k + D11)^-1 D12,   D11 = E[A^T Q^-1 A], D12 = -E[A^T] Q^-1,
    D22 = Q^-1 + E[H^T R^-1 H],

which needs Q^-1. A relative model's noise Q = B P_ego B^T + G V G^T (section "Solution") is
singular or nearly so: six states driven by four noises and the ego's three observable rates
(docs/bounds.md measures its condition number). With the expectations replaced by their values
along a true trajectory (Jacobians A_k, B_k, G_k, H_k evaluated at the true states), the
recursion is, by the matrix inversion lemma, the Riccati equation of the Kalman filter in
covariance form (Bergman 1999, sec. 4.2), which needs no inverse of Q:

    P_{k+1|k} = A_k P_k A_k^T + Q_k
    P_{k+1}   = P_{k+1|k} - P_{k+1|k} H^T (H P_{k+1|k} H^T + R)^-1 H P_{k+1|k}

(computed here in Joseph form, by the filter's own equations, :mod:`egotrack.filters.core`, in
:func:`egotrack.filters.smoother.linearized_pass` with zero innovations).
It is the covariance an EKF would report if it were linearised at the truth: the PCRB exactly
for a linear-Gaussian system. For a nonlinear one it is not Tichavský's PCRB, whose expectations
sit inside the information recursion: averaging these per-trajectory covariances over
trajectories gives at least the inverse of the averaged information (matrix inversion is
convex), and the information in Q's dependence on the state is left out, so an estimator can do
better than the average (``tests/test_bounds.py`` has one: a cubic sensor, beaten fourfold by
the posterior mean). It is a reference, tight where the noise is small against the curvature
(the study's filters reach it), not a floor. Q_k comes from the filter
it is given, evaluated at the truth — B P_ego B^T with the ego estimate's covariance (the ego
estimate's error enters as white input noise, as the paper's decoupled ego estimator assumes),
G V G^T with the true noise, and any ``extra_noise`` (the study's heading perturbation,
:mod:`egotrack.filters.perturbation`). The prior is the covariance at step 0.

The non-causal (smoother) bound is the Rauch-Tung-Striebel covariance recursion along the same
truth (:func:`egotrack.filters.smoother.rts_backward`), the same kind of reference for
estimators that use all K measurements. It is never above the causal bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import validation as check
from .._records import ArrayRecord
from ..errors import InputError
from ..filters.core import Gaussian
from ..filters.ekf import ExtendedKalmanFilter
from ..filters.smoother import check_trajectory, linearized_pass, rts_backward
from ..sensors import Sensor


@dataclass(frozen=True, eq=False)
class Bound(ArrayRecord):
    """The bound along K steps of N true trajectories (the PCRB of a linear-Gaussian model; the
    module docstring says what it is for a nonlinear one).

    ``P`` (K, N, n, n): the causal (filtering) bound; ``P_pred`` (K - 1, N, n, n): the predicted
    bound of each step (row k: step k + 1); ``P_smooth`` (K, N, n, n) or None: the smoother
    bound; ``position`` (2,): the indices of the relative position in the state."""

    P: np.ndarray
    P_pred: np.ndarray
    P_smooth: np.ndarray | None
    position: tuple[int, int]

    def position_mse(self, smoothed: bool = False) -> np.ndarray:
        """(K, N) bound on the mean square position error, P_xx + P_yy (m^2)."""
        P = self.P_smooth if smoothed else self.P
        if P is None:
            raise InputError("smoothed: this bound was computed without the smoother bound (smoother=False)")
        i, j = self.position
        return P[..., i, i] + P[..., j, j]

    def position_rmse(self, smoothed: bool = False, mask=None) -> float:
        """sqrt of the mean of :meth:`position_mse` over all steps (or those where *mask*, (K, N)
        bool, is True): the bound on the study's RMSE = sqrt(av_jk Delta_jk^2).

        Raises
        ------
        InputError
            If *mask* is not a (K, N) boolean array or selects nothing."""
        mse = self.position_mse(smoothed)
        if mask is None:
            return float(np.sqrt(np.mean(mse)))
        m = np.asarray(mask)
        if m.dtype != bool or m.shape != mse.shape:
            raise InputError(f"mask: expected a boolean array of shape {mse.shape} (steps, trajectories), "
                             f"got {m.dtype} {m.shape}")
        if not m.any():
            raise InputError("mask: selects no step")
        return float(np.sqrt(np.mean(mse[m])))


def _position(names) -> tuple[int, int]:
    for x, y in (("x", "y"), ("x_rel", "y_rel")):
        if x in names and y in names:
            return names.index(x), names.index(y)
    raise InputError(f"ekf: its state {tuple(names)} has no relative position (x, y) or (x_rel, y_rel)")


def pcrb(ekf: ExtendedKalmanFilter, truth, dt, sensor: Sensor, P0, *, x_ego=None, P_ego=None, mask=None,
         smoother: bool = True, state_names=None) -> Bound:
    """The error covariance of *ekf* linearised along true trajectories, batched over them: the
    posterior Cramér–Rao bound for a linear-Gaussian model (covariance form), for a nonlinear one
    a reference that an estimator may beat (module docstring).

    Parameters
    ----------
    ekf : ExtendedKalmanFilter
        A filter built with the *true* noise model (its process gives A_k and Q_k; for a
        relative model Q = B P_ego B^T + G V G^T + extra_noise).
    truth : array_like (K, N, n)
        The true states in the filter's coordinates (angles in radians).
    dt : float or array_like (K,) or (K, N)
        Steps in s; ``dt[k]`` leads into step k (``dt[0]`` is unused), as in ``run_filter``.
    sensor : Sensor
        The measurement model (its R, and its Jacobian at the truth).
    P0 : array_like (n, n) or (N, n, n)
        The prior: the covariance at step 0 (no update at step 0, as ``run_filter``).
    x_ego : array_like (K, N, n_ego), optional
        The *true* ego states (relative models): the Jacobians are evaluated there.
    P_ego : array_like (K, N, n_ego, n_ego), optional
        The covariance of the ego estimate the filters receive (the input noise B P_ego B^T).
    mask : array_like (K, N) of bool, optional
        Steps that have a measurement (default all); the others are predicted only.
    smoother : bool
        Also compute the smoother (non-causal) bound.
    state_names : sequence of str, optional
        The state's names, to find the position (default: the filter's model's, if it has one).

    Returns
    -------
    Bound

    Raises
    ------
    InputError
        On malformed arrays (shapes, non-finite entries, covariances that are not PSD).
    """
    tr = check_trajectory("truth", truth, ekf)
    prior = Gaussian(tr[0], check.covariance("P0", P0, ekf.n, tr.shape[1]))
    lp = linearized_pass(ekf, tr, dt, sensor, prior, x_ego=x_ego, P_ego=P_ego, mask=mask, _nominal="truth")
    Ps, P_pred = lp.P, lp.P_pred
    if state_names is not None and len(state_names) != ekf.n:
        raise InputError(f"state_names: expected {ekf.n} names (the filter's state), got {len(state_names)}")
    names = state_names if state_names is not None else getattr(getattr(ekf.process, "model", None),
                                                                "state_names", None)
    position = _position(tuple(names)) if names is not None else (0, 1)
    P_smooth = None
    if smoother:
        P_smooth = rts_backward(Ps, P_pred, lp.A, compiled=ekf.backend == "numba")[1] if Ps.shape[0] > 1 else Ps.copy()
    return Bound(Ps, P_pred, P_smooth, position)


__all__ = ["Bound", "pcrb"]
