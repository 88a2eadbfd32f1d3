"""Evaluation on real recordings (docs/real-data.md): the relative models A, B, C on real traffic.

Two kinds of run, chosen by the recording's format:

* **ground truth** (``av2``, ``commonroad``): the ego's real motion (its pose track's speed, yaw
  rate and accelerations) plus synthetic proprioceptive noise feeds the ego EKF; the labelled
  target positions in the ego frame plus synthetic Cartesian noise are the exteroceptive
  measurements; errors are taken against the labels (the study's Δ, av_max, av_mean, RMSE) with
  position NEES and NIS. The joint global-frame baseline runs on the same measurements.
  CommonRoad (NGSIM) has no ego: the longest few vehicles take the ego's part in turn.
* **real sensors** (``comma2k19``): the car's CAN speed, gyro yaw rate and the CAN-derived
  longitudinal acceleration feed the ego EKF; its radar objects (forward / left distance, the
  Cartesian position) are the measurements. No ground truth: NIS consistency, innovation
  statistics and the noise level the data supports.

Filters run on a fixed grid: the recording's own label stamps (10 Hz; AV2's are irregular, so
every step uses its own Δt) or, for comma2k19, a uniform 10 Hz grid onto which every radar
track is linearly interpolated. Every target track runs on its own time span: the batch is
aligned so that step 0 of each track is its first in-range sample; gaps and samples out of
range are masked (predict only).

>>> from egotrack.recordings import load
>>> result = evaluate_recording(load("../shared/data/commonroad-ngsim/USA_US101-4_1_T-1.xml"))  # doctest: +SKIP
>>> result.summary()["models"]["C"]["av_mean_error_m"]                                           # doctest: +SKIP
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..analysis.metrics import nees, position_error
from ..compiled.relative import relative_model
from ..errors import EgotrackError
from ..filters import EgoEstimator, Gaussian, initialize_paper, relative_ekf, run_filter
from ..recordings import EgoMotion, Recording
from ..sensors import proprioceptive, relative_position

#: Target categories that count as vehicles (AV2 labels, CommonRoad obstacle types, comma2k19 radar).
VEHICLE_CATEGORIES = frozenset({
    "REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "SCHOOL_BUS", "ARTICULATED_BUS", "BOX_TRUCK", "TRUCK", "TRUCK_CAB",
    "MOTORCYCLE", "car", "truck", "bus", "motorcycle", "priorityVehicle", "radar_object",
})
GROUND_TRUTH_FORMATS = ("av2", "commonroad")
VARIANTS = ("paper", "exact")
MODELS = ("A", "B", "C")
#: Grid stamps match label stamps within this tolerance (s).
_STAMP_TOL = 1e-6
#: comma2k19: radar samples are interpolated onto the grid only across gaps up to this (s).
_MAX_INTERP_GAP_S = 0.15
#: Floor for a noise level estimated from the data (m).
_MIN_SIGMA_M = 0.05
#: Targets slower than this over ground (m/s) count as "slow" in the segment split (CommonRoad).
SLOW_TARGET_MPS = 2.0


class EvaluationError(EgotrackError, ValueError):
    """A recording cannot be evaluated (no ego, no suitable target, a bad option)."""


@dataclass(frozen=True)
class EvaluationConfig:
    """Every choice of the evaluation (docs/real-data.md explains each)."""

    dt_s: float = 0.1                        # filter rate: 10 Hz (grid of the labels; comma2k19: uniform)
    position_std_m: float | None = None      # None: 0.3 m synthetic (ground truth), estimated from data (comma2k19)
    yaw_rate_std_radps: float = 0.01         # synthetic proprioceptive noise (ground-truth runs), and the ego
    speed_std_mps: float = 0.1               # EKF's R (all runs)
    accel_lon_std_mps2: float = 0.1
    accel_lat_std_mps2: float = 0.1
    min_track_s: float = 3.0                 # a target needs in-range samples spanning at least this
    max_range_m: float = 60.0                # samples farther from the ego are not measured
    models: tuple[str, ...] = MODELS
    variants: tuple[str, ...] = ("exact",)
    jerk_noise_m2ps6: float = 325.0          # models A, B: the study's estimate (paper ~325)
    ctra_target_noise: tuple[float, float] = (1.0, 25.0)  # model C and the global baseline target
    ego_noise: tuple[float, float] = (1.0, 25.0)          # ego CTRA process noise
    egos: int = 3                            # CommonRoad: this many longest vehicles act as ego in turn
    turning_yaw_rate_radps: float = 0.05     # |ego yaw rate| above this: the step counts as "turning"
    global_baseline: bool = True             # the joint global-frame EKF (ground-truth runs only)
    seed: int = 0

    def __post_init__(self):
        for name in ("dt_s", "min_track_s", "max_range_m", "jerk_noise_m2ps6", "yaw_rate_std_radps",
                     "speed_std_mps", "accel_lon_std_mps2", "accel_lat_std_mps2", "turning_yaw_rate_radps"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v > 0):
                raise EvaluationError(f"{name}: must be a finite number > 0, got {v!r}")
        if self.position_std_m is not None and not (np.isfinite(self.position_std_m) and self.position_std_m > 0):
            raise EvaluationError(f"position_std_m: must be > 0, got {self.position_std_m!r}")
        if not self.variants or any(v not in VARIANTS for v in self.variants):
            raise EvaluationError(f"variants: each must be one of {VARIANTS}, got {self.variants!r}")
        if not self.models or any(m not in MODELS for m in self.models):
            raise EvaluationError(f"models: each must be one of {MODELS}, got {self.models!r}")
        if int(self.egos) < 1:
            raise EvaluationError(f"egos: must be >= 1, got {self.egos!r}")


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------

def _chi2_interval(dim: int, level: float = 0.95) -> tuple[float, float]:
    from scipy.stats import chi2

    a = (1 - level) / 2
    return float(chi2.ppf(a, dim)), float(chi2.ppf(1 - a, dim))


def error_metrics(delta: np.ndarray) -> dict:
    """The study's figures from Δ (K steps, N tracks), NaN where a track was not evaluated:
    av_n(max_k Δ), av_n(av_k Δ) over tracks, RMSE over all evaluated steps."""
    ok = np.isfinite(delta)
    keep = ok.any(axis=0)
    if not np.any(keep):
        return {"av_max_error_m": None, "av_mean_error_m": None, "rmse_m": None, "tracks": 0, "steps": 0}
    d = delta[:, keep]
    return {"av_max_error_m": float(np.mean(np.nanmax(d, axis=0))),
            "av_mean_error_m": float(np.mean(np.nanmean(d, axis=0))),
            "rmse_m": float(np.sqrt(np.nanmean(d**2))), "tracks": int(keep.sum()), "steps": int(ok.sum())}


def nis_metrics(nis: np.ndarray, innovation: np.ndarray, dim: int) -> dict:
    """Mean NIS against its dimension, the fraction inside the two-sided 95 % chi-square interval,
    and the innovations' mean and standard deviation per component."""
    v = nis[np.isfinite(nis)]
    if v.size == 0:
        return {"nis_mean": None, "nis_dim": dim, "nis_in_95_fraction": None, "samples": 0}
    lo, hi = _chi2_interval(dim)
    inn = innovation[np.isfinite(nis)]  # the filter reports 0, not NaN, where nothing was measured
    inn = inn[np.all(np.isfinite(inn), axis=1)]
    return {"nis_mean": float(v.mean()), "nis_median": float(np.median(v)), "nis_dim": dim,
            "nis_in_95_fraction": float(np.mean((v >= lo) & (v <= hi))), "chi2_95_interval": [lo, hi],
            "innovation_mean": inn.mean(axis=0).tolist(), "innovation_std": inn.std(axis=0).tolist(),
            "innovation_robust_std": (1.4826 * np.median(np.abs(inn - np.median(inn, axis=0)), axis=0)).tolist(),
            "samples": int(v.size)}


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


