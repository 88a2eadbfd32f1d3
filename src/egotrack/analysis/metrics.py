"""Estimation metrics of the study (section "Comparison of estimation errors").

Delta_jk = || p_rel_estimated - r (p_t - p_ego) ||, the Euclidean error of the estimated
relative position at step k of trajectory j (the paper prints a square root of the norm;
its text says Euclidean error: docs/paper-discrepancies.md). Aggregates: av_j(max_k Delta_jk),
av_j(av_k Delta_jk), RMSE = sqrt(av_jk Delta_jk^2), and the averages of NEES and NIS.
"""

from __future__ import annotations

import numpy as np

from ..filters.core import wrap
from ..symbolic.models import is_angle_name


def position_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Delta: (..., 2+) estimates and true relative positions -> (...) Euclidean errors."""
    return np.hypot(estimate[..., 0] - truth[..., 0], estimate[..., 1] - truth[..., 1])


def nees(truth: np.ndarray, estimate: np.ndarray, P: np.ndarray, angle_indices=()) -> np.ndarray:
    """Normalised estimation error squared e^T P^-1 e, angles wrapped; (..., n) -> (...)."""
    e = truth - estimate
    for i in angle_indices:
        e[..., i] = wrap(e[..., i])
    return np.einsum("...i,...i->...", e, np.linalg.solve(P, e[..., None])[..., 0])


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
    x[..., ipsi] = np.where(flip, wrap(x[..., ipsi] + np.pi), x[..., ipsi])
    if P is not None:
        P = P.copy()
        P[flip] *= np.outer(sign, sign)
    return x, P


def summarize(delta: np.ndarray, nees_values: np.ndarray | None = None, nis: np.ndarray | None = None) -> dict:
    """Table I figures from Delta (J trajectories, K steps) and optional NEES/NIS (J, K)."""
    out = {
        "av_max_error_m": float(np.mean(np.max(delta, axis=1))),
        "av_mean_error_m": float(np.mean(np.mean(delta, axis=1))),
        "rmse_m": float(np.sqrt(np.mean(delta**2))),
    }
    if nees_values is not None:
        out["anees"] = float(np.mean(nees_values))
    if nis is not None:
        out["anis"] = float(np.nanmean(nis))
    return out
