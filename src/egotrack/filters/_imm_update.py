"""The IMM update's mixture step (:meth:`egotrack.filters.imm.InteractingMultipleModel.update`
after the modes' own updates), compiled (numba) for an IMM on the numba backend: the mode
probabilities (11.6.6-15, in logarithms), the mixture's log-likelihood, the moment-matched
predictive measurement, its innovation and NIS, and the tracks' status. The NumPy form
(``imm._mixture_update``) is some thirty small array calls per step, which at a few tracks cost
more than the modes' fused EKF steps; it stays the reference (and the NumPy backend's path), and
``tests/test_imm.py`` holds the two equal."""

from __future__ import annotations

import functools
import math

import numba
import numpy as np

from .._batched_solve import quadratic_forms, solve_system
from .._jit import cached_njit
from .._wrap import wrap as _wrap
from ._moment_match import match_track


def _mixture_update(c, ll, mask, z, pred, S_modes, status_modes, angles, from_innovation,  # pragma: no cover
                    mu, log_likelihood, innovation, S, nis, used, status, deferred):
    """The mixture's update of N tracks with M modes and m-dimensional measurements, into the
    outputs given (:func:`mixture_update` for the arguments and results), *deferred* True where
    the NIS's system is left to NumPy (its NIS NaN here); False, with the outputs not filled, where
    a mode's innovation is not finite at a measured track (*from_innovation*)."""
    N, M = c.shape
    m = z.shape[1]
    nu3 = innovation.reshape((N, m, 1))  # the solve's right-hand sides, a view
    x3 = np.empty((N, m, 1))
    lu = np.empty((m, m))
    col = np.empty(m)
    zm = np.empty((N, M, m))  # each mode's predicted measurement
    z_mix = np.empty((N, m))
    d = np.empty((M, m))
    flip = np.empty(M, np.bool_)
    shift = np.empty(m)
    ones = np.ones(m)
    for t in range(N):
        for j in range(M):
            for i in range(m):
                if not from_innovation:
                    zm[t, j, i] = pred[t, j, i]
                elif not mask[t]:
                    zm[t, j, i] = 0.0
                elif math.isfinite(pred[t, j, i]):
                    zm[t, j, i] = z[t, i] - pred[t, j, i]
                else:
                    return False
    for t in range(N):
        # the predictive measurement mixture: weights c, about the mode of the largest c (the first of
        # equals), no heading symmetry
        r = 0
        for j in range(1, M):
            if c[t, j] > c[t, r]:
                r = j
        match_track(t, r, c, zm, S_modes, angles, -1, ones, z_mix, S, d, flip, shift)
        code = status_modes[t, 0]
        for j in range(1, M):
            code = max(code, status_modes[t, j])
        status[t] = code
        finite = False
        for j in range(M):
            finite = finite or math.isfinite(ll[t, j])
        u = mask[t] and finite
        used[t] = u
        deferred[t] = False
        # the mode probabilities and the mixture density, about the largest log-term
        top = 0.0
        if u:
            top = -math.inf
            for j in range(M):
                cj = c[t, j]  # (log written out where NumPy's and numba's give -inf or NaN, plain Python raises)
                log_c = math.log(cj) if cj > 0.0 else (-math.inf if cj == 0.0 else math.nan)
                lj = log_c + (ll[t, j] if math.isfinite(ll[t, j]) else -math.inf)
                mu[t, j] = lj
                top = max(top, lj)
            if not math.isfinite(top):
                top = 0.0
            total = 0.0
            for j in range(M):
                e = math.exp(mu[t, j] - top)
                mu[t, j] = e
                total += e
            for j in range(M):  # every term zero (no mode with c > 0 explains it): NaN, as 0/0
                mu[t, j] = mu[t, j] / total if total > 0.0 else math.nan
            log_likelihood[t] = top + (math.log(total) if total > 0.0 else -math.inf)
        else:
            for j in range(M):
                mu[t, j] = c[t, j]
            log_likelihood[t] = math.nan
        for i in range(m):
            nu = (z[t, i] if mask[t] else 0.0) - z_mix[t, i]
            innovation[t, i] = (_wrap(nu) if angles[i] else nu) if u else 0.0
        if not u:
            nis[t] = math.nan
            for i in range(m):
                innovation[t, i] = math.nan
            continue
        # NIS = νᵀ S⁻¹ ν by the batched solves' LU; a system whose pivot it leaves to NumPy is deferred
        if solve_system(S, nu3, x3, t, lu, col):
            s = 0.0
            for i in range(m):
                s += innovation[t, i] * x3[t, i, 0]
            nis[t] = s
        else:
            nis[t] = math.nan
            deferred[t] = True
    return True