def _hcat(arrays: list[np.ndarray], fill=np.nan) -> np.ndarray:
    """Concatenate (K_i, N_i, ...) arrays along the track axis, padding the step axis."""
    k = max(a.shape[0] for a in arrays)
    out = []
    for a in arrays:
        pad = np.full((k - a.shape[0], *a.shape[1:]), fill, dtype=a.dtype)
        out.append(np.concatenate([a, pad], axis=0))
    return np.concatenate(out, axis=1)


# --------------------------------------------------------------------------------------------
# one run: one ego, its targets
# --------------------------------------------------------------------------------------------

@dataclass
class _Run:
    """Aligned arrays of one ego's targets: step j of column n is grid step k0[n] + j."""

    ids: list[str]
    t: np.ndarray          # (K, N) time, NaN past a track's end
    z: np.ndarray          # (K, N, 2) measurements, NaN where none
    truth: np.ndarray | None
    mask: np.ndarray       # (K, N)
    turning: np.ndarray    # (K, N) bool
    yaw_rate: np.ndarray   # (K, N) ego yaw rate (recorded/derived, not the estimate)
    delta: dict = field(default_factory=dict)
    nees: dict = field(default_factory=dict)
    nis: dict = field(default_factory=dict)
    innovation: dict = field(default_factory=dict)
    estimate: dict = field(default_factory=dict)
    ego_nis: np.ndarray | None = None          # (K_grid,) the ego EKF's NIS
    ego_innovation: np.ndarray | None = None   # (K_grid, m)
    ego_channels: tuple[str, ...] = ()
    target_speed: np.ndarray | None = None     # (K, N) over ground where the format gives it (CommonRoad)


