"""Multi-target scenes: many targets around a moving ego, with truth, for the tracker.

A :class:`Scene` is a scan grid ``t`` (K,), the ego's motion over ground (an
:class:`~egotrack.recordings.EgoMotion`: pose, speed, yaw rate, accelerations — what the ego
estimator's proprioception is simulated from or read from), and the targets' truth on the grid in
the ego frame: ``positions`` (K, M, 2) and target-minus-ego ``velocities`` over ground in ego axes
(K, M, 2), NaN where a target is absent (labels without a velocity, AV2's: from the positions'
differences and the ego's yaw rate). A scene with real detections (comma2k19's radar object
list) carries them in ``detections`` and has no truth (M = 0).

Sources:

* :func:`synthetic_recording` — targets of the study's kinds on a road that the ego drives with
  left and right turns: ``followed`` (ahead in the ego's lane), ``oncoming`` (the opposite lane,
  passing by), ``crossing`` (a straight line across the road ahead), ``stopping`` (braking to a
  standstill at the right-hand side of the road while the ego passes) — each appearing at its own
  time, entering and leaving the field of view as it moves;
* :func:`recording_scenes` — every recording :func:`egotrack.recordings.load` reads: CommonRoad /
  NGSIM (one vehicle is the ego — the longest few in turn — every other vehicle a target), AV2 (the
  labelled vehicles; the ego is the car), the synthetic one above, and comma2k19 (its radar object
  list as detections, linearly interpolated onto a uniform grid across gaps of at most
  ``max_gap_s``; no truth; ``meta["position_noise"]`` is the radar's noise level estimated from
  second differences, :func:`egotrack.analysis.metrics.estimate_position_noise`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._records import ArrayRecord
from ..analysis.metrics import estimate_position_noise
from ..errors import InputError
from ..recordings import VEHICLE_CATEGORIES, EgoMotion, Recording, Track

SCENE_TARGET_KINDS = ("followed", "oncoming", "crossing", "stopping")
#: Label stamps match grid stamps within this (s).
STAMP_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class Scene(ArrayRecord):
    """Scans, the ego's motion and the targets' truth (module docstring)."""

    name: str
    t: np.ndarray
    ego: EgoMotion
    target_ids: tuple[str, ...]
    positions: np.ndarray
    velocities: np.ndarray
    source: str = "synthetic"
    detections: list[np.ndarray] | None = None
    meta: dict = field(default_factory=dict)

    @property
    def ground_truth(self) -> bool:
        return self.detections is None

    @property
    def steps(self) -> int:
        return int(self.t.size)


# -- synthetic scenes --------------------------------------------------------------------------

def _ego_profile(t: np.ndarray, turn_rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and yaw rate (rad/s) of the synthetic ego: 15 ± 2 m/s; 4 s straight, a left
    turn (4.5 s), 3.5 s straight, a right turn (4.5 s), repeating; turns ramp over 1 s."""
    speed = 15.0 + 2.0 * np.sin(0.4 * t)
    phase = np.mod(t, 16.5)

    def bump(a, b):  # 1 inside [a, b], linear ramps of 1 s at both ends
        return np.clip(np.minimum(phase - a, b - phase) + 0.5, 0.0, 1.0)

    return speed, turn_rate * (bump(4.0, 8.5) - bump(12.0, 16.5))


def _integrate(t: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray, substeps: int = 20):
    """Positions and heading from speed and yaw rate (midpoint rule on a fine sub-grid)."""
    n = t.size
    x, y, psi = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(1, n):
        tau = np.linspace(t[k - 1], t[k], substeps + 1)
        v = np.interp(tau, t, speed)
        w = np.interp(tau, t, yaw_rate)
        h = np.diff(tau)
        ps = psi[k - 1] + np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * h)])
        mid_psi, mid_v = 0.5 * (ps[1:] + ps[:-1]), 0.5 * (v[1:] + v[:-1])
        x[k] = x[k - 1] + np.sum(mid_v * np.cos(mid_psi) * h)
        y[k] = y[k - 1] + np.sum(mid_v * np.sin(mid_psi) * h)
        psi[k] = ps[-1]
    return x, y, psi


