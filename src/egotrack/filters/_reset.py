"""The reset of converted components to their prior (:func:`egotrack.filters.core.reset_to_prior`),
compiled (numba) for the IMM's state conversions on the numba backend: in the study's IMM it runs
five times per step and resets something in 84 % of the calls, where the NumPy form's fancy
indexing cost about 60 µs a call. The NumPy form stays the reference (and the NumPy backend's
path); ``tests/test_imm.py`` holds the two equal."""

from __future__ import annotations

import math

import numpy as np

from .._jit import cached_jit


@cached_jit
def reset_to_prior(x, P, cap, prior):  # pragma: no cover - compiled
    """(reset, x_out, P_out): the (N, n) mask of components of x (N, n), P (N, n, n) that are not
    finite or whose variance exceeds cap (n,), and, where any is, copies of x and P with those
    rows and columns of P zero, their variance *prior* (n,) and a non-finite mean 0; else x_out
    and P_out are empty (the caller keeps its arrays)."""
    N, n = x.shape
    reset = np.zeros((N, n), dtype=np.bool_)
    found = False
    for t in range(N):
        for i in range(n):
            d = P[t, i, i]
            if not math.isfinite(d) or d > cap[i] or not math.isfinite(x[t, i]):
                reset[t, i] = True
                found = True
    if not found:
        return reset, np.empty((0, n)), np.empty((0, n, n))
    x_out = x.copy()
    P_out = P.copy()
    for t in range(N):
        for i in range(n):
            if reset[t, i]:
                for j in range(n):
                    P_out[t, i, j] = 0.0
                    P_out[t, j, i] = 0.0
                if not math.isfinite(x_out[t, i]):
                    x_out[t, i] = 0.0
        for i in range(n):
            if reset[t, i]:
                P_out[t, i, i] = prior[i]
    return reset, x_out, P_out


def reset(x, P, cap, prior):
    """:func:`egotrack.filters.core.reset_to_prior` through the compiled loop: (x, P, reset),
    with the caller's x and P themselves where nothing is reset."""
    mask, x_out, P_out = reset_to_prior(x, P, cap, prior)
    return (x_out, P_out, mask) if len(x_out) else (x, P, mask)


def prepare() -> None:
    """Compile the reset (or load it from numba's cache) for the arrays the conversions pass it:
    float64 in C order, writable (the moments kernel's outputs and the caps)."""
    reset_to_prior(np.zeros((1, 1)), np.zeros((1, 1, 1)), np.zeros(1), np.zeros(1))