def _grid_positions(track, grid: np.ndarray, interpolate: bool) -> np.ndarray:
    """(K, 2) positions of *track* at the grid stamps, NaN where it has none."""
    out = np.full((grid.size, 2), np.nan)
    if not interpolate:
        i = np.clip(np.searchsorted(grid, track.t), 0, grid.size - 1)
        hit = np.abs(grid[i] - track.t) <= _STAMP_TOL
        out[i[hit], 0], out[i[hit], 1] = track.x[hit], track.y[hit]
        return out
    j = np.searchsorted(track.t, grid)  # track.t[j-1] < grid <= track.t[j]
    ok = (j > 0) & (j < len(track))
    jj = np.clip(j, 1, len(track) - 1)
    t0, t1 = track.t[jj - 1], track.t[jj]
    exact = (j < len(track)) & (np.abs(track.t[np.clip(j, 0, len(track) - 1)] - grid) <= _STAMP_TOL)
    ok &= (t1 - t0) <= _MAX_INTERP_GAP_S
    w = np.where(ok, (grid - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    for c, v in enumerate((track.x, track.y)):
        val = (1 - w) * v[jj - 1] + w * v[jj]
        out[:, c] = np.where(ok, val, np.nan)
        ex = np.clip(j, 0, len(track) - 1)
        out[:, c] = np.where(exact, v[ex], out[:, c])
    return out


def _ego_sensor(cfg: EvaluationConfig, channels: tuple[str, ...]):
    sig = {"yaw_rate": cfg.yaw_rate_std_radps, "speed": cfg.speed_std_mps,
           "longitudinal_acceleration": cfg.accel_lon_std_mps2, "lateral_acceleration": cfg.accel_lat_std_mps2}
    return proprioceptive(**{c: (sig[c] if c in channels else None) for c in sig})


_EGO_FIELDS = {"yaw_rate": "yaw_rate", "speed": "speed", "longitudinal_acceleration": "accel_lon",
               "lateral_acceleration": "accel_lat"}


def _run_one(ego: EgoMotion, targets, grid: np.ndarray, cfg: EvaluationConfig, *, ground_truth: bool,
             position_std: tuple[float, float], rng: np.random.Generator, label: str = "") -> _Run | None:
    """Ego EKF on *grid*, then A/B/C (and the global baseline) on every suitable target."""
    channels = (tuple(_EGO_FIELDS) if ground_truth else ("yaw_rate", "speed", "longitudinal_acceleration"))
    e = ego.at(grid)
    prop = np.column_stack([e[_EGO_FIELDS[c]] for c in channels])
    good = np.all(np.isfinite(prop), axis=1)
    if not np.any(good):
        return None
    first, last = np.flatnonzero(good)[[0, -1]]
    grid, prop, yaw_rate = grid[first:last + 1], prop[first:last + 1], e["yaw_rate"][first:last + 1]
    if not np.all(np.isfinite(prop)):  # a hole inside the span: fill from neighbours (rare)
        for c in range(prop.shape[1]):
            bad = ~np.isfinite(prop[:, c])
            prop[bad, c] = np.interp(grid[bad], grid[~bad], prop[~bad, c])
    sensor_e = _ego_sensor(cfg, channels)
    z_ego = prop + (rng.standard_normal(prop.shape) * np.sqrt(np.diag(sensor_e.R)) if ground_truth else 0.0)
    est = EgoEstimator(sensor_e, np.diag(cfg.ego_noise))
    dt_grid = np.r_[cfg.dt_s, np.diff(grid)]
    ego_hist = run_filter(est.ekf, est.initial_state(z_ego[:1]), dt_grid, z_ego[:, None], sensor_e)
    xe, pe = ego_hist.x[:, 0], ego_hist.P[:, 0]

    # -- the targets on the grid, range-gated, selected -------------------------------------
    cols, ids = [], []
    for tid, tr in targets.items():
        if tr.category not in VEHICLE_CATEGORIES:
            continue
        p = _grid_positions(tr, grid, interpolate=not ground_truth)
        p[np.hypot(p[:, 0], p[:, 1]) > cfg.max_range_m] = np.nan
        seen = np.flatnonzero(np.isfinite(p[:, 0]))
        if seen.size < 3 or grid[seen[-1]] - grid[seen[0]] < cfg.min_track_s - 1e-6:
            continue
        spd = np.full(grid.size, np.nan)
        if "speed" in tr.extra and ground_truth:  # CommonRoad: the target's own speed over ground
            i = np.clip(np.searchsorted(grid, tr.t), 0, grid.size - 1)
            hit = np.abs(grid[i] - tr.t) <= _STAMP_TOL
            spd[i[hit]] = tr.extra["speed"][hit]
        cols.append((seen[0], seen[-1], p, spd))
        ids.append(f"{label}{tid}")
    if not cols:
        return None
    n, kmax = len(cols), max(b - a + 1 for a, b, _, _ in cols)
    gi = np.zeros((kmax, n), dtype=int)
    alive = np.zeros((kmax, n), dtype=bool)
    for c, (a, b, _, _) in enumerate(cols):
        length = b - a + 1
        gi[:, c] = np.minimum(a + np.arange(kmax), b)
        alive[:length, c] = True
    truth = np.stack([cols[c][2][gi[:, c]] for c in range(n)], axis=1)  # (K, N, 2)
    truth[~alive] = np.nan
    mask = np.isfinite(truth[..., 0])
    sig = np.asarray(position_std, dtype=float)
    z = truth + rng.standard_normal(truth.shape) * sig if ground_truth else truth.copy()
    dt = np.where(alive, dt_grid[gi], 1e-3)  # past a track's end: tiny steps, nothing measured
    dt[0] = cfg.dt_s
    t_al = np.where(alive, grid[gi], np.nan)
    run = _Run(ids, t_al, z, truth if ground_truth else None, mask,
               np.where(alive, np.abs(yaw_rate[gi]) > cfg.turning_yaw_rate_radps, False),
               np.where(alive, yaw_rate[gi], np.nan))
    run.target_speed = np.where(alive, np.stack([cols[c][3][gi[:, c]] for c in range(n)], axis=1), np.nan)
    x_ego, p_ego = xe[gi], pe[gi]
    z_in = np.where(mask[..., None], z, 0.0)
    R = np.diag(sig**2)
    if ground_truth:
        run.delta["raw"] = np.where(mask, position_error(z, truth), np.nan)
    run.ego_nis, run.ego_innovation, run.ego_channels = ego_hist.nis[:, 0], ego_hist.innovation[:, 0], channels
    for variant in cfg.variants:
        for name in cfg.models:
            m = relative_model(name, variant=variant)
            v_t = np.diag(cfg.ctra_target_noise) if name == "C" else cfg.jerk_noise_m2ps6 * np.eye(2)
            V = np.block([[v_t, np.zeros((2, 2))], [np.zeros((2, 2)), np.diag(cfg.ego_noise)]])
            hist = run_filter(relative_ekf(m, V), initialize_paper(m, z_in[0], R), dt, z_in,
                              relative_position(m, list(sig)), x_ego=x_ego, P_ego=p_ego, mask=mask)
            key = f"{variant}/{name}"
            run.estimate[key] = hist.x[..., :2]
            run.nis[key] = hist.nis
            run.innovation[key] = hist.innovation
            if ground_truth:
                run.delta[key] = np.where(mask, position_error(hist.x, truth), np.nan)
                tr0 = np.where(mask[..., None], truth, 0.0)
                run.nees[key] = np.where(mask, nees(tr0, hist.x[..., :2].copy(), hist.P[..., :2, :2]), np.nan)
    if ground_truth and cfg.global_baseline:
        _global_baseline(run, cfg, sensor_e, sig, z_in, z_ego[gi], mask, dt, x_ego, p_ego)
    return run


def _global_baseline(run: _Run, cfg, sensor_e, sig, z_in, z_ego, mask, dt, x_ego, p_ego) -> None:
    """The joint (target, ego) CTRA EKF over ground, started per track at the ego's estimate."""
    from ..filters.global_baseline import joint_global_ekf, joint_sensor

    n = z_in.shape[1]
    x0 = np.zeros((n, 12))
    P0 = np.zeros((n, 12, 12))
    x0[:, :2] = z_in[0]                       # ego at the origin, heading 0: global = relative at start
    P0[:, :2, :2] = np.diag(sig**2)
    P0[:, 2, 2], P0[:, 3, 3], P0[:, 4, 4], P0[:, 5, 5] = np.pi**2, 0.5**2, 30.0**2, 5.0**2
    x0[:, 9:] = x_ego[0, :, 3:]
    P0[:, 6:9, 6:9] = np.eye(3) * 1e-6
    P0[:, 9:, 9:] = p_ego[0, :, 3:, 3:]
    sensor = joint_sensor(float(sig[0]), sensor_e) if sig[0] == sig[1] else None
    if sensor is None:
        return
    zj = np.concatenate([z_in, z_ego], axis=2)
    hist = run_filter(joint_global_ekf(np.diag(cfg.ctra_target_noise), np.diag(cfg.ego_noise)), Gaussian(x0, P0),
                      dt, zj, sensor, mask=mask)
    x = hist.x
    c, s = np.cos(x[..., 8]), np.sin(x[..., 8])
    dx, dy = x[..., 0] - x[..., 6], x[..., 1] - x[..., 7]
    rel = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    run.estimate["global"] = rel
    run.nis["global"] = hist.nis
    run.innovation["global"] = hist.innovation
    run.delta["global"] = np.where(mask, position_error(rel, run.truth), np.nan)


# --------------------------------------------------------------------------------------------
# the result
# --------------------------------------------------------------------------------------------

@dataclass
class EvaluationResult:
    """Everything one recording's evaluation measured; :meth:`summary` is results.json."""

    format: str
    name: str
    path: str
    config: EvaluationConfig
    ground_truth: bool
    position_std_m: tuple[float, float]
    ids: list[str]
    t: np.ndarray
    z: np.ndarray
    truth: np.ndarray | None
    mask: np.ndarray
    turning: np.ndarray
    yaw_rate: np.ndarray
    delta: dict
    nees: dict
    nis: dict
    innovation: dict
    estimate: dict
    egos: list[str]
    noise_estimate: dict
    seconds: float = 0.0
    meta: dict = field(default_factory=dict)
    target_speed: np.ndarray | None = None

    @property
    def keys(self) -> list[str]:
        return [f"{v}/{m}" for v in self.config.variants for m in self.config.models]

    def model_metrics(self, key: str) -> dict:
        out: dict = {}
        if key in self.delta:
            out.update(error_metrics(self.delta[key]))
        if key in self.nees:
            v = self.nees[key][np.isfinite(self.nees[key])]
            out["anees_position"] = float(v.mean()) if v.size else None
            out["nees_dim"] = 2
        if key in self.nis:
            dim = self.innovation[key].shape[-1]
            out.update(nis_metrics(self.nis[key], self.innovation[key], dim))
        return out

    def segment_metrics(self) -> dict:
        """Mean error and RMSE per model over the straight and the turning steps."""
        if not self.ground_truth:
            return {}
        out = {}
        segs = [("straight", ~self.turning & self.mask), ("turning", self.turning & self.mask)]
        if self.target_speed is not None and np.any(np.isfinite(self.target_speed)):
            slow = np.where(np.isfinite(self.target_speed), np.abs(self.target_speed), np.inf) < SLOW_TARGET_MPS
            fast = np.where(np.isfinite(self.target_speed), np.abs(self.target_speed), -np.inf) >= SLOW_TARGET_MPS
            segs += [("target_slow", slow & self.mask), ("target_moving", fast & self.mask)]
        for seg, sel in segs:
            row = {"steps": int(sel.sum())}
            for key in ["raw", *self.keys, *(["global"] if "global" in self.delta else [])]:
                d = self.delta[key][sel]
                row[key] = ({"mean_error_m": float(d.mean()), "rmse_m": float(np.sqrt(np.mean(d**2)))}
                            if d.size else None)
            out[seg] = row
        return out

    def summary(self) -> dict:
        variants = {v: {m: self.model_metrics(f"{v}/{m}") for m in self.config.models} for v in self.config.variants}
        top = variants.get("exact") or variants[self.config.variants[0]]
        out = {
            "recording": {"format": self.format, "name": self.name, "path": self.path},
            "ground_truth": self.ground_truth,
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.config).items()},
            "position_std_m": list(self.position_std_m),
            "tracks": len(self.ids), "measured_steps": int(self.mask.sum()),
            "egos": self.egos,
            "models": top, "variants": variants,
            "baselines": {},
            "noise_estimate": self.noise_estimate,
            "seconds": self.seconds,
            **self.meta,
        }
        if self.ground_truth:
            out["baselines"]["measurement"] = error_metrics(self.delta["raw"])
            if "global" in self.delta:
                out["baselines"]["global"] = self.model_metrics("global")
            out["segments"] = self.segment_metrics()
            out["ordering"] = self.ordering()
        return out

    def ordering(self) -> dict:
        """Whether C < B < A holds, per variant and figure, overall and per segment."""
        res = {}
        seg = self.segment_metrics()
        for v in self.config.variants:
            if not all(m in self.config.models for m in MODELS):
                break
            met = {m: error_metrics(self.delta[f"{v}/{m}"]) for m in MODELS}
            row = {f: bool(met["C"][f] < met["B"][f] < met["A"][f]) for f in ("av_max_error_m", "av_mean_error_m",
                                                                                 "rmse_m")}
            for s in seg:
                r = seg[s]
                if r.get(f"{v}/A") is not None:
                    row[f"{s}_mean_error_m"] = bool(r[f"{v}/C"]["mean_error_m"] < r[f"{v}/B"]["mean_error_m"]
                                                    < r[f"{v}/A"]["mean_error_m"])
            res[v] = row
        return res

    def table(self) -> str:
        """The per-model table, printed by ``egotrack evaluate``."""
        s = self.summary()
        head = f"{'model':<12}{'av max Δ [m]':>14}{'av mean Δ [m]':>15}{'RMSE [m]':>10}{'ANEES(p)':>10}" \
               f"{'mean NIS':>10}{'NIS in 95%':>12}"
        lines = [f"{self.format} {self.name}: {len(self.ids)} target tracks, {int(self.mask.sum())} measured steps, "
                 f"σ_pos = {self.position_std_m[0]:.3g}/{self.position_std_m[1]:.3g} m "
                 f"({'synthetic, vs labels' if self.ground_truth else 'estimated from the radar data'})",
                 head, "-" * len(head)]

        def f(x, spec=".3f"):
            return "—" if x is None else format(x, spec)

        rows = []
        if self.ground_truth:
            rows.append(("measurement", s["baselines"]["measurement"]))
        for v in self.config.variants:
            for m in self.config.models:
                rows.append((f"{v}/{m}", s["variants"][v][m]))
        if "global" in s["baselines"]:
            rows.append(("global", s["baselines"]["global"]))
        for label, r in rows:
            lines.append(f"{label:<12}{f(r.get('av_max_error_m')):>14}{f(r.get('av_mean_error_m')):>15}"
                         f"{f(r.get('rmse_m')):>10}{f(r.get('anees_position'), '.2f'):>10}"
                         f"{f(r.get('nis_mean'), '.2f'):>10}{f(r.get('nis_in_95_fraction'), '.2f'):>12}")
        if self.ground_truth:
            for seg, r in s["segments"].items():
                short = len(self.config.variants) == 1
                parts = [f"{'meas' if k == 'raw' else (k.split('/')[-1] if short else k)} {r[k]['mean_error_m']:.3f}"
                         for k in r if k != "steps" and r[k] is not None]
                lines.append(f"  {seg} ({r['steps']} steps): mean Δ " + ", ".join(parts))
        ne = self.noise_estimate
        if ne.get("sigma_x_m") is not None:
            lines.append(f"  position noise from second differences of the {'labels' if self.ground_truth else 'radar'}"
                         f": σx {ne['sigma_x_m']:.3f} m, σy {ne['sigma_y_m']:.3f} m")
        lines.append(f"  ({self.seconds:.1f} s)")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# the entry point