class _Road:
    """The ego's path by arc length: point and heading at any s (linear interpolation)."""

    def __init__(self, x, y, psi):
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        self.x, self.y, self.psi = x, y, np.unwrap(psi)

    def at(self, s, lateral=0.0):
        px, py = np.interp(s, self.s, self.x), np.interp(s, self.s, self.y)
        h = np.interp(s, self.s, self.psi)
        return px - lateral * np.sin(h), py + lateral * np.cos(h), h


def _target(kind: str, k: int, t: np.ndarray, s_ego: np.ndarray, road: _Road, rng: np.random.Generator,
            duration: float) -> Track:
    t0 = rng.uniform(0.0, 0.7 * duration)
    live = t >= t0 - 1e-9
    tt = t[live]
    s0 = np.interp(t0, t, s_ego)
    if kind == "followed":
        gap, dv = rng.uniform(20, 40), rng.uniform(-1.0, 1.0)
        s = np.interp(tt, t, s_ego) + gap + dv * (tt - t0)
        x, y, h = road.at(s)
    elif kind == "oncoming":
        s = s0 + rng.uniform(75, 90) - rng.uniform(10, 18) * (tt - t0)
        x, y, h = road.at(s, lateral=3.5)
        h = h + np.pi
    elif kind == "crossing":
        ahead, speed = rng.uniform(35, 55), rng.uniform(7, 12)
        cx, cy, ch = road.at(s0 + ahead)
        side = rng.choice([-1.0, 1.0])
        start = 3.5 * speed  # reaches the road 3.5 s after it appears
        heading = ch + side * np.pi / 2
        x = cx - start * np.cos(heading) + speed * (tt - t0) * np.cos(heading)
        y = cy - start * np.sin(heading) + speed * (tt - t0) * np.sin(heading)
        h = np.full(tt.size, heading)
    else:  # stopping: brakes to a standstill at the roadside, waits, drives off
        v0, gap = rng.uniform(8, 12), rng.uniform(30, 45)
        tau = tt - t0
        brake = 4.0
        stop_s = 0.5 * v0 * brake
        wait = rng.uniform(3.0, 5.0)
        dist = np.where(tau < brake, v0 * tau - 0.5 * v0 / brake * tau**2, stop_s)
        dist = np.where(tau > brake + wait, stop_s + 0.5 * 1.5 * (tau - brake - wait) ** 2, dist)
        x, y, h = road.at(s0 + gap + dist, lateral=-3.5)
    vx, vy = (np.gradient(x, tt), np.gradient(y, tt)) if tt.size > 1 else (np.zeros(1), np.zeros(1))
    return Track(id=f"{kind}-{k}", category="car", frame="global", t=tt, x=x, y=y, yaw=np.mod(h + np.pi, 2 * np.pi)
                 - np.pi, vx=vx, vy=vy)


