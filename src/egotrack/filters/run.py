"""Run a filter over a whole sequence and record its history, so callers write no loops."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..sensors import Sensor
from .core import Gaussian
from .ekf import ExtendedKalmanFilter


@dataclass(frozen=True)
class History:
    """Estimates over K steps for N tracks: x (K, N, n), P (K, N, n, n) (None if not recorded),
    nis and log_likelihood (K, N) (NaN at step 0 and where no measurement was used),
    innovation (K, N, m)."""

    x: np.ndarray
    P: np.ndarray | None
    nis: np.ndarray
    log_likelihood: np.ndarray
    innovation: np.ndarray


def run_filter(ekf: ExtendedKalmanFilter, initial: Gaussian, dt, z, sensor: Sensor, *, x_ego=None, P_ego=None,
               mask=None, record_covariance: bool = True) -> History:
    """``initial`` is the estimate at step 0; for k = 1 .. K-1: predict over ``dt[k]``, then update
    with ``z[k]`` (K, N, m). ``dt`` is (K,) or (K, N); ``x_ego`` (K, N, n_ego) and ``P_ego``
    (K, N, n_ego, n_ego) the ego estimate at the *start* of each step's prediction, i.e. index
    k - 1 is used to predict into step k, and index k for the update at step k."""
    z = np.asarray(z, dtype=float)
    if z.ndim != 3:
        raise InputError(f"z: expected shape (K, N, m), got {z.shape}")
    K, N, m = z.shape
    dts = np.asarray(dt, dtype=float)
    if dts.shape not in ((K,), (K, N)):
        raise InputError(f"dt: expected shape ({K},) or ({K}, {N}), got {dts.shape}")
    if mask is None:
        masks = np.ones((K, N), dtype=bool)
    else:
        masks = np.asarray(mask)
        if masks.shape != (K, N) or masks.dtype != bool:
            raise InputError(f"mask: expected a boolean array of shape ({K}, {N}), got {masks.dtype} {masks.shape}")
    for name, arr in (("x_ego", x_ego), ("P_ego", P_ego)):
        if arr is not None and (np.ndim(arr) < 3 or len(arr) != K or np.shape(arr)[1] != N):
            raise InputError(f"{name}: expected one entry per step and track, shape ({K}, {N}, ...), "
                             f"got {np.shape(arr)}")
    if np.shape(initial.x)[0] != N:
        raise InputError(f"initial: {np.shape(initial.x)[0]} tracks, but z has {N}")
    state = initial
    xs = np.empty((K, N, ekf.n))
    Ps = np.empty((K, N, ekf.n, ekf.n)) if record_covariance else None
    nis = np.full((K, N), np.nan)
    ll = np.full((K, N), np.nan)
    innov = np.full((K, N, m), np.nan)
    xs[0] = state.x
    if Ps is not None:
        Ps[0] = state.P
    for k in range(1, K):
        prior = ekf.predict(state, dts[k], None if x_ego is None else x_ego[k - 1],
                            None if P_ego is None else P_ego[k - 1])
        up = ekf.update(prior, z[k], sensor, None if x_ego is None else x_ego[k],
                        None if P_ego is None else P_ego[k], masks[k])
        state = up.state
        xs[k], nis[k], ll[k], innov[k] = state.x, up.nis, up.log_likelihood, up.innovation
        if Ps is not None:
            Ps[k] = state.P
    return History(xs, Ps, nis, ll, innov)
