"""The compiled screen behind :func:`egotrack.validation.covariance`: one pass over a stack of
matrices that says whether every one is finite, symmetric and passes the Cholesky test. It only
accepts: when it finds anything wrong, the NumPy checks run and name the offending matrix."""

from __future__ import annotations

import math

import numba
import numpy as np

from ._jit import cached_njit

#: A pivot must exceed this times max|P[k]| for the screen to accept: far above the rounding of
#: the factorisation (≈ n·2.2e-16), so that a matrix on the edge (exactly singular, say) goes to
#: the NumPy checks and is decided as before.
MARGIN = 1e-12

_SIGNATURE = numba.boolean(numba.types.Array(numba.float64, 3, "C", readonly=True), numba.float64, numba.float64)


def _covariances_pass(P, tol, shift):  # pragma: no cover - compiled below
    """True if every P[k] has finite entries, relative asymmetry at most *tol* and a Cholesky
    factorisation of P[k] + shift · max|P[k]| · I (the lower triangle, as LAPACK reads it) whose
    pivots all exceed MARGIN · max|P[k]|."""
    n = P.shape[1]
    L = np.empty((n, n))
    for k in range(P.shape[0]):
        A = P[k]
        scale = 0.0
        for i in range(n):
            for j in range(n):
                v = A[i, j]
                if not math.isfinite(v):
                    return False
                scale = max(scale, abs(v))
        scale = max(scale, 1e-300)
        margin = MARGIN * scale
        for i in range(n):
            for j in range(i + 1, n):
                if abs(A[i, j] - A[j, i]) / scale > tol:
                    return False
        for j in range(n):
            s = A[j, j] + shift * scale
            for m in range(j):
                s -= L[j, m] * L[j, m]
            if not s > margin:  # clearly positive, or the NumPy checks decide
                return False
            d = math.sqrt(s)
            L[j, j] = d
            for i in range(j + 1, n):
                t = A[i, j]
                for m in range(j):
                    t -= L[i, m] * L[j, m]
                L[i, j] = t / d
    return True


covariances_pass = cached_njit(_SIGNATURE, _covariances_pass)