def synthetic_recording(seed: int = 0, *, duration_s: float = 20.0, dt_s: float = 0.1, targets: int = 12,
                        kinds: tuple[str, ...] = SCENE_TARGET_KINDS, turn_rate_radps: float = 0.2) -> Recording:
    """A synthetic multi-target recording (module docstring) in the common
    :class:`~egotrack.recordings.Recording` form: global-frame targets and the ego's motion.

    Parameters
    ----------
    seed : int
        Seed of the targets' kinds' parameters and appearance times.
    duration_s, dt_s : float
        Length and label interval (s).
    targets : int
        How many targets; their kinds cycle through *kinds*.
    kinds : tuple of str
        Target kinds from ``SCENE_TARGET_KINDS``.
    turn_rate_radps : float
        The ego's yaw rate in its turns.

    Returns
    -------
    Recording
        ``format == "synthetic"``.

    Raises
    ------
    InputError
        On an unknown kind, no targets, or a duration shorter than two steps.
    """
    bad = [k for k in kinds if k not in SCENE_TARGET_KINDS]
    if bad or not kinds:
        raise InputError(f"kinds: expected some of {', '.join(SCENE_TARGET_KINDS)}, got {kinds!r}")
    if not (isinstance(targets, int) and targets >= 1):
        raise InputError(f"targets: expected an integer >= 1, got {targets!r}")
    if not (dt_s > 0 and duration_s >= 2 * dt_s):
        raise InputError(f"duration_s, dt_s: need dt_s > 0 and at least two steps, got {duration_s}, {dt_s}")
    rng = np.random.default_rng(seed)
    steps = round(duration_s / dt_s) + 1
    t = np.arange(steps) * dt_s
    # the road: the ego's own path, extended far enough ahead for targets in front of it
    t_road = np.arange(round((duration_s + 15.0) / dt_s) + 1) * dt_s
    speed, yaw_rate = _ego_profile(t_road, turn_rate_radps)
    x, y, psi = _integrate(t_road, speed, yaw_rate)
    road = _Road(x, y, psi)
    s_ego = road.s[:steps]
    accel = np.gradient(speed, t_road)
    n = steps
    ego = EgoMotion(t=t, x=x[:n], y=y[:n], yaw=np.mod(psi[:n] + np.pi, 2 * np.pi) - np.pi, speed=speed[:n],
                    yaw_rate=yaw_rate[:n], accel_lon=accel[:n], accel_lat=speed[:n] * yaw_rate[:n],
                    vx=speed[:n] * np.cos(psi[:n]), vy=speed[:n] * np.sin(psi[:n]),
                    provenance={"all": "synthetic: speed 15 +- 2 m/s, left and right turns at "
                                       f"{turn_rate_radps} rad/s (egotrack.simulation.scenes)"})
    tracks = {}
    for k in range(targets):
        tr = _target(kinds[k % len(kinds)], k, t, s_ego, road, rng, duration_s)
        tracks[tr.id] = tr
    return Recording(format="synthetic", path=Path(f"synthetic-{seed}"), name=f"synthetic-{seed}",
                     target_frame="global", targets=tracks, ego=ego, metadata={"seed": seed})


# -- scenes from recordings --------------------------------------------------------------------

def _velocity(tr: Track, ego: EgoMotion) -> tuple[np.ndarray, np.ndarray]:
    """Target-minus-ego velocity over ground in ego axes of an ego-frame track without one (AV2's
    labels): Δv = ṗ + ω (-p_y, p_x), ṗ by central differences of the ego-frame positions, ω the
    ego's yaw rate (the ego axes turn: p = r(ψ)(p_t - p_e) gives ṗ = Δv - ω (-p_y, p_x))."""
    if len(tr) < 2 or np.all(np.isfinite(tr.vx)):
        return tr.vx, tr.vy
    w = ego.at(tr.t)["yaw_rate"]
    return np.gradient(tr.x, tr.t) - w * tr.y, np.gradient(tr.y, tr.t) + w * tr.x


