"""The extended Kalman filter's two equations, batched over N tracks, with no model inside.

``predict``: P' = A P A^T + Q (Q = B P_ego B^T + G V G^T for relative models, section
"Solution"). ``update``: Joseph form, which keeps P symmetric positive semi-definite even
when the gain is not optimal (after linearisation it never is exactly); angle components of
the innovation and of the state are wrapped to (-pi, pi]. Tracks whose mask is False keep
their state and covariance and report NaN NIS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..geometry import wrap_angle


def symmetric(P: np.ndarray) -> np.ndarray:
    return 0.5 * (P + np.swapaxes(P, -1, -2))


@dataclass(frozen=True)
class Gaussian:
    """Batched Gaussian estimate: mean (N, n), covariance (N, n, n)."""

    x: np.ndarray
    P: np.ndarray
    #: Set on estimates the filter produced (their arrays are read-only, so they stay valid):
    #: the filter does not validate them again. User-made Gaussians are always validated.
    checked: bool = field(default=False, compare=False, repr=False)

    @property
    def n_tracks(self) -> int:
        return self.x.shape[0]

    def take(self, index) -> Gaussian:
        """The tracks at *index* (integer indices or a boolean mask), as a new estimate; a subset
        of a checked estimate stays checked."""
        x, P = self.x[index], self.P[index]
        return _frozen(np.array(x), np.array(P)) if self.checked else Gaussian(x, P)

    @classmethod
    def concatenate(cls, states: Sequence[Gaussian]) -> Gaussian:
        """The tracks of *states*, one after the other (all of the same state dimension)."""
        x = np.concatenate([s.x for s in states])
        P = np.concatenate([s.P for s in states])
        return _frozen(x, P) if all(s.checked for s in states) else Gaussian(x, P)


def _frozen(x: np.ndarray, P: np.ndarray) -> Gaussian:
    x.flags.writeable = False
    P.flags.writeable = False
    return Gaussian(x, P, checked=True)


@dataclass(frozen=True)
class Update:
    """Result of a measurement update."""

    state: Gaussian
    innovation: np.ndarray  # (N, m), angles wrapped; NaN where masked
    S: np.ndarray  # (N, m, m) innovation covariance
    nis: np.ndarray  # (N,) normalised innovation squared; NaN where masked
    log_likelihood: np.ndarray  # (N,) log N(innovation; 0, S); NaN where masked
    mask: np.ndarray  # (N,) bool, True where a measurement was used


def predict(mean: np.ndarray, A: np.ndarray, P: np.ndarray, Q: np.ndarray,
            angle_indices: Sequence[int] = (), backend: str = "numpy") -> Gaussian:
    if backend == "numba":
        from . import _numba_core

        x, P_new = np.empty_like(mean, dtype=float), np.empty_like(P, dtype=float)
        _numba_core.predict_kernel(np.ascontiguousarray(mean, dtype=float), np.ascontiguousarray(A), P,
                                   np.ascontiguousarray(Q), np.asarray(angle_indices, dtype=np.int64), x, P_new)
        return _frozen(x, P_new)
    x = np.array(mean, dtype=float)
    for i in angle_indices:
        x[:, i] = wrap_angle(x[:, i])
    return _frozen(x, symmetric(A @ P @ np.swapaxes(A, 1, 2) + Q))


def update(prior: Gaussian, z: np.ndarray, z_pred: np.ndarray, H: np.ndarray, R: np.ndarray,
           mask: np.ndarray, angle_z: Sequence[int] = (), angle_x: Sequence[int] = (),
           backend: str = "numpy") -> Update:
    x, P = prior.x, prior.P
    if backend == "numba":
        from . import _numba_core

        n, m = x.shape[0], z.shape[1]
        x_new, P_new = np.empty_like(x), np.empty_like(P)
        innov, S = np.empty((n, m)), np.empty((n, m, m))
        nis, loglik = np.empty(n), np.empty(n)
        _numba_core.update_kernel(x, P, np.ascontiguousarray(z), np.ascontiguousarray(z_pred), np.ascontiguousarray(H),
                                  np.ascontiguousarray(R), mask, np.asarray(angle_z, dtype=np.int64),
                                  np.asarray(angle_x, dtype=np.int64), x_new, P_new, innov, S, nis, loglik)
        return Update(_frozen(x_new, P_new), innov, S, nis, loglik, mask.copy())
    innov = np.where(mask[:, None], z, z_pred) - z_pred
    for i in angle_z:
        innov[:, i] = wrap_angle(innov[:, i])
    Ht = np.swapaxes(H, 1, 2)
    HP = H @ P
    S = symmetric(HP @ Ht + R)
    # One solve for the gain K = P H^T S^-1 (S symmetric) and for S^-1 innovation (NIS).
    sol = np.linalg.solve(S, np.concatenate([HP, innov[:, :, None]], axis=2))
    K = np.swapaxes(sol[:, :, :-1], 1, 2)
    x_new = x + np.einsum("nij,nj->ni", K, innov)
    for i in angle_x:
        x_new[:, i] = wrap_angle(x_new[:, i])
    I_KH = np.eye(P.shape[1]) - K @ H
    P_new = symmetric(I_KH @ P @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2))  # Joseph form
    keep = ~mask
    if np.any(keep):
        x_new[keep], P_new[keep] = x[keep], P[keep]
    nis = np.einsum("ni,ni->n", innov, sol[:, :, -1])
    _, logdet = np.linalg.slogdet(S)
    loglik = -0.5 * (nis + logdet + z.shape[1] * np.log(2 * np.pi))
    nis = np.where(mask, nis, np.nan)
    loglik = np.where(mask, loglik, np.nan)
    innov[~mask] = np.nan  # no measurement, no innovation
    return Update(_frozen(x_new, P_new), innov, S, nis, loglik, mask.copy())
