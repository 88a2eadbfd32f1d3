"""Full CTRA states of the labelled targets and of the ego on the filter's grid: the truth the bound
is evaluated along on a recording (:mod:`egotrack.analysis.bounds`, docs/bounds.md).

Labels give a target's position and heading; its yaw rate, speed (the velocity over ground
projected on the heading, so a reversing car has v < 0) and acceleration are derived by local
quadratic least-squares fits over ``DERIVATIVE_HALF_WINDOW_S`` of the global track
(:func:`egotrack.recordings.local_poly_derivatives`, as the AV2 ego is derived from its poses).
The ego's CTRA state is its recorded pose with its speed, yaw rate and longitudinal acceleration.
Across label gaps the global states are interpolated linearly (headings unwrapped); before and
after a track's span they are held.
"""

from __future__ import annotations

import numpy as np

from ...geometry import ego_to_global, wrap_angle
from ...recordings import EgoMotion, Track, local_poly_derivatives

#: Half width (s) of the local quadratic fits that derive yaw rate, speed and acceleration.
DERIVATIVE_HALF_WINDOW_S = 0.3


def target_ctra_states(track: Track, ego: EgoMotion) -> tuple[np.ndarray, np.ndarray]:
    """(t, states (n, 6)): the global CTRA state (x, y, psi, psi_dot, v, a) of an ego-frame
    *track* at its label stamps (NaN rows where the ego pose is not known)."""
    e = ego.at(track.t)
    x, y = ego_to_global(track.x, track.y, e["x"], e["y"], e["yaw"])
    t = track.t
    h = DERIVATIVE_HALF_WINDOW_S
    vx, _ = local_poly_derivatives(t, x, h)
    vy, _ = local_poly_derivatives(t, y, h)
    yaw = track.yaw + e["yaw"]
    yaw = np.where(np.isfinite(yaw), yaw, np.arctan2(vy, vx))  # no label heading: the direction of motion
    finite = np.isfinite(yaw)
    yaw[finite] = np.unwrap(yaw[finite])
    yaw_rate, _ = local_poly_derivatives(t, yaw, h)
    v = vx * np.cos(yaw) + vy * np.sin(yaw)
    a, _ = local_poly_derivatives(t, v, h)
    return t, np.column_stack([x, y, yaw, yaw_rate, v, a])


def ego_ctra_states(ego: EgoMotion, t: np.ndarray) -> np.ndarray:
    """(K, 6) the ego's CTRA state at the times *t*."""
    e = ego.at(t)
    return np.column_stack([e["x"], e["y"], e["yaw"], e["yaw_rate"], e["speed"], e["accel_lon"]])


def on_grid(t: np.ndarray, states: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """(K, 6) CTRA *states* at label stamps *t* interpolated onto *grid* (heading unwrapped and
    wrapped back), held outside the labels' span; rows that are not finite are skipped."""
    ok = np.all(np.isfinite(states), axis=1)
    if not np.any(ok):
        return np.full((grid.size, states.shape[1]), np.nan)
    t, s = t[ok], states[ok]
    out = np.column_stack([np.interp(grid, t, s[:, c]) for c in range(s.shape[1])])
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def aligned_truth(targets, ids: list[str], label: str, ego: EgoMotion, grid: np.ndarray, grid_index: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The global CTRA states (K, N, 6) of the aligned target columns (``ids`` are *label* + track
    id, ``grid_index`` (K, N) their grid steps, :class:`~.alignment.AlignedTargets`) and the ego's
    (K, N, 6) at the same steps."""
    ego_grid = ego_ctra_states(ego, grid)
    cols = []
    for c, name in enumerate(ids):
        t, states = target_ctra_states(targets[name[len(label):]], ego)
        cols.append(on_grid(t, states, grid)[grid_index[:, c]])
    return np.stack(cols, axis=1), ego_grid[grid_index]
