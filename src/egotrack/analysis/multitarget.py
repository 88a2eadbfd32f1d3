"""Multi-target metrics: GOSPA (with its localisation, missed and false parts), OSPA, identity switches.

Both metrics compare a set of true positions X = {x_1..x_n} with a set of estimates
Y = {y_1..y_m} at one time, with the distance d(x, y) = ||x - y|| cut off at c:

* **GOSPA** (Rahmathullah, García-Fernández, Svensson 2017), α = 2:
  ``d = (min_γ Σ_{(i,j)∈γ} d(x_i, y_j)^p + c^p/2 (n + m - 2|γ|))^(1/p)`` over assignments γ of
  pairs closer than c. Its p-th power splits into ``localisation = Σ_γ d^p``,
  ``missed = c^p/2 · (truths left out)`` and ``false = c^p/2 · (estimates left out)``, so
  ``d^p = localisation + missed + false`` — the parts are in m^p, as Stone Soup's
  ``GOSPAMetric`` reports them (the tests compare both on random sets).
* **OSPA** (Schuhmacher, Vo, Vo 2008): ``((min_π Σ min(d, c)^p + c^p (N - M)) / N)^(1/p)`` with
  N = max(n, m), M = min(n, m); 0 when both sets are empty.
* **identity switches** (as CLEAR-MOT counts them): a truth that was last matched to one
  track and is now matched to another;
* **CLEAR-MOT and HOTA** through the maintained TrackEval package (optional,
  :func:`clear_mot_hota`).

The optimal assignment is SciPy's ``linear_sum_assignment`` on ``min(d, c)^p``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .. import validation as check
from .._records import ArrayRecord
from ..errors import EgotrackError, InputError


@dataclass(frozen=True, eq=False)
class GOSPA(ArrayRecord):
    """GOSPA at one time: ``distance`` (m), its p-th power split into ``localisation``, ``missed`` and
    ``false`` (m^p), and ``assignment`` (n,): for each truth the index of its estimate, -1 if none."""

    distance: float
    localisation: float
    missed: float
    false: float
    assignment: np.ndarray


def _points(name: str, value) -> np.ndarray:
    arr = check.numbers(name, value)
    if arr.size == 0:  # an empty set, whatever its shape ([] or (0, d))
        return arr.reshape(0, arr.shape[-1] if arr.ndim == 2 else 0)
    if arr.ndim != 2:
        raise InputError(f"{name}: expected shape (N, d) points, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: non-finite coordinates")
    return arr


def _check(c: float, p: float) -> None:
    c, p = check.number("c", c), check.number("p", p)
    if not (np.isfinite(c) and c > 0):
        raise InputError(f"c: expected a cut-off distance > 0, got {c!r}")
    if not (np.isfinite(p) and p >= 1):
        raise InputError(f"p: expected an exponent 1 <= p < inf, got {p!r}")
    if p * np.log(c) > 700:  # (c**p beyond double precision: an OverflowError had come from inside)
        raise InputError(f"c, p: c**p = {c!r}**{p!r} is beyond double precision")


def _distances(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    if X.shape[1] != Y.shape[1]:
        raise InputError(f"truth and estimates: points of different dimension ({X.shape[1]} and {Y.shape[1]})")
    return np.sqrt(np.sum((X[:, None, :] - Y[None, :, :]) ** 2, axis=2))


def gospa(truth, estimates, c: float, p: float = 2.0) -> GOSPA:
    """GOSPA (α = 2) between true points and estimates at one time.

    Parameters
    ----------
    truth : array_like, shape (n, d)
        True positions (n may be 0).
    estimates : array_like, shape (m, d)
        Estimated positions (m may be 0).
    c : float
        Cut-off distance (m), > 0: a pair farther apart counts as one missed and one false target.
    p : float
        Exponent, 1 <= p < inf (default 2).

    Returns
    -------
    GOSPA
        The distance and its parts (module docstring).

    Raises
    ------
    InputError
        On non-finite points, mismatched dimensions, c <= 0 or p < 1.

    Examples
    --------
    >>> from egotrack.analysis.multitarget import gospa
    >>> g = gospa([[0.0, 0.0], [10.0, 0.0]], [[0.0, 1.0]], c=5.0)
    >>> round(g.distance ** 2, 6), g.localisation, g.missed, g.false
    (13.5, 1.0, 12.5, 0.0)
    """
    _check(c, p)
    X, Y = _points("truth", truth), _points("estimates", estimates)
    half = c**p / 2
    assignment = np.full(X.shape[0], -1)
    if X.shape[0] == 0 or Y.shape[0] == 0:
        missed, false, loc = half * X.shape[0], half * Y.shape[0], 0.0
    else:
        d = _distances(X, Y)
        cost = np.minimum(d, c) ** p
        rows, cols = linear_sum_assignment(cost)
        # paired: nearer than c. (Testing cost < c**p let a pair at d >= c through where NumPy's
        # power and Python's differ by an ulp: 5 % of cut-offs at p = 3, found by review.)
        paired = d[rows, cols] < c
        assignment[rows[paired]] = cols[paired]
        n_pairs = int(np.sum(paired))
        loc = float(np.sum(cost[rows[paired], cols[paired]]))
        missed, false = half * (X.shape[0] - n_pairs), half * (Y.shape[0] - n_pairs)
    return GOSPA(float((loc + missed + false) ** (1 / p)), loc, float(missed), float(false), assignment)


def ospa(truth, estimates, c: float, p: float = 2.0) -> float:
    """OSPA distance (m) between true points and estimates at one time (module docstring);
    arguments as :func:`gospa`. 0 when both sets are empty, c when exactly one is."""
    _check(c, p)
    X, Y = _points("truth", truth), _points("estimates", estimates)
    n = max(X.shape[0], Y.shape[0])
    if n == 0:
        return 0.0
    if min(X.shape[0], Y.shape[0]) == 0:
        return float(c)
    cost = np.minimum(_distances(X, Y), c) ** p
    rows, cols = linear_sum_assignment(cost)
    return float(((np.sum(cost[rows, cols]) + c**p * (n - rows.size)) / n) ** (1 / p))


def identity_switches(truth_ids: Sequence[Sequence], matched_ids: Sequence[Sequence]) -> int:
    """Identity switches over a sequence of scans (CLEAR-MOT's count).

    Parameters
    ----------
    truth_ids : sequence of sequences
        Per scan, the ids of the truths present.
    matched_ids : sequence of sequences
        Per scan and truth (same order), the id of the track matched to it, or None.

    Returns
    -------
    int
        How often a truth is matched to a track other than the one it was last matched to.
    """
    if len(truth_ids) != len(matched_ids):
        raise InputError(f"truth_ids, matched_ids: {len(truth_ids)} and {len(matched_ids)} scans")
    last: dict = {}
    switches = 0
    for k, (truths, tracks) in enumerate(zip(truth_ids, matched_ids, strict=True)):
        if len(truths) != len(tracks):
            raise InputError(f"scan {k}: {len(truths)} truths but {len(tracks)} matches")
        for tid, trk in zip(truths, tracks, strict=True):
            if trk is None:
                continue
            if tid in last and last[tid] != trk:
                switches += 1
            last[tid] = trk
    return switches


def clear_mot_hota(truth_ids: Sequence[Sequence], truth_positions: Sequence, track_ids: Sequence[Sequence],
                   track_positions: Sequence, c: float) -> dict:
    """CLEAR-MOT (MOTA, MOTP, identity switches) and HOTA (DetA, AssA) through TrackEval.

    Points are matched by the similarity ``max(0, 1 - d / c)`` (d the distance, c the cut-off):
    CLEAR-MOT matches pairs closer than c/2 (TrackEval's threshold 0.5), HOTA averages over the
    thresholds 0.05 .. 0.95. Needs the optional ``trackeval`` package (``egotrack[mot]``).

    Parameters
    ----------
    truth_ids, track_ids : sequence of sequences
        Per scan, the ids of the truths and of the tracks (any hashable ids).
    truth_positions, track_positions : sequence of array_like
        Per scan, their positions (n, d), in the order of the ids.
    c : float
        The distance at which the similarity reaches 0 (m).

    Returns
    -------
    dict
        ``MOTA``, ``MOTP`` (mean similarity of the matches), ``IDSW``, ``HOTA``, ``DetA``, ``AssA``
        (HOTA's averaged over the thresholds).

    Raises
    ------
    EgotrackError
        If TrackEval is not installed.
    """
    try:
        from trackeval.metrics import CLEAR, HOTA
    except ImportError:
        raise EgotrackError("CLEAR-MOT / HOTA need TrackEval: pip install 'egotrack[mot]'") from None
    _check(c, 2.0)
    if not (len(truth_ids) == len(truth_positions) == len(track_ids) == len(track_positions)):
        raise InputError("truth_ids, truth_positions, track_ids, track_positions: different numbers of scans")
    gt_index: dict = {}
    tr_index: dict = {}
    data = {"gt_ids": [], "tracker_ids": [], "similarity_scores": []}
    for gi, gp, ti, tp in zip(truth_ids, truth_positions, track_ids, track_positions, strict=True):
        X, Y = _points("truth_positions", gp), _points("track_positions", tp)
        data["gt_ids"].append(np.array([gt_index.setdefault(i, len(gt_index)) for i in gi], dtype=int))
        data["tracker_ids"].append(np.array([tr_index.setdefault(i, len(tr_index)) for i in ti], dtype=int))
        if X.shape[0] and Y.shape[0]:
            d = np.sqrt(np.sum((X[:, None, :] - Y[None, :, :]) ** 2, axis=2))
            data["similarity_scores"].append(np.maximum(0.0, 1.0 - d / c))
        else:
            data["similarity_scores"].append(np.zeros((X.shape[0], Y.shape[0])))
    data.update(num_gt_ids=len(gt_index), num_tracker_ids=len(tr_index),
                num_gt_dets=int(sum(a.size for a in data["gt_ids"])),
                num_tracker_dets=int(sum(a.size for a in data["tracker_ids"])), num_timesteps=len(truth_ids))
    clear = CLEAR({"PRINT_CONFIG": False}).eval_sequence(data)
    hota = HOTA().eval_sequence(data)
    return {"MOTA": float(clear["MOTA"]), "MOTP": float(clear["MOTP"]), "IDSW": int(clear["IDSW"]),
            "HOTA": float(np.mean(hota["HOTA"])), "DetA": float(np.mean(hota["DetA"])),
            "AssA": float(np.mean(hota["AssA"]))}


__all__ = ["GOSPA", "clear_mot_hota", "gospa", "identity_switches", "ospa"]