# --------------------------------------------------------------------------------------------

def _pick_egos(rec: Recording, count: int) -> list[str]:
    """CommonRoad: the *count* longest vehicle tracks (ties: file order) with a heading throughout."""
    cand = [(-tr.duration, i, tid) for i, (tid, tr) in enumerate(rec.targets.items())
            if tr.category in VEHICLE_CATEGORIES and len(tr) >= 3 and np.all(np.isfinite(tr.yaw))]
    return [tid for _, _, tid in sorted(cand)[:count]]


def evaluate_recording(rec: Recording, config: EvaluationConfig | None = None) -> EvaluationResult:
    """Evaluate models A, B, C on *rec* (see the module doc); raises EvaluationError when nothing
    in it can be evaluated."""
    cfg = config or EvaluationConfig()
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    ground_truth = rec.format in GROUND_TRUTH_FORMATS
    runs: list[_Run] = []
    egos: list[str] = []
    meta: dict = {}
    if ground_truth:
        sigma = cfg.position_std_m if cfg.position_std_m is not None else 0.3
        pos_std = (float(sigma), float(sigma))
        if rec.ego is None and rec.target_frame == "global":
            pairs = [(tid, rec.with_ego(tid).in_frame("ego")) for tid in _pick_egos(rec, int(cfg.egos))]
        else:
            if rec.ego is None:
                raise EvaluationError(f"{rec.path}: no ego motion; cannot evaluate")
            pairs = [("ego", rec.in_frame("ego"))]
        noise_tracks = [tr for tr in (rec.targets.values()) if tr.category in VEHICLE_CATEGORIES]
        for tid, r in pairs:
            run = _run_one(r.ego, r.targets, r.t, cfg, ground_truth=True, position_std=pos_std, rng=rng,
                           label="" if tid == "ego" else f"{tid}>")
            if run is not None:
                runs.append(run)
                egos.append(tid)
    else:
        if rec.ego is None:
            raise EvaluationError(f"{rec.path}: no ego motion; cannot evaluate")
        r = rec.in_frame("ego")
        noise_tracks = [tr.select(np.hypot(tr.x, tr.y) <= cfg.max_range_m) for tr in r.targets.values()
                        if tr.category in VEHICLE_CATEGORIES and np.any(np.hypot(tr.x, tr.y) <= cfg.max_range_m)]
        noise = estimate_position_noise(noise_tracks)
        if cfg.position_std_m is not None:
            pos_std = (float(cfg.position_std_m),) * 2
        elif noise["sigma_x_m"] is None:
            raise EvaluationError(f"{rec.path}: too few radar samples to estimate the measurement noise; "
                                  "give position_std_m")
        else:
            pos_std = (max(noise["sigma_x_m"], _MIN_SIGMA_M), max(noise["sigma_y_m"], _MIN_SIGMA_M))
        grid = np.arange(r.ego.t[0], r.ego.t[-1] + 1e-9, cfg.dt_s)
        run = _run_one(r.ego, r.targets, grid, cfg, ground_truth=False, position_std=pos_std, rng=rng)
        if run is not None:
            runs.append(run)
            egos.append("ego")
        meta["ego_channels"] = ["yaw_rate (IMU gyro)", "speed (CAN)", "longitudinal_acceleration (from CAN speed)"]
    if not runs:
        raise EvaluationError(f"{rec.path}: no vehicle track with in-range samples over >= {cfg.min_track_s:g} s "
                              f"(max range {cfg.max_range_m:g} m); nothing to evaluate")
    noise = estimate_position_noise(noise_tracks)
    noise["source"] = "labels (ground truth)" if ground_truth else "radar objects"
    ego_nis = np.concatenate([r.ego_nis for r in runs])
    ego_inn = np.concatenate([r.ego_innovation for r in runs])
    meta["ego_filter"] = {"channels": list(runs[0].ego_channels),
                          **nis_metrics(ego_nis, ego_inn, len(runs[0].ego_channels))}

    def cat(attr):
        dicts = [getattr(r, attr) for r in runs]
        return {k: _hcat([d[k] for d in dicts]) for k in dicts[0]}

    res = EvaluationResult(
        format=rec.format, name=rec.name, path=str(rec.path), config=cfg, ground_truth=ground_truth,
        position_std_m=pos_std, ids=[i for r in runs for i in r.ids], t=_hcat([r.t for r in runs]),
        z=_hcat([r.z for r in runs]), truth=_hcat([r.truth for r in runs]) if ground_truth else None,
        mask=_hcat([r.mask for r in runs], False), turning=_hcat([r.turning for r in runs], False),
        yaw_rate=_hcat([r.yaw_rate for r in runs]), target_speed=_hcat([r.target_speed for r in runs]),
        delta=cat("delta"), nees=cat("nees"), nis=cat("nis"),
        innovation=cat("innovation"), estimate=cat("estimate"), egos=egos, noise_estimate=noise, meta=meta)
    res.seconds = time.perf_counter() - t0
    return res


