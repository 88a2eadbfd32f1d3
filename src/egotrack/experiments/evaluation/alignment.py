"""Targets of a recording on the filter's time grid, one column per track.

Every target track runs on its own time span: the batch is aligned so that step 0 of each column
is the track's first in-range sample; gaps and samples out of range are masked (predict only).
Label stamps are matched exactly (ground-truth formats) or, for the comma2k19 radar, linearly
interpolated across short gaps.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..._records import ArrayRecord
from ...recordings import VEHICLE_CATEGORIES, Track

#: Grid stamps match label stamps within this tolerance (s).
STAMP_TOL = 1e-6
#: comma2k19: radar samples are interpolated onto the grid only across gaps up to this (s).
MAX_INTERP_GAP_S = 0.15


def grid_positions(track: Track, grid: np.ndarray, interpolate: bool) -> np.ndarray:
    """(K, 2) positions of *track* at the grid stamps, NaN where it has none."""
    out = np.full((grid.size, 2), np.nan)
    if not interpolate:
        i = np.clip(np.searchsorted(grid, track.t), 0, grid.size - 1)
        hit = np.abs(grid[i] - track.t) <= STAMP_TOL
        out[i[hit], 0], out[i[hit], 1] = track.x[hit], track.y[hit]
        return out
    j = np.searchsorted(track.t, grid)  # track.t[j-1] < grid <= track.t[j]
    ok = (j > 0) & (j < len(track))
    jj = np.clip(j, 1, len(track) - 1)
    t0, t1 = track.t[jj - 1], track.t[jj]
    exact = (j < len(track)) & (np.abs(track.t[np.clip(j, 0, len(track) - 1)] - grid) <= STAMP_TOL)
    ok &= (t1 - t0) <= MAX_INTERP_GAP_S
    w = np.where(ok, (grid - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    for c, v in enumerate((track.x, track.y)):
        val = (1 - w) * v[jj - 1] + w * v[jj]
        out[:, c] = np.where(ok, val, np.nan)
        ex = np.clip(j, 0, len(track) - 1)
        out[:, c] = np.where(exact, v[ex], out[:, c])
    return out


def _grid_speed(track: Track, grid: np.ndarray) -> np.ndarray:
    """The track's own speed over ground at the grid stamps (CommonRoad gives it), NaN elsewhere."""
    spd = np.full(grid.size, np.nan)
    if "speed" in track.extra:
        i = np.clip(np.searchsorted(grid, track.t), 0, grid.size - 1)
        hit = np.abs(grid[i] - track.t) <= STAMP_TOL
        spd[i[hit]] = track.extra["speed"][hit]
    return spd


@dataclass(frozen=True, eq=False)
class AlignedTargets(ArrayRecord):
    """Columns of target tracks aligned on their first in-range sample.

    ``ids`` (N,); ``grid_index`` (K, N): the grid step of row j in column n (clamped at the
    track's last step); ``alive`` (K, N): row j lies within the track's span; ``positions``
    (K, N, 2): the in-range positions, NaN where none; ``speed`` (K, N): the track's speed over
    ground where the format gives it, NaN elsewhere."""

    ids: list[str]
    grid_index: np.ndarray
    alive: np.ndarray
    positions: np.ndarray
    speed: np.ndarray


def align_targets(targets: Mapping[str, Track], grid: np.ndarray, *, interpolate: bool, max_range_m: float,
                  min_track_s: float, label: str = "", with_speed: bool = True) -> AlignedTargets | None:
    """The vehicle tracks of *targets* (ego frame) that have in-range samples (within
    *max_range_m* of the ego) spanning at least *min_track_s*, aligned on *grid*; None if none."""
    cols, ids = [], []
    for tid, tr in targets.items():
        if tr.category not in VEHICLE_CATEGORIES:
            continue
        p = grid_positions(tr, grid, interpolate)
        p[np.hypot(p[:, 0], p[:, 1]) > max_range_m] = np.nan
        seen = np.flatnonzero(np.isfinite(p[:, 0]))
        if seen.size < 3 or grid[seen[-1]] - grid[seen[0]] < min_track_s - 1e-6:
            continue
        spd = _grid_speed(tr, grid) if with_speed else np.full(grid.size, np.nan)
        cols.append((seen[0], seen[-1], p, spd))
        ids.append(f"{label}{tid}")
    if not cols:
        return None
    n, kmax = len(cols), max(b - a + 1 for a, b, _, _ in cols)
    gi = np.zeros((kmax, n), dtype=int)
    alive = np.zeros((kmax, n), dtype=bool)
    for c, (a, b, _, _) in enumerate(cols):
        gi[:, c] = np.minimum(a + np.arange(kmax), b)
        alive[:b - a + 1, c] = True
    positions = np.stack([cols[c][2][gi[:, c]] for c in range(n)], axis=1)  # (K, N, 2)
    positions[~alive] = np.nan
    speed = np.where(alive, np.stack([cols[c][3][gi[:, c]] for c in range(n)], axis=1), np.nan)
    return AlignedTargets(ids, gi, alive, positions, speed)


def hcat(arrays: list[np.ndarray], fill=np.nan) -> np.ndarray:
    """Concatenate (K_i, N_i, ...) arrays along the track axis, padding the step axis with *fill*."""
    k = max(a.shape[0] for a in arrays)
    out = []
    for a in arrays:
        pad = np.full((k - a.shape[0], *a.shape[1:]), fill, dtype=a.dtype)
        out.append(np.concatenate([a, pad], axis=0))
    return np.concatenate(out, axis=1)
