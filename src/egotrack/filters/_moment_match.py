"""Moment matching of batched Gaussian mixtures (:func:`egotrack.filters.mixture.moment_match`),
compiled (numba) for filters on the numba backend: the IMM matches mixtures of a few components
for a few tracks several times per step, and the NumPy form is some twenty small array calls per
match. The NumPy form stays the reference (and the NumPy backend's path); ``tests/test_imm.py``
holds the two equal."""

from __future__ import annotations

import math

import numpy as np

from .._jit import cached_jit
from .._wrap import wrap as _wrap


@cached_jit(inline="always")
def match_track(t, r, w, means, covs, angles, ipsi, sign, mean, cov, d, flip, shift):  # pragma: no cover
    """Mixture *t*'s moment match about its component *r* (in range) into ``mean[t]`` and
    ``cov[t]``, with the scratch arrays *d* (K, n), *flip* (K,) and *shift* (n,): the loop of
    :func:`moment_match` (the arguments as there), inlined where it is called (the IMM update's
    mixture step, :mod:`._imm_update`, matches its measurement mixture so)."""
    K, n = means.shape[1], means.shape[2]
    has_covs = covs.shape[0] > 0
    for k in range(K):
        f = ipsi >= 0 and abs(_wrap(means[t, k, ipsi] - means[t, r, ipsi])) > math.pi / 2
        flip[k] = f
        for i in range(n):
            v = means[t, k, i]
            if f:
                v = _wrap(v + math.pi) if i == ipsi else v * sign[i]
            di = v - means[t, r, i]  # the reference itself is never flipped
            d[k, i] = _wrap(di) if angles[i] else di
    for i in range(n):
        s = 0.0
        for k in range(K):
            s += w[t, k] * d[k, i]
        shift[i] = s
        m = means[t, r, i] + s
        mean[t, i] = _wrap(m) if angles[i] else m
    for i in range(n):
        for j in range(i, n):
            s = 0.0
            for k in range(K):
                c = (d[k, i] - shift[i]) * (d[k, j] - shift[j])
                if has_covs:  # the symmetric part, as the NumPy form's symmetrisation
                    p = 0.5 * (covs[t, k, i, j] + covs[t, k, j, i])
                    c += p * sign[i] * sign[j] if flip[k] else p
                s += w[t, k] * c
            cov[t, i, j] = s
            cov[t, j, i] = s


@cached_jit
def moment_match(w, means, covs, angles, ipsi, sign, ref_index):  # pragma: no cover - compiled
    """Mean (N, n) and covariance (N, n, n) of N mixtures of K Gaussians each.

    Parameters
    ----------
    w : (N, K) float, the weights; means : (N, K, n) float; covs : (N, K, n, n) float, or
    (0, 0, 0, 0) for none (the spread of the means only); angles : (n,) bool, the components whose
    differences and mean are wrapped to (-π, π]; ipsi : int, the heading of the heading symmetry
    (-1: none) and sign : (n,) float its sign per component; ref_index : (N,) int, the component
    each mixture's differences are taken about.

    Returns
    -------
    (mean, cov)
        As the NumPy form: components whose heading differs from the reference's by more than
        π/2 first taken to its branch, x = ref + Σ w d, P = Σ w (P_k + e eᵀ), e = d - Σ w d,
        symmetric (the upper triangle, mirrored).
    """
    N, K, n = means.shape
    mean = np.empty((N, n))
    cov = np.empty((N, n, n))
    d = np.empty((K, n))
    flip = np.empty(K, np.bool_)
    shift = np.empty(n)
    for t in range(N):
        r = ref_index[t]
        if r < 0:  # from the end, as NumPy's indexing
            r += K
        if r < 0 or r >= K:
            raise IndexError("reference: a component index out of range")
        match_track(t, r, w, means, covs, angles, ipsi, sign, mean, cov, d, flip, shift)
    return mean, cov