# --------------------------------------------------------------------------------------------
# outputs and the command
# --------------------------------------------------------------------------------------------

def _figures(res: EvaluationResult, folder: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    top = "exact" if "exact" in res.config.variants else res.config.variants[0]
    # tracks in the ego frame: the longest few
    lengths = res.mask.sum(axis=0)
    show = np.argsort(-lengths, kind="stable")[:4]
    fig, ax = plt.subplots(figsize=(7, 5.5))
    for c in show:
        ok = res.mask[:, c]
        ref = res.truth[:, c] if res.truth is not None else res.z[:, c]
        (line,) = ax.plot(ref[ok, 1], ref[ok, 0], "-", lw=2.0, alpha=0.5,
                          label=f"{res.ids[c][:18]} {'label' if res.truth is not None else 'radar'}")
        if res.truth is not None:
            ax.plot(res.z[ok, c, 1], res.z[ok, c, 0], ".", ms=2, color=line.get_color(), alpha=0.5)
        for key, style in ((f"{top}/C", "-"), (f"{top}/A", ":")):
            if key in res.estimate:
                est = res.estimate[key][:, c]
                ax.plot(est[ok, 1], est[ok, 0], style, lw=0.9, color=line.get_color(),
                        label=f"{key.split('/')[1]} estimate" if c == show[0] else None)
    ax.plot([0], [0], "k^", ms=8, label="ego")
    ax.invert_xaxis()
    ax.set(title=f"{res.name}: targets in the ego frame", xlabel="y (left) [m]", ylabel="x (forward) [m]")
    ax.legend(fontsize=6)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(folder / "tracks_ego_frame.png", dpi=80)
    plt.close(fig)
    names.append("tracks_ego_frame.png")
    # errors (or NIS) over the track's own time
    fig, ax = plt.subplots(figsize=(8, 4))
    what = res.delta if res.ground_truth else res.nis
    keys = (["raw"] if res.ground_truth else []) + [f"{top}/{m}" for m in res.config.models]
    if "global" in what:
        keys.append("global")
    tt = res.t
    for key in keys:
        v = what[key]
        bins = np.round(tt / res.config.dt_s).astype(float)
        ok = np.isfinite(v) & np.isfinite(bins)
        ub = np.unique(bins[ok])
        med = [np.median(v[ok & (bins == b)]) for b in ub]
        ax.plot(ub * res.config.dt_s, med, lw=1.2, label=f"{key} median over tracks")
    if res.ground_truth:
        ax.set(ylabel="Δ [m]", yscale="log")
    else:
        ax.axhline(2.0, color="k", lw=0.8, ls="--", label="E[NIS] = 2")
        ax.set(ylabel="NIS", yscale="log")
    ax.set(title=f"{res.name}: {'errors against the labels' if res.ground_truth else 'NIS'} over time",
           xlabel="t [s]")
    ax2 = ax.twinx()
    ok = np.isfinite(tt) & np.isfinite(res.yaw_rate)
    order = np.argsort(tt[ok])
    ax2.plot(tt[ok][order], res.yaw_rate[ok][order], color="0.6", lw=0.6)
    ax2.set_ylabel("ego yaw rate [rad/s]", color="0.5")
    ax.legend(fontsize=6, loc="upper left")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(folder / "errors_over_time.png", dpi=80)
    plt.close(fig)
    names.append("errors_over_time.png")
    return names


def _report(res: EvaluationResult, figures: list[str]) -> str:
    lines = [f"# egotrack evaluate: {res.format} {res.name}", "", f"Recording: `{res.path}`", "",
             "```", res.table(), "```", "",
             "Model keys are `variant/model`; `measurement` is the raw measurement's own error, `global` the joint",
             "global-frame baseline. See docs/real-data.md for every choice.", ""]
    for f in figures:
        lines += [f"![{f}]({f})", ""]
    return "\n".join(lines)


def write_evaluation(res: EvaluationResult, out: str | Path, *, figures: bool = True) -> list[Path]:
    """results.json, report.md and figures into *out*, atomically as a set (results.json last)."""
    from .study_report import write_atomically

    def write(tmp: Path) -> list[str]:
        names = _figures(res, tmp) if figures else []
        (tmp / "report.md").write_text(_report(res, names), encoding="utf-8")
        (tmp / "results.json").write_text(json.dumps(res.summary(), indent=2), encoding="utf-8")
        return [*names, "report.md", "results.json"]

    return write_atomically(out, write)


__all__ = [
    "VEHICLE_CATEGORIES",
    "EvaluationConfig",
    "EvaluationError",
    "EvaluationResult",
    "error_metrics",
    "estimate_position_noise",
    "evaluate_recording",
    "nis_metrics",
    "write_evaluation",
]
