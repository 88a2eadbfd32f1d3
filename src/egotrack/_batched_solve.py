"""Solves of stacks of small linear systems A X = B, compiled (numba), for the loops that solve
one system per track and step (the smoothers' gains, NEES): NumPy's ``linalg.solve`` calls LAPACK
once per matrix, about 2 µs for a 6 × 6 system; here LU with partial pivoting (the factorisation
LAPACK's ``gesv`` uses) runs in one compiled loop.

A system with a pivot not above :data:`PIVOT_MARGIN`·n·ε times its column's size (the column's
largest entry in A, or in U above the pivot), or not finite, is solved by NumPy instead, alone:
what NumPy does with it (raise ``LinAlgError``, or return NaN for some non-finite systems) is what
the caller gets, and no other system's result depends on it. That makes it rare, not impossible,
that a system LAPACK's rounding finds exactly singular is solved here instead of raising (2 in
120 000 exactly rank-deficient systems, rows and columns also scaled over 8 decades, measured;
573 in 5000 with a test for an exactly zero pivot); the threshold is relative to the column, so
badly scaled but regular covariances stay in the loop (all of 20 000 SPD ones with standard
deviations over 8 decades).
Otherwise the two agree to rounding (``tests/test_batched_solve.py``).
"""

from __future__ import annotations

import contextlib
import functools
import math

import numba
import numpy as np

from ._jit import cached_jit, cached_njit

#: How far above n·ε of its column's size a pivot must be for the loop to go on with it.
PIVOT_MARGIN = 16.0

_SIGNATURE = numba.boolean[:](numba.types.Array(numba.float64, 3, "C", readonly=True),
                              numba.types.Array(numba.float64, 3, "C", readonly=True), numba.float64[:, :, ::1])


@cached_jit(inline="always")
def solve_system(A, B, X, t, LU, col):  # pragma: no cover - compiled
    """X[t] = A[t]⁻¹ B[t] (A (N, n, n), B and X (N, n, k)) by LU with partial pivoting, with the
    scratch arrays *LU* (n, n) and *col* (n,); False (X[t] incomplete) where a pivot is not above
    PIVOT_MARGIN·n·ε times its column's size, or not finite: NumPy decides that system. The loop
    of :func:`_solve_pass`, inlined where it is called (the IMM update's NIS, :mod:`egotrack.filters._imm_update`)."""
    n, k = B.shape[1], B.shape[2]
    for j in range(n):
        col[j] = 0.0
    for i in range(n):
        for j in range(n):
            LU[i, j] = A[t, i, j]
            col[j] = max(col[j], abs(A[t, i, j]))
        for j in range(k):
            X[t, i, j] = B[t, i, j]
    for c in range(n):
        p = c
        big = abs(LU[c, c])
        for i in range(c + 1, n):
            if abs(LU[i, c]) > big:
                big = abs(LU[i, c])
                p = i
        scale = col[c]  # the column's size: its entries in A, and in U above the pivot
        for r in range(c):
            scale = max(scale, abs(LU[r, c]))
        if not abs(LU[p, c]) > PIVOT_MARGIN * n * 2.220446049250313e-16 * scale \
                or not math.isfinite(LU[p, c]):  # NumPy decides
            return False
        if p != c:
            for j in range(n):
                LU[c, j], LU[p, j] = LU[p, j], LU[c, j]
            for j in range(k):
                X[t, c, j], X[t, p, j] = X[t, p, j], X[t, c, j]
        for i in range(c + 1, n):
            f = LU[i, c] / LU[c, c]
            LU[i, c] = f
            for j in range(c + 1, n):
                LU[i, j] -= f * LU[c, j]
            for j in range(k):
                X[t, i, j] -= f * X[t, c, j]
    for c in range(n - 1, -1, -1):
        for j in range(k):
            s = X[t, c, j]
            for i in range(c + 1, n):
                s -= LU[c, i] * X[t, i, j]
            X[t, c, j] = s / LU[c, c]
    return True


def _solve_pass(A, B, X):  # pragma: no cover - compiled below
    """X[t] = A[t]⁻¹ B[t] for A (N, n, n), B and X (N, n, k); (N,) False where a pivot is not
    above PIVOT_MARGIN·n·ε times its column's size, or not finite (X[t] is then incomplete)."""
    N, n = B.shape[0], B.shape[1]
    LU = np.empty((n, n))
    col = np.empty(n)
    done = np.ones(N, dtype=np.bool_)
    for t in range(N):
        done[t] = solve_system(A, B, X, t, LU, col)
    return done


@functools.cache
def compiled_pass():
    """The compiled pass, built (or loaded from numba's cache) on first use."""
    return cached_njit(_SIGNATURE, _solve_pass)


def solve(A: np.ndarray, B: np.ndarray, compiled: bool = True) -> np.ndarray:
    """``np.linalg.solve(A, B)`` for stacks A (..., n, n) and B (..., n, k) of float64 with the
    same leading shape: with *compiled*, in one compiled loop, NumPy's call for the systems the
    loop hands back (module docstring); any other input goes to NumPy as it is."""
    A, B = np.asarray(A), np.asarray(B)
    if not compiled or A.dtype != np.float64 or B.dtype != np.float64 or A.ndim < 3 or B.ndim != A.ndim \
            or B.shape[:-1] != A.shape[:-1] or A.shape[-1] != A.shape[-2] or A.size == 0 or B.size == 0:
        return np.linalg.solve(A, B)
    lead, n, k = A.shape[:-2], A.shape[-1], B.shape[-1]
    flat_A, flat_B = np.ascontiguousarray(A).reshape(-1, n, n), np.ascontiguousarray(B).reshape(-1, n, k)
    X = np.empty((flat_A.shape[0], n, k))
    done = compiled_pass()(flat_A, flat_B, X)
    if not done.all():
        rest = ~done
        X[rest] = np.linalg.solve(flat_A[rest], flat_B[rest])
    return X.reshape(*lead, n, k)


def quadratic_forms(S: np.ndarray, v: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """vᵀ S⁻¹ v of the *rows* (indices) of S (N, m, m) and v (N, m), by NumPy's solve: NaN for a
    system NumPy finds singular, and that one neither stops the others nor changes their numbers."""
    try:
        x = np.linalg.solve(S[rows], v[rows][:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:  # some S is singular: system by system, NaN for those
        x = np.full((len(rows), v.shape[1]), np.nan)
        for i, r in enumerate(rows):
            with contextlib.suppress(np.linalg.LinAlgError):
                x[i] = np.linalg.solve(S[r], v[r])
    return np.einsum("ni,ni->n", v[rows], x)