def _truth(targets, grid: np.ndarray, max_gap_s: float | None,
           ego: EgoMotion | None = None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Vehicle targets (ego frame) on the grid: ids, positions (K, M, 2), velocities (K, M, 2)."""
    ids, pos, vel = [], [], []
    for tid, tr in targets.items():
        if tr.category not in VEHICLE_CATEGORIES:
            continue
        vx, vy = _velocity(tr, ego) if ego is not None else (tr.vx, tr.vy)
        p = np.full((grid.size, 2), np.nan)
        v = np.full((grid.size, 2), np.nan)
        if max_gap_s is None:  # labels: exact stamps
            i = np.clip(np.searchsorted(grid, tr.t), 0, grid.size - 1)
            hit = np.abs(grid[i] - tr.t) <= STAMP_TOL
            p[i[hit]] = np.column_stack([tr.x[hit], tr.y[hit]])
            v[i[hit]] = np.column_stack([vx[hit], vy[hit]])
        elif len(tr) >= 2:  # samples on their own clock: interpolate across short gaps
            j = np.searchsorted(tr.t, grid)
            ok = (j > 0) & (j < len(tr))
            jj = np.clip(j, 1, len(tr) - 1)
            t0, t1 = tr.t[jj - 1], tr.t[jj]
            ok &= (t1 - t0) <= max_gap_s
            w = np.where(ok, (grid - t0) / (t1 - t0), 0.0)
            for c, a in enumerate((tr.x, tr.y)):
                p[:, c] = np.where(ok, (1 - w) * a[jj - 1] + w * a[jj], np.nan)
        if np.any(np.isfinite(p[:, 0])):
            ids.append(tid)
            pos.append(p)
            vel.append(v)
    if not ids:
        return [], np.zeros((grid.size, 0, 2)), np.zeros((grid.size, 0, 2))
    return ids, np.stack(pos, axis=1), np.stack(vel, axis=1)


def _longest_vehicles(rec: Recording, count: int) -> list[str]:
    cand = [(-tr.duration, i, tid) for i, (tid, tr) in enumerate(rec.targets.items())
            if tr.category in VEHICLE_CATEGORIES and len(tr) >= 3 and np.all(np.isfinite(tr.yaw))]
    return [tid for _, _, tid in sorted(cand)[:count]]


#: Recording formats whose scenes carry real detections (no truth): comma2k19's radar object list.
REAL_DETECTION_FORMATS = ("comma2k19",)


def recording_scenes(rec: Recording, *, egos: int = 1, dt_s: float = 0.1, max_gap_s: float = 0.15) -> list[Scene]:
    """The tracker's scenes of a recording (module docstring).

    Parameters
    ----------
    rec : Recording
        A loaded recording (or :func:`synthetic_recording`).
    egos : int
        Recordings without an ego (CommonRoad): this many of the longest vehicles are the ego in
        turn, one scene each.
    dt_s : float
        Grid step of recordings whose targets are on their own clocks (comma2k19's radar).
    max_gap_s : float
        comma2k19: radar samples are interpolated onto the grid across gaps up to this.

    Returns
    -------
    list of Scene
        One scene per ego.

    Raises
    ------
    InputError
        If the recording has no ego and no vehicle that could be one.
    """
    if rec.ego is None and rec.target_frame == "global":
        chosen = _longest_vehicles(rec, egos)
        if not chosen:
            raise InputError(f"{rec.path}: no vehicle with a heading throughout to act as the ego")
        pairs = [(tid, rec.with_ego(tid).in_frame("ego")) for tid in chosen]
    elif rec.ego is None:
        raise InputError(f"{rec.path}: no ego motion; cannot build a scene")
    else:
        pairs = [("ego", rec.in_frame("ego"))]
    scenes = []
    for tid, r in pairs:
        name = rec.name if tid == "ego" else f"{rec.name}>{tid}"
        if rec.format in REAL_DETECTION_FORMATS:
            grid = np.arange(r.ego.t[0], r.ego.t[-1] + 1e-9, dt_s)
            ids, pos, _ = _truth(r.targets, grid, max_gap_s)
            dets = [pos[k][np.isfinite(pos[k, :, 0])] for k in range(grid.size)]
            noise = estimate_position_noise([r.targets[i] for i in ids])
            scenes.append(Scene(name, grid, r.ego, (), np.zeros((grid.size, 0, 2)), np.zeros((grid.size, 0, 2)),
                                rec.format, dets, {"radar_tracks": len(ids), "ego": tid, "position_noise": noise}))
            continue
        stamps = r.t if rec.format == "av2" else r.ego.t  # AV2: the label stamps (its pose is 150 Hz)
        grid = stamps[(stamps >= r.ego.t[0] - STAMP_TOL) & (stamps <= r.ego.t[-1] + STAMP_TOL)]
        ids, pos, vel = _truth(r.targets, grid, None, r.ego)
        scenes.append(Scene(name, grid, r.ego, tuple(ids), pos, vel, rec.format, None, {"ego": tid}))
    return scenes


__all__ = ["SCENE_TARGET_KINDS", "Scene", "recording_scenes", "synthetic_recording"]