def _array(dtype, ndim: int):
    return numba.types.Array(dtype, ndim, "C", readonly=True)  # writable arrays convert to it


def _out(dtype, ndim: int):
    return numba.types.Array(dtype, ndim, "C")


#: The one signature: C-contiguous inputs (read-only or not: one compiled form for both), then the outputs.
_SIGNATURE = numba.boolean(
    _array(numba.float64, 2), _array(numba.float64, 2), _array(numba.boolean, 1), _array(numba.float64, 2),
    _array(numba.float64, 3), _array(numba.float64, 4), _array(numba.int8, 2), _array(numba.boolean, 1), numba.boolean,
    _out(numba.float64, 2), _out(numba.float64, 1), _out(numba.float64, 2), _out(numba.float64, 3),
    _out(numba.float64, 1), _out(numba.boolean, 1), _out(numba.int8, 1), _out(numba.boolean, 1))


@functools.cache
def compiled_pass():
    """The compiled step, built (or loaded from numba's cache) on first use; a study's warm-up
    prepares it beside its other compiled loops."""
    return cached_njit(_SIGNATURE, _mixture_update)


def mixture_update(c, ll, mask, z, pred, S_modes, status_modes, angles, from_innovation: bool):
    """The IMM update's mixture step, compiled: the NumPy form's arguments and results.

    Parameters
    ----------
    c : (N, M) the predicted mode probabilities; ll : (N, M) each mode's log-likelihood (NaN
    where the mode did not update the track); mask : (N,) bool, True where the track has a
    measurement; z : (N, m) the measurements (read only where *mask*); pred : (N, M, m) each
    mode's innovation (*from_innovation*: its predicted measurement is z - innovation where
    *mask*, 0 elsewhere) or its predicted measurement itself; S_modes : (N, M, m, m) each mode's
    innovation covariance; status_modes : (N, M) int8; angles : (m,) bool, the angle components.

    Returns
    -------
    (complete, mu, log_likelihood, innovation, S, nis, used, status)
        *complete* False (and the rest None): a mode's innovation is not finite at a track with a
        measurement (*from_innovation* only; the caller asks the modes for their predicted
        measurements and calls again). Else as the NumPy form: used = mask and some mode's
        log-likelihood finite; where used, mu_j = c_j Λ_j / Σ c_l Λ_l and log_likelihood =
        log Σ c_j Λ_j (log-sum-exp about the largest term), else mu = c and NaN; the measurement
        mixture moment-matched with the weights c about the mode of the largest c (angle
        differences and the mean wrapped), S symmetric; the innovation z - z_mix (angles wrapped)
        and NIS νᵀ S⁻¹ ν where used (the batched solves' LU, :func:`egotrack._batched_solve.solve_system`;
        a system it leaves to NumPy, near-singular ones, solved by NumPy as in the NumPy form, NaN where
        NumPy finds it singular), NaN elsewhere; status the largest of the modes'.
    """
    n, m_modes, m = pred.shape
    out = (np.empty((n, m_modes)), np.empty(n), np.empty((n, m)), np.empty((n, m, m)), np.empty(n),
           np.empty(n, dtype=bool), np.empty(n, dtype=np.int8))
    deferred = np.empty(n, dtype=bool)
    if not compiled_pass()(np.ascontiguousarray(c), ll, mask, np.ascontiguousarray(z), pred, S_modes, status_modes,
                           angles, from_innovation, *out, deferred):
        return (False,) + (None,) * 7
    if deferred.any():  # the systems the compiled LU leaves to NumPy, as the batched solves do
        rows = np.flatnonzero(deferred)
        _, _, innovation, S, nis, _, _ = out
        nis[rows] = quadratic_forms(S, innovation, rows)
    return (True, *out)
