"""Singular values of a stack of small tall matrices, compiled (numba), for
:func:`egotrack.analysis.observability.observability_report` on the numba backend.

NumPy's ``svd`` calls LAPACK once per matrix, about 4–6 µs for one (12, 6) observability matrix of
the study. Here each matrix, scaled by a power of two to a largest entry in [0.5, 1) (exact, and
safe from overflow and underflow at any scale of the whole matrix), is reduced to its (n, n)
triangle R by Householder reflections (each formed from its column scaled the same way, so that
a column tiny beside the others does not underflow), and R's singular values come from one-sided
(Hestenes) Jacobi rotations of its columns. The column norms are recomputed at every sweep, and a
column whose squared norm is below ε² of R's squared Frobenius norm counts as settled (zero to
working precision), so that rank-deficient matrices converge too.

``tests/test_observability.py`` holds the pass to LAPACK's results to 1e-13 of the largest
singular value (measured: within 2·10⁻¹⁵) at scales from 1e-300 to 1e300, full-rank, graded,
rank-deficient and with columns of very different scales, and checks that the rotations settle
by themselves there. For matrices whose columns are graded (a well-conditioned matrix times a
diagonal scaling) Jacobi gives the small singular values to high relative accuracy down to about
ε·‖R‖_F; below that the settled-column floor applies and the error is within LAPACK's bound
(ε·‖R‖_F absolute). A matrix whose rotations have not settled after :data:`MAX_SWEEPS` sweeps is
flagged, and the caller asks LAPACK for it.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from .._jit import cached_njit

#: Sweeps over all column pairs before a matrix is given up on (the study's matrices settle in 3 to 6).
MAX_SWEEPS = 40
EPS = 2.220446049250313e-16

_SIGNATURE = numba.boolean[:](numba.types.Array(numba.float64, 3, "C", readonly=True), numba.float64[:, ::1])


def _singular_values(O, out):  # pragma: no cover - compiled below
    """Fill *out* (N, n) with the singular values of each O[k] (N, m, n), m >= n and finite, in
    descending order; returns (N,) True where the rotations converged."""
    N, m, n = O.shape
    a = np.empty((m, n))
    norm2 = np.empty(n)
    converged = np.ones(N, dtype=np.bool_)
    tol = n * EPS  # rotate while |r_p . r_q| > tol |r_p| |r_q|
    for t in range(N):
        big = 0.0
        for i in range(m):
            for j in range(n):
                big = max(big, abs(O[t, i, j]))
        # a power of two (exact), the exponent kept where 1/scale is finite (subnormal entries)
        scale = 1.0 if big == 0.0 else math.ldexp(1.0, -max(math.frexp(big)[1], -1021))
        for i in range(m):
            for j in range(n):
                a[i, j] = O[t, i, j] * scale
        # Householder QR: afterwards R is the upper triangle of a's first n rows (same singular values).
        # Each reflector is formed from its column scaled by a power of two to a largest entry in
        # [0.5, 1): a column tiny beside the matrix's largest entry would otherwise have its sum of
        # squares in the subnormal range (found by review: 7e-4 errors at 1e-160, flagged converged);
        # the reflection does not depend on the length of v, and for ordinary columns the scaled
        # arithmetic is the unscaled one times a power of two, bit for bit.
        for k in range(n):
            cmax = 0.0
            for i in range(k, m):
                cmax = max(cmax, abs(a[i, k]))
            if cmax == 0.0:
                continue
            cs = math.ldexp(1.0, -max(math.frexp(cmax)[1], -1021))
            s = 0.0
            for i in range(k, m):
                a[i, k] *= cs
                s += a[i, k] * a[i, k]
            alpha = -math.copysign(math.sqrt(s), a[k, k])
            v0 = a[k, k] - alpha
            vv = s - a[k, k] * a[k, k] + v0 * v0  # |v|^2, v = (v0, a[k+1:, k]), all scaled by cs
            a[k, k] = v0
            for j in range(k + 1, n):
                dot = 0.0
                for i in range(k, m):
                    dot += a[i, k] * a[i, j]
                f = 2.0 * dot / vv
                for i in range(k, m):
                    a[i, j] -= f * a[i, k]
            a[k, k] = alpha / cs
        total = 0.0
        for i in range(n):
            for j in range(n):
                if j < i:
                    a[i, j] = 0.0
                total += a[i, j] * a[i, j]
        floor = EPS * EPS * total  # a column below this is zero to working precision: settled
        settled = False
        for _ in range(MAX_SWEEPS):
            for j in range(n):  # recomputed each sweep: the running updates drift (below zero for a null column)
                s = 0.0
                for i in range(n):
                    s += a[i, j] * a[i, j]
                norm2[j] = s
            rotated = False
            for p in range(n - 1):
                for q in range(p + 1, n):
                    if norm2[p] <= floor or norm2[q] <= floor:
                        continue
                    g = 0.0
                    for i in range(n):
                        g += a[i, p] * a[i, q]
                    if abs(g) <= tol * math.sqrt(norm2[p]) * math.sqrt(norm2[q]):
                        continue
                    rotated = True
                    zeta = (norm2[q] - norm2[p]) / (2.0 * g)
                    tn = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                    c = 1.0 / math.sqrt(1.0 + tn * tn)
                    sn = c * tn
                    for i in range(n):
                        x = a[i, p]
                        y = a[i, q]
                        a[i, p] = c * x - sn * y
                        a[i, q] = sn * x + c * y
                    norm2[p] -= tn * g
                    norm2[q] += tn * g
            if not rotated:
                settled = True
                break
        converged[t] = settled
        for j in range(n):  # the column norms, recomputed (the running ones drift by rounding)
            s = 0.0
            for i in range(n):
                s += a[i, j] * a[i, j]
            out[t, j] = math.sqrt(s) / scale
        for j in range(1, n):  # descending, as LAPACK
            v = out[t, j]
            i = j - 1
            while i >= 0 and out[t, i] < v:
                out[t, i + 1] = out[t, i]
                i -= 1
            out[t, i + 1] = v
    return converged


@functools.cache
def compiled_pass():
    """The compiled pass, built (or loaded from numba's cache) on first use: importing the
    observability module costs nothing, and a study compiles it in a worker, beside its kernels."""
    return cached_njit(_SIGNATURE, _singular_values)


def singular_values(O: np.ndarray) -> np.ndarray:
    """Singular values (..., n) of finite matrices O (..., m, n) with m >= n, descending; the
    compiled pass, with LAPACK for any matrix whose rotations did not converge."""
    lead, (m, n) = O.shape[:-2], O.shape[-2:]
    flat = np.ascontiguousarray(O, dtype=float).reshape(-1, m, n)
    out = np.empty((flat.shape[0], n))
    ok = compiled_pass()(flat, out)
    if not ok.all():
        out[~ok] = np.linalg.svd(flat[~ok], compute_uv=False)
    return out.reshape(*lead, n)
