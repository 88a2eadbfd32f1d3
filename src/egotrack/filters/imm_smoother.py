"""The fixed-interval IMM smoother, batched: Kim's backward recursion over the IMM's modes.

After a forward pass (:meth:`InteractingMultipleModel.run
<egotrack.filters.imm.InteractingMultipleModel.run>`: mode-matched filtered estimates x_k^i,
P_k^i and mode probabilities mu_k^i), the smoother runs backwards (C.-J. Kim, "Dynamic linear
models with Markov-switching", J. Econometrics 60, 1994; in the notation of K. Murphy,
"Switching Kalman filters", 1998, sec. 5.2), for every pair of a mode i at step k and a mode j
at step k+1:

1. an RTS step through mode j's dynamics from mode i's filtered estimate,

       x_{k+1|k}^{ij} = F_j(T_ij(x_k^i)),    P_{k+1|k}^{ij} = A_j J_ij P_k^i J_ij^T A_j^T + Q_j,
       G^{ij} = P_k^i (A_j J_ij)^T (P_{k+1|k}^{ij})^-1,
       x_{k|K}^{ij} = x_k^i + G^{ij} (x_{k+1|K}^j - x_{k+1|k}^{ij}),
       P_{k|K}^{ij} = P_k^i + G^{ij} (P_{k+1|K}^j - P_{k+1|k}^{ij}) G^{ij T},

   with T_ij the state conversion of :mod:`egotrack.filters.conversion` (identity within a
   state space) and its Jacobian J_ij, so a B estimate is smoothed through C's dynamics by the
   composite map F_C o T_BC; A_j and Q_j are mode j's own (``process.terms``, the EKF's
   prediction: Q = B P_ego B^T + G V G^T, plus what the filter adds);
2. the smoothed mode probabilities, with c_{k+1}^j = sum_i p_ij mu_k^i the forward prediction,

       U_k^{ij} = mu_k^i p_ij mu_{k+1|K}^j / c_{k+1}^j,    mu_{k|K}^i = sum_j U_k^{ij};

3. the mode-conditioned smoothed estimates, moment-matched over j with the weights
   U_k^{ij} / mu_{k|K}^i (:func:`egotrack.filters.mixture.moment_match`), and the combined
   estimate over i in the output state space with the weights mu_{k|K}^i.

The approximations are Kim's: p(x_k | r_k = i, r_{k+1} = j, Z_K) is taken as the one-step RTS
correction of p(x_k | r_k = i, Z_k) (given r_{k+1}, the future depends on x_k only through x_{k+1},
and the mode-matched smoothed density at k+1 stands in for the mixture), and
P(r_k = i | r_{k+1} = j, Z_K) as P(r_k = i | r_{k+1} = j, Z_k): the smoothed mode probabilities
see the future only through mu_{k+1|K}. Where the modes differ only in their process noise the
future's evidence about r_k lies in the states, which step 2 ignores, so the smoothed mode
probabilities stay near the filtered ones; the smoothed means do not suffer from it
(tests/test_imm.py and docs/imm.md measure both against an exact enumeration). With one mode
(or identical modes) it is the EKF's RTS smoother exactly. Where mode i's prediction was
converted into mode j's state space, x_{k+1|K}^j is first taken to its heading branch
(:func:`egotrack.filters.mixture.align_branch`). The forward predictions of all steps
are computed in one batched call per pair (they depend only on the filtered estimates), the
combined estimates in one call after the recursion; only the backward recursion loops over steps,
in one compiled call for an IMM on the numba backend (:mod:`._kim_backward`; the NumPy loop,
``_backward``, is the reference).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .. import validation as check
from .._records import ArrayRecord
from ..errors import InputError
from ..geometry import wrap_angle
from . import _kim_backward
from .core import Gaussian, is_produced, predict, run_space, symmetric
from .imm import IMMHistory, InteractingMultipleModel, check_probabilities, first_bad_probabilities
from .mixture import align_branch, components, difference, moment_match
from .smoother import smoother_gain


@dataclass(frozen=True, eq=False)
class IMMSmoothed(ArrayRecord):
    """Smoothed IMM estimates over K steps for N tracks: the combined ``x`` (K, N, n) and ``P``
    (K, N, n, n) in the output state space, ``mode_probabilities`` (K, N, M) and each mode's
    smoothed estimates ``mode_x`` (M arrays (K, N, n_j)) and ``mode_cov`` (M arrays
    (K, N, n_j, n_j))."""

    x: np.ndarray
    P: np.ndarray
    mode_probabilities: np.ndarray
    mode_x: tuple[np.ndarray, ...]
    mode_cov: tuple[np.ndarray, ...]


def _pair_predictions(imm: InteractingMultipleModel, i: int, j: int, x: np.ndarray, P: np.ndarray, dt: np.ndarray,
                      xe: np.ndarray, pe: np.ndarray, x_j: np.ndarray):
    """For the flattened steps 0..K-2: mode i's filtered (x, P) through T_ij and mode j's
    dynamics: x_pred, P_pred and the cross-covariance of x_k^i with x_{k+1} (N', n_i, n_j);
    a component the conversion cannot determine takes mode j's filtered value *x_j*."""
    conv = imm.conversion(i, j)
    if conv.identity:
        y, Py, cross = x, P, P
    else:
        y, Py, cross = conv.moments(x, P, xe, pe, cross=True, reference=x_j)
    F, A, Q = imm.filters[j].process.terms(y, dt, xe, pe)
    prediction = predict(F, A, Py, Q, imm.models[j].angle_indices)
    return prediction.x, prediction.P, cross @ np.swapaxes(A, 1, 2)


def _pair_probabilities(imm: InteractingMultipleModel, mu: np.ndarray, mu_next: np.ndarray) -> np.ndarray:
    """Kim's U_k^{ij} = P(r_k = i, r_{k+1} = j | Z_K) ~ mu_k^i p_ij mu_{k+1|K}^j / c_{k+1}^j (N, M, M)."""
    c = mu @ imm.markov  # the forward prediction of the mode probabilities at k + 1
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(c > 0, mu_next / c, 0.0)
    return mu[:, :, None] * imm.markov[None] * ratio[:, None, :]


def _checked_history(imm: InteractingMultipleModel, history: IMMHistory) -> IMMHistory:
    """*history* (not a run's own) checked in full: mode probabilities (K, N, M) finite, in
    [0, 1] and summing to one, every mean finite and every covariance symmetric positive
    semi-definite, a fault named by its array, step and track."""
    mu = check.numbers("history.mode_probabilities", history.mode_probabilities)
    if mu.ndim != 3 or mu.shape[2] != imm.n_modes:
        raise InputError(f"history.mode_probabilities: expected (K, N, {imm.n_modes}) for this IMM's "
                         f"{imm.n_modes} modes, got shape {mu.shape}")
    k_steps, n, m = mu.shape
    bad = first_bad_probabilities(mu)  # (the rule mode_probabilities applies, named by step and track)
    if bad is not None:
        check_probabilities(f"history.mode_probabilities: at step {bad[0]}, track {bad[1]}", mu[bad])
    mu = mu / mu.sum(axis=2, keepdims=True)  # (renormalised, as mode_probabilities does)
    if len(history.mode_x) != m or len(history.mode_cov) != m:
        raise InputError(f"history: expected mode_x and mode_cov of {m} modes, got {len(history.mode_x)} and "
                         f"{len(history.mode_cov)}")
    dims = [mm.n for mm in imm.models]
    mode_x = tuple(check.batch_per_step(f"history.mode_x[{j}]", a, dims[j], k_steps, n)
                   for j, a in enumerate(history.mode_x))
    mode_cov = tuple(check.covariance_per_step(f"history.mode_cov[{j}]", a, dims[j], k_steps, n)
                     for j, a in enumerate(history.mode_cov))
    return replace(history, x=check.batch_per_step("history.x", history.x, imm.n, k_steps, n),
                   P=check.covariance_per_step("history.P", history.P, imm.n, k_steps, n),
                   mode_probabilities=mu, mode_x=mode_x, mode_cov=mode_cov)


def smooth_imm(imm: InteractingMultipleModel, history: IMMHistory, dt, *, x_ego=None, P_ego=None) -> IMMSmoothed:
    """The fixed-interval IMM smoother (module docstring) over a forward run.

    Parameters
    ----------
    imm : InteractingMultipleModel
        The IMM that ran forward.
    history : IMMHistory
        Its :meth:`~egotrack.filters.imm.InteractingMultipleModel.run` (with covariances).
    dt : array_like, shape (K,) or (K, N)
        The steps of the forward run (``dt[k]``: from k - 1 to k).
    x_ego, P_ego : array_like
        The ego estimates of the forward run, (K, N, n_ego) and (K, N, n_ego, n_ego), or one per
        step for every track as ``run_filter`` takes them: index k is the start of the step into
        k + 1.

    Returns
    -------
    IMMSmoothed
        Smoothed combined and mode-matched estimates and mode probabilities.

    Raises
    ------
    InputError
        If the history has no covariances, or an array does not match it.
    """
    if not isinstance(history, IMMHistory) or history.mode_cov is None:
        raise InputError("history: expected an IMMHistory with covariances (run with record_covariance=True)")
    space = run_space(history)
    if space is not None and space != imm.spaces:
        raise InputError(f"history: a run of another IMM (state spaces {space}); this IMM's are {imm.spaces}")
    if not is_produced(history):  # a user's history: checked once, as any estimate a user hands in
        history = _checked_history(imm, history)
    mu = history.mode_probabilities
    k_steps, n, m = mu.shape
    if m != imm.n_modes or any(mx.shape[:2] != (k_steps, n) for mx in history.mode_x):
        raise InputError(f"history: {m} modes over ({k_steps}, {n}) steps and tracks do not fit this IMM's "
                         f"{imm.n_modes} modes")
    dts = check.steps_per_step("dt", dt, k_steps, n)  # a fault named by step and track
    ne = imm.model.n_ego
    if x_ego is None or P_ego is None:
        raise InputError("x_ego, P_ego: the relative models' predictions need the ego estimates of the forward run")
    # per step and track, or one per step for every track (as run_filter takes them): checked once
    x_ego = check.batch_per_step("x_ego", x_ego, ne, k_steps, n, one_for_all=True)
    P_ego = check.covariance_per_step("P_ego", P_ego, ne, k_steps, n, one_for_all=True)
    xs = [np.array(a) for a in history.mode_x]
    Ps = [np.array(a) for a in history.mode_cov]
    if k_steps < 2:
        return IMMSmoothed(history.x.copy(), history.P.copy(), mu.copy(), tuple(xs), tuple(Ps))
    rows = (k_steps - 1) * n
    h = dts[1:].reshape(rows)
    xe = x_ego[:-1].reshape(rows, ne)
    pe = P_ego[:-1].reshape(rows, ne, ne)
    dims = [mm.n for mm in imm.models]
    pred = {}
    for i in range(m):
        xf, Pf = xs[i][:-1].reshape(rows, dims[i]), Ps[i][:-1].reshape(rows, dims[i], dims[i])
        for j in range(m):
            xp, Pp, C = _pair_predictions(imm, i, j, xf, Pf, h, xe, pe, xs[j][:-1].reshape(rows, dims[j]))
            # the gains depend on the forward run only: one batched solve per pair for every step
            pred[i, j] = (xp.reshape(k_steps - 1, n, dims[j]), Pp.reshape(k_steps - 1, n, dims[j], dims[j]),
                          smoother_gain(C, Pp, imm.compiled).reshape(k_steps - 1, n, dims[i], dims[j]))
    xs, Ps, mu_s = (_backward_compiled if imm.compiled else _backward)(imm, mu, xs, Ps, pred)
    out_x, out_P = np.empty_like(history.x), np.empty_like(history.P)
    out_x[-1], out_P[-1] = history.x[-1], history.P[-1]
    # the combined estimate row by row (rows are independent): every step but the last at once
    modes = [Gaussian(xs[i][:-1].reshape(rows, dims[i]), Ps[i][:-1].reshape(rows, dims[i], dims[i])) for i in range(m)]
    x_c, P_c = imm.combine(modes, mu_s[:-1].reshape(rows, m), xe, pe)
    out_x[:-1], out_P[:-1] = x_c.reshape(out_x[:-1].shape), P_c.reshape(out_P[:-1].shape)
    return IMMSmoothed(out_x, out_P, mu_s, tuple(xs), tuple(Ps))


def _backward(imm: InteractingMultipleModel, mu: np.ndarray, xs: list[np.ndarray], Ps: list[np.ndarray],
              pred: dict) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Kim's steps 2 and 3 (module docstring) backwards from the last step, in NumPy (the
    reference): the smoothed mode estimates (written into *xs*, *Ps*, each mode's (K, N, n_i)
    and (K, N, n_i, n_i) filtered ones) and mode probabilities (K, N, M); *pred* holds per pair
    (i, j) the predictions x, P (K - 1, N, n_j ...) and gains (K - 1, N, n_i, n_j)."""
    m = imm.n_modes
    mu_s = mu.copy()
    for k in range(mu.shape[0] - 2, -1, -1):
        U = _pair_probabilities(imm, mu[k], mu_s[k + 1])
        mu_s[k] = U.sum(axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            W = U / mu_s[k][:, :, None]
        dead = ~(mu_s[k] > 0)
        if np.any(dead):  # a mode with zero smoothed probability: its own pair (the weight is zero)
            r, i_dead = np.nonzero(dead)
            W[r, i_dead, :] = 0.0
            W[r, i_dead, i_dead] = 1.0
        new_x, new_P = [], []
        for i in range(m):
            cand_x, cand_P = [], []
            for j in range(m):
                xp, Pp, G = (a[k] for a in pred[i, j])
                x_next, P_next = xs[j][k + 1], Ps[j][k + 1]
                if not imm.conversion(i, j).identity:  # a converted prediction: take x_next to its branch
                    x_next, P_next = align_branch(x_next, xp, imm.symmetries[j], P_next)
                diff = difference(x_next, xp, imm.models[j].angle_indices)
                x_ij = xs[i][k] + np.einsum("nab,nb->na", G, diff)
                for a in imm.models[i].angle_indices:
                    x_ij[:, a] = wrap_angle(x_ij[:, a])
                P_ij = Ps[i][k] + G @ (P_next - Pp) @ np.swapaxes(G, 1, 2)
                cand_x.append(x_ij)
                cand_P.append(symmetric(P_ij))
            xm, Pm = moment_match(W[:, i, :], components(cand_x), components(cand_P),
                                  angle_indices=imm.models[i].angle_indices, symmetry=imm.symmetries[i])
            new_x.append(xm)
            new_P.append(Pm)
        for i in range(m):
            xs[i][k], Ps[i][k] = new_x[i], new_P[i]
    return xs, Ps, mu_s


def _backward_compiled(imm: InteractingMultipleModel, mu: np.ndarray, xs: list[np.ndarray], Ps: list[np.ndarray],
                       pred: dict) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """:func:`_backward` in one compiled call (:mod:`._kim_backward`): the modes' arrays stacked,
    padded to the largest state dimension."""
    m, (k_steps, n_tracks) = imm.n_modes, mu.shape[:2]
    dims = [mm.n for mm in imm.models]
    n = max(dims)

    def padded(arrays, lead, trail):
        """Arrays of shapes lead + (d_a...) into one (len, *lead, n ...) array, zero beyond each."""
        out = np.zeros((len(arrays), *lead, *([n] * trail)))
        for a, arr in enumerate(arrays):
            out[(a, *(slice(None),) * len(lead), *(slice(0, d) for d in arr.shape[len(lead):]))] = arr
        return out

    pairs, lead = [(i, j) for i in range(m) for j in range(m)], (k_steps - 1, n_tracks)
    x_pred = padded([pred[p][0] for p in pairs], lead, 1).reshape(m, m, *lead, n)
    P_pred = padded([pred[p][1] for p in pairs], lead, 2).reshape(m, m, *lead, n, n)
    gain = padded([pred[p][2] for p in pairs], lead, 2).reshape(m, m, *lead, n, n)
    angles = np.zeros((m, n), dtype=bool)
    ipsi = np.full(m, -1, dtype=np.int64)
    sign = np.ones((m, n))
    for i, mm in enumerate(imm.models):
        angles[i, [a % dims[i] for a in mm.angle_indices]] = True  # within the mode's own columns
        if imm.symmetries[i] is not None:
            ipsi[i] = imm.symmetries[i][0] % dims[i]
            sign[i, :dims[i]] = imm.symmetries[i][1]
    identity = np.array([[imm.conversion(i, j).identity for j in range(m)] for i in range(m)])
    xs_s, Ps_s, mu_s = _kim_backward.backward(  # writable copies throughout: one compiled signature (prepare)
        np.array(mu, dtype=float), np.array(imm.markov, dtype=float), padded(xs, (k_steps, n_tracks), 1),
        padded(Ps, (k_steps, n_tracks), 2), x_pred, P_pred, gain, np.array(dims, dtype=np.int64), identity, angles,
        ipsi, sign)
    return ([np.ascontiguousarray(xs_s[i, ..., :d]) for i, d in enumerate(dims)],
            [np.ascontiguousarray(Ps_s[i, ..., :d, :d]) for i, d in enumerate(dims)], mu_s)


__all__ = ["IMMSmoothed", "smooth_imm"]
