"""Estimation metrics (section "Comparison of estimation errors") and consistency statistics.

Delta_jk = || p_rel_estimated - r (p_t - p_ego) ||, the Euclidean error of the estimated
relative position at step k of trajectory j (the paper prints a square root of the norm;
its text says Euclidean error: docs/paper-discrepancies.md). Aggregates: av_j(max_k Delta_jk),
av_j(av_k Delta_jk), RMSE = sqrt(av_jk Delta_jk^2), and the averages of NEES and NIS.
"""

from __future__ import annotations

import numpy as np

from .. import validation as check
from .._batched_solve import solve as batched_solve
from ..codegen.generate import default_backend
from ..errors import InputError
from ..geometry import wrap_angle
from ..symbolic.models import is_angle_name


def position_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Delta: (..., 2+) estimates and true relative positions -> (...) Euclidean errors."""
    return np.hypot(estimate[..., 0] - truth[..., 0], estimate[..., 1] - truth[..., 1])


def nees(truth: np.ndarray, estimate: np.ndarray, P: np.ndarray, angle_indices=(), *,
         compiled: bool | None = None) -> np.ndarray:
    """Normalised estimation error squared e^T P^-1 e, angles wrapped; (..., n) -> (...).
    ``compiled``: the solves in one compiled loop (:mod:`egotrack._batched_solve`), default on
    the numba backend (:func:`~egotrack.codegen.generate.default_backend`)."""
    truth, estimate, P = (check.numbers(name, v, copy=False)  # (read only: e below is new)
                          for name, v in (("truth", truth), ("estimate", estimate), ("P", P)))
    try:  # (broadcast, as NumPy's arithmetic does: one truth for many estimates, one P for all)
        e = truth - estimate
        if e.ndim < 1 or P.ndim < 2 or P.shape[-2:] != (e.shape[-1],) * 2:
            raise ValueError
        shape = np.broadcast_shapes(e.shape, P.shape[:-1])
        if e.shape != shape:  # (a copy of the broadcast: the angles are wrapped in place below)
            e = np.array(np.broadcast_to(e, shape))
        P = np.broadcast_to(P, (*shape, shape[-1]))
    except ValueError:
        raise InputError(f"truth, estimate, P: expected (..., n), (..., n) and (..., n, n) that broadcast, got "
                         f"{truth.shape}, {estimate.shape} and {P.shape}") from None
    for i in angle_indices:
        e[..., i] = wrap_angle(e[..., i])
    if compiled is None:
        compiled = default_backend() == "numba"
    try:
        out = np.einsum("...i,...i->...", e, batched_solve(P, e[..., None], compiled)[..., 0])
    except np.linalg.LinAlgError:
        raise InputError("P: a singular covariance (NEES needs P positive definite)") from None
    negative = np.argwhere(out < -1e-9)
    if negative.size:  # (e P⁻¹ e < 0, beyond rounding: P is not positive definite there)
        raise InputError(f"P: not positive definite at index {tuple(int(i) for i in negative[0])} (its NEES is "
                         f"{float(out[tuple(negative[0])]):.3g})")
    return out


def canonical_heading(x: np.ndarray, P: np.ndarray | None, state_names) -> tuple[np.ndarray, np.ndarray | None]:
    """Resolve the exact symmetry of heading models: (psi, v, a) and (psi + pi, -v, -a) describe
    the same motion (CTRA: v cos psi = (-v) cos(psi + pi), d(-v)/dt = -a). States with v < 0 are
    mapped to v >= 0 (covariance by the same linear map), so that errors compare like with
    like; states without a speed component pass through."""
    names = list(state_names)
    if "v" not in names or not any(is_angle_name(n) for n in names):
        return x, P
    iv = names.index("v")
    ipsi = next(i for i, n in enumerate(names) if is_angle_name(n))
    flip = x[..., iv] < 0
    if not np.any(flip):
        return x, P
    sign = np.ones(len(names))
    sign[iv] = -1.0
    if "a" in names:
        sign[names.index("a")] = -1.0
    x = x.copy()
    x[flip] *= sign
    x[..., ipsi] = np.where(flip, wrap_angle(x[..., ipsi] + np.pi), x[..., ipsi])
    if P is not None:
        P = P.copy()
        P[flip] *= np.outer(sign, sign)
    return x, P


def summarize(delta: np.ndarray, nees_values: np.ndarray | None = None, nis: np.ndarray | None = None) -> dict:
    """Table I figures from Delta (J trajectories, K steps) (:func:`error_metrics`) and the
    averages of optional NEES and NIS (J, K)."""
    m = error_metrics(np.asarray(delta).T)
    out = {k: m[k] for k in ("av_max_error_m", "av_mean_error_m", "rmse_m")}
    if nees_values is not None:
        out["anees"] = float(np.mean(nees_values))
    if nis is not None:
        out["anis"] = float(np.nanmean(nis))
    return out


def chi2_interval(dim: float, level: float = 0.95) -> tuple[float, float]:
    """The two-sided *level* interval of a chi-square variable with *dim* degrees of freedom."""
    level = check.number("level", level)
    if not 0 < level < 1:
        raise InputError(f"level: expected a coverage in (0, 1), got {level!r}")
    a = (1 - level) / 2
    return chi2_quantile(a, dim), chi2_quantile(1 - a, dim)


def chi2_quantile(probability: float, dim: float) -> float:
    """The *probability* quantile of a chi-square variable with *dim* degrees of freedom:
    ``scipy.stats.chi2.ppf``'s own formula, 2 P⁻¹(dim/2, probability) with P the regularised
    lower incomplete gamma function (the same bits), from ``scipy.special`` alone: importing
    ``scipy.stats`` takes about half a second, a tenth of a warm ``egotrack reproduce``."""
    from scipy.special import gammaincinv

    dim, probability = check.number("dim", dim), check.number("probability", probability)
    if not (np.isfinite(dim) and dim > 0):
        raise InputError(f"dim: expected degrees of freedom > 0, got {dim!r}")
    if not 0 <= probability <= 1:
        raise InputError(f"probability: expected a probability in [0, 1], got {probability!r}")
    return float(2 * gammaincinv(dim / 2, probability))


def anees_interval(samples_per_sequence, dim: int, level: float = 0.95) -> tuple[float, float]:
    """The two-sided *level* interval of ANEES for a consistent filter, pooled over independent
    sequences (trajectories, tracks) whose NEES values are correlated in time.

    Within a sequence the values are taken as fully correlated (the conservative end: the
    interval is that of one sample per sequence), so ANEES is a
    weighted mean of independent chi-square(dim) variables with weights L_i (the number of
    values sequence i contributed). Matching its variance (Welch-Satterthwaite) gives
    M_eff = (Σ L_i)² / Σ L_i² sequences and the interval chi2(M_eff dim) / M_eff; for equal
    lengths M_eff = M, the exact per-step interval of the paper's study (tests/test_filters.py).
    For unequal lengths the moment match is an approximation: a review's Monte Carlo draws of the
    fully correlated model covered 95.1-96.8 % (lengths 5 to 2000), and an end can sit slightly
    inside the exact quantile (6.757 against 6.82 for lengths 10, 100, 1000 and 5).

    Parameters
    ----------
    samples_per_sequence : array_like of int
        How many NEES values each sequence contributed (zeros are ignored).
    dim : int
        The NEES's dimension (degrees of freedom of one value).
    level : float
        Coverage of the interval (default 0.95).

    Returns
    -------
    (float, float)
        Lower and upper ends; (nan, nan) if no sequence contributed.

    Examples
    --------
    >>> from egotrack.analysis.metrics import anees_interval
    >>> lo, hi = anees_interval([100] * 4, 2)   # 4 tracks of 100 steps: chi2(8) / 4
    >>> round(lo, 3), round(hi, 3)
    (0.545, 4.384)
    """
    L = check.numbers("samples_per_sequence", samples_per_sequence).ravel()
    if not np.all(np.isfinite(L) & (L >= 0)):
        raise InputError(f"samples_per_sequence: expected counts >= 0, got {samples_per_sequence!r}")
    L = L[L > 0]
    if L.size == 0:
        return float("nan"), float("nan")
    m_eff = L.sum() ** 2 / np.sum(L**2)
    lo, hi = chi2_interval(m_eff * dim, level)
    return float(lo / m_eff), float(hi / m_eff)


def error_metrics(delta: np.ndarray) -> dict:
    """The study's figures from Δ (K steps, N tracks), NaN where a track was not evaluated:
    av_n(max_k Δ), av_n(av_k Δ) over tracks, RMSE over all evaluated steps."""
    ok = np.isfinite(delta)
    keep = ok.any(axis=0)
    if not np.any(keep):
        return {"av_max_error_m": None, "av_mean_error_m": None, "rmse_m": None, "tracks": 0, "steps": 0}
    d = delta if np.all(keep) else delta[:, keep]
    if np.all(ok[:, keep]):  # nothing masked (the study): plain reductions, no copies
        track_max, track_mean, mean_square = d.max(axis=0), d.mean(axis=0), np.mean(d**2)
    else:
        track_max, track_mean, mean_square = np.nanmax(d, axis=0), np.nanmean(d, axis=0), np.nanmean(d**2)
    return {"av_max_error_m": float(np.mean(track_max)), "av_mean_error_m": float(np.mean(track_mean)),
            "rmse_m": float(np.sqrt(mean_square)), "tracks": int(keep.sum()), "steps": int(ok.sum())}


def nis_metrics(nis: np.ndarray, innovation: np.ndarray | None, dim: int) -> dict:
    """Mean and median NIS against its dimension, the fraction inside the two-sided 95 %
    chi-square interval, and (given the innovations) their mean and standard deviation per
    component; NaN NIS values (nothing measured) are left out."""
    ok = np.isfinite(nis)
    v = nis[ok]
    if v.size == 0:
        return {"nis_mean": None, "nis_dim": dim, "nis_in_95_fraction": None, "samples": 0}
    lo, hi = chi2_interval(dim)
    out = {"nis_mean": float(v.mean()), "nis_median": float(np.median(v)), "nis_dim": dim,
           "nis_in_95_fraction": float(np.mean((v >= lo) & (v <= hi))), "chi2_95_interval": [lo, hi]}
    if innovation is not None:
        inn = innovation[ok]  # the filter reports 0, not NaN, where nothing was measured
        inn = inn[np.all(np.isfinite(inn), axis=1)]
        out.update({"innovation_mean": inn.mean(axis=0).tolist(), "innovation_std": inn.std(axis=0).tolist(),
                    "innovation_robust_std": (1.4826 * np.median(np.abs(inn - np.median(inn, axis=0)),
                                                                 axis=0)).tolist()})
    out["samples"] = int(v.size)
    return out


def estimate_position_noise(tracks, max_gap_s: float = 0.15) -> dict:
    """Noise level of sampled positions from second differences: for a smooth motion sampled at
    a near-constant step, ``z[i+1] - 2 z[i] + z[i-1]`` is dominated by white measurement noise,
    whose variance it multiplies by 6 (the motion adds ``a Δt²``, ~1 cm at 10 Hz). Robust scale:
    1.4826 · MAD / √6 per component, pooled over *tracks* (sequences of Track)."""
    parts = []
    for tr in tracks:
        if len(tr) < 3:
            continue
        dt = np.diff(tr.t)
        ok = (dt[:-1] <= max_gap_s) & (dt[1:] <= max_gap_s) & (np.abs(dt[1:] - dt[:-1]) <= 0.25 * dt[1:])
        p = np.column_stack([tr.x, tr.y])
        d2 = p[2:] - 2 * p[1:-1] + p[:-2]
        parts.append(d2[ok])
    d2 = np.concatenate(parts) if parts else np.zeros((0, 2))
    if d2.shape[0] < 10:
        return {"sigma_x_m": None, "sigma_y_m": None, "second_differences": int(d2.shape[0])}
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    sig = 1.4826 * mad / np.sqrt(6)
    return {"sigma_x_m": float(sig[0]), "sigma_y_m": float(sig[1]), "second_differences": int(d2.shape[0]),
            "method": "1.4826 * MAD(second differences) / sqrt(6), per component"}
