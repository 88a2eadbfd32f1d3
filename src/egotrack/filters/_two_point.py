"""The covariance algebra of :func:`egotrack.filters.init.two_point_estimate`, compiled (numba)
for models on the numba backend: a tracker starts tracks on most scans, a few at a time, and the
NumPy form is some twenty small array calls per birth. The NumPy form stays the reference (and
the NumPy backend's path); ``tests/test_tracking_compiled.py`` holds the two equal."""

from __future__ import annotations

import math

import numpy as np

from .._jit import cached_jit


@cached_jit
def two_point_covariance(x, J, M, R, dt, unmeasured, unmeasured_variance, cap, prior):  # pragma: no cover
    """(x, P) of two-point starts from ``from_motion``'s (x, J, M) (B, n), (B, n, 4), (B, n, k).

    P = J C Jᵀ + M_u D M_uᵀ with C = [[R, R/dt], [R/dt, 2R/dt²]] the covariance of
    (z1, (z1 - z0)/dt), M_u the columns *unmeasured* of M and D = diag(*unmeasured_variance*),
    made symmetric; then ``reset_to_prior(x, P, cap, prior)``: a component not finite, or with a
    variance above its cap, is reset to its prior variance, uncorrelated (a non-finite mean to 0).
    """
    B, n, w = J.shape
    C = np.empty((4, 4))
    for a in range(2):
        for b in range(2):
            C[a, b] = R[a, b]
            C[a, b + 2] = C[a + 2, b] = R[a, b] / dt
            C[a + 2, b + 2] = 2 * R[a, b] / dt**2
    x = x.copy()
    P = np.empty((B, n, n))
    JC = np.empty((n, w))
    reset = np.empty(n, np.bool_)
    for k in range(B):
        for i in range(n):
            for c in range(w):
                s = 0.0
                for e in range(w):
                    s += J[k, i, e] * C[e, c]
                JC[i, c] = s
        for i in range(n):
            for j in range(i + 1):
                s = 0.0
                for c in range(w):
                    s += JC[i, c] * J[k, j, c] + JC[j, c] * J[k, i, c]
                s *= 0.5
                for u in range(unmeasured.size):
                    s += M[k, i, unmeasured[u]] * unmeasured_variance[u] * M[k, j, unmeasured[u]]
                P[k, i, j] = P[k, j, i] = s
        for i in range(n):
            v = P[k, i, i]
            reset[i] = not math.isfinite(v) or v > cap[i] or not math.isfinite(x[k, i])
        for i in range(n):
            if reset[i]:
                for j in range(n):
                    P[k, i, j] = P[k, j, i] = 0.0
        for i in range(n):
            if reset[i]:
                P[k, i, i] = prior[i]
                if not math.isfinite(x[k, i]):
                    x[k, i] = 0.0
    return x, P


__all__ = ["two_point_covariance"]
