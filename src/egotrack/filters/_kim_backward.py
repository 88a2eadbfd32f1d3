"""The IMM smoother's backward recursion (:func:`egotrack.filters.imm_smoother.smooth_imm`, Kim's
steps 2 and 3), compiled (numba) for an IMM on the numba backend: per step and pair of modes the
NumPy form is some ten small array calls, per step and mode a moment match. The NumPy form stays
the reference (and the NumPy backend's path); ``tests/test_imm.py`` holds the two equal.

The modes' arrays come stacked, each padded with zeros to the largest state dimension ``n``
(``dims`` gives each mode's own); only the leading ``dims[i]`` entries of mode i are read or
written.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import cached_jit
from .._wrap import wrap as _wrap
from ._moment_match import moment_match as _match


@cached_jit
def backward(mu, markov, xs, Ps, x_pred, P_pred, gain, dims, identity, angles, ipsi, sign):  # pragma: no cover
    """Smoothed mode probabilities and mode-matched estimates, as the NumPy form.

    Parameters
    ----------
    mu : (K, N, M) the filtered mode probabilities; markov : (M, M);
    xs : (M, K, N, n), Ps : (M, K, N, n, n) the filtered mode estimates (copied, not changed);
    x_pred : (M, M, K - 1, N, n), P_pred : (M, M, K - 1, N, n, n), gain : (M, M, K - 1, N, n, n)
    per pair (i, j): mode i's estimate at step k predicted through mode j's dynamics, and the gain
    G^{ij} (n_i × n_j) of :func:`~egotrack.filters.imm_smoother._gain`;
    dims : (M,) int; identity : (M, M) bool, pairs without a state conversion;
    angles : (M, n) bool, each mode's angle components; ipsi : (M,) int and sign : (M, n) float,
    each mode's heading symmetry (-1: none).

    Returns
    -------
    (xs, Ps, mu_s)
        The smoothed mode estimates (M, K, N, n) and (M, K, N, n, n) and mode probabilities
        (K, N, M): per step, Kim's U_k^{ij}, mu_{k|K}^i = Σ_j U^{ij}, the one-step corrections
        x^{ij} = x_k^i + G (x_{k+1|K}^j - x_{k+1|k}^{ij}) (after a converted prediction the
        smoothed x_{k+1|K}^j taken to its heading branch first), P^{ij} = P_k^i + G (P_{k+1|K}^j -
        P_{k+1|k}^{ij}) Gᵀ symmetrised, moment-matched over j with the weights U^{ij} / mu_{k|K}^i
        (a mode whose smoothed probability is not positive keeps its own pair).
    """
    K, N, M = mu.shape
    n = xs.shape[3]
    xs = xs.copy()
    Ps = Ps.copy()
    mu_s = mu.copy()
    u = np.empty(M)  # Kim's U_k^{ij} of one mode i and track
    ratio = np.empty((N, M))
    xn = np.empty(n)
    D = np.empty((n, n))
    GD = np.empty((n, n))
    for k in range(K - 2, -1, -1):
        for t in range(N):  # mu_{k+1|K}^j / c_{k+1}^j, the forward prediction c = mu_k Π (zero where c is)
            for j in range(M):
                c = 0.0
                for a in range(M):
                    c += mu[k, t, a] * markov[a, j]
                ratio[t, j] = mu_s[k + 1, t, j] / c if c > 0 else 0.0
        for i in range(M):
            ni = dims[i]
            w = np.empty((N, M))
            ref = np.empty(N, np.intp)
            cand_x = np.empty((N, M, ni))
            cand_P = np.empty((N, M, ni, ni))
            for t in range(N):
                total = 0.0
                for j in range(M):
                    u[j] = mu[k, t, i] * markov[i, j] * ratio[t, j]
                    total += u[j]
                mu_s[k, t, i] = total
                best = 0
                for j in range(M):
                    w[t, j] = u[j] / total if total > 0 else (1.0 if j == i else 0.0)
                    if w[t, j] > w[t, best]:
                        best = j
                ref[t] = best
                for j in range(M):
                    nj = dims[j]
                    flip = False
                    if not identity[i, j] and ipsi[j] >= 0:
                        flip = abs(_wrap(xs[j, k + 1, t, ipsi[j]] - x_pred[i, j, k, t, ipsi[j]])) > math.pi / 2
                    for c in range(nj):  # x_{k+1|K}^j on the prediction's branch, minus the prediction
                        v = xs[j, k + 1, t, c]
                        if flip:
                            v = _wrap(v + math.pi) if c == ipsi[j] else v * sign[j, c]
                        dc = v - x_pred[i, j, k, t, c]
                        xn[c] = _wrap(dc) if angles[j, c] else dc
                    for a in range(ni):
                        s = 0.0
                        for c in range(nj):
                            s += gain[i, j, k, t, a, c] * xn[c]
                        xa = xs[i, k, t, a] + s
                        cand_x[t, j, a] = _wrap(xa) if angles[i, a] else xa
                    for a in range(nj):
                        for b in range(nj):
                            p = Ps[j, k + 1, t, a, b]
                            if flip:
                                p *= sign[j, a] * sign[j, b]
                            D[a, b] = p - P_pred[i, j, k, t, a, b]
                    for a in range(ni):
                        for b in range(nj):
                            s = 0.0
                            for c in range(nj):
                                s += gain[i, j, k, t, a, c] * D[c, b]
                            GD[a, b] = s
                    for a in range(ni):
                        for b in range(ni):
                            s = 0.0
                            for c in range(nj):
                                s += GD[a, c] * gain[i, j, k, t, b, c]
                            cand_P[t, j, a, b] = Ps[i, k, t, a, b] + s
            # the moment match symmetrises each candidate (its covariance term is (P + Pᵀ) / 2)
            angles_i = np.empty(ni, np.bool_)  # mode i's rows, copied by hand (no slices: numba compiles
            sign_i = np.empty(ni)  # those slowly, and their layout would need another moment match)
            for a in range(ni):
                angles_i[a] = angles[i, a]
                sign_i[a] = sign[i, a]
            mean, cov = _match(w, cand_x, cand_P, angles_i, ipsi[i], sign_i, ref)
            for t in range(N):
                for a in range(ni):
                    xs[i, k, t, a] = mean[t, a]
                    for b in range(ni):
                        Ps[i, k, t, a, b] = cov[t, a, b]
    return xs, Ps, mu_s


def prepare() -> None:
    """Compile the backward pass (or load it from numba's cache) for the arrays
    :func:`~egotrack.filters.imm_smoother.smooth_imm` passes it: float64, int64 and bool in C
    order, writable (it hands over copies)."""
    m, n = 1, 1
    backward(np.ones((2, 1, m)), np.ones((m, m)), np.zeros((m, 2, 1, n)), np.ones((m, 2, 1, n, n)),
             np.zeros((m, m, 1, 1, n)), np.ones((m, m, 1, 1, n, n)), np.zeros((m, m, 1, 1, n, n)),
             np.ones(m, dtype=np.int64), np.ones((m, m), dtype=np.bool_), np.zeros((m, n), dtype=np.bool_),
             np.full(m, -1, dtype=np.int64), np.ones((m, n)))
