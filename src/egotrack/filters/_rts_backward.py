"""The RTS smoother's backward recursion (:func:`egotrack.filters.smoother.rts_backward`),
compiled (numba) for filters on the numba backend: the recursion is a loop over steps of small
stacked products, some ten NumPy calls per step. The NumPy form stays the reference (and the
NumPy backend's path); ``tests/test_smoother.py`` holds the two equal."""

from __future__ import annotations

import numpy as np

from .._jit import cached_jit
from .._wrap import wrap as _wrap


@cached_jit
def backward(P, P_pred, gain, x, x_pred, angles):  # pragma: no cover - compiled
    """Smoothed means and (not yet symmetrised) covariances from the gains C_k.

    Parameters
    ----------
    P : (K, N, n, n) filtered covariances; P_pred : (K - 1, N, n, n) predicted ones;
    gain : (K - 1, N, n, n) the gains C_k = P_k Aᵀ P_pred⁻¹; x : (K, N, n) filtered means and
    x_pred : (K - 1, N, n) predicted ones, or both (0, 0, 0) for covariances only;
    angles : (N, n) bool, the components wrapped to (-π, π] per track.

    Returns
    -------
    (xs, Ps)
        P_s,k = P_k + C_k (P_s,k+1 - P_pred,k) C_kᵀ and x_s,k = x_k + C_k (x_s,k+1 - x_pred,k)
        (the difference and the mean wrapped at the angles), as the NumPy form.
    """
    K, N, n = P.shape[0], P.shape[1], P.shape[2]
    means = x.shape[0] > 0
    # the last step's smoothed estimate is its filtered one, the others are overwritten (copies,
    # not slice assignments: numba's code for those took LLVM 6 of 8 s to compile)
    Ps = P.copy()
    xs = x.copy()
    D = np.empty((n, n))
    CD = np.empty((n, n))
    d = np.empty(n)
    for k in range(K - 2, -1, -1):
        for t in range(N):
            for i in range(n):
                for j in range(n):
                    D[i, j] = Ps[k + 1, t, i, j] - P_pred[k, t, i, j]
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for c in range(n):
                        s += gain[k, t, i, c] * D[c, j]
                    CD[i, j] = s
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for c in range(n):
                        s += CD[i, c] * gain[k, t, j, c]
                    Ps[k, t, i, j] = P[k, t, i, j] + s
            if means:
                for i in range(n):
                    di = xs[k + 1, t, i] - x_pred[k, t, i]
                    d[i] = _wrap(di) if angles[t, i] else di
                for i in range(n):
                    s = 0.0
                    for c in range(n):
                        s += gain[k, t, i, c] * d[c]
                    xi = x[k, t, i] + s
                    xs[k, t, i] = _wrap(xi) if angles[t, i] else xi
    return xs, Ps
