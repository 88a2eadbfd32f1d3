"""Running the filters on a recording: the ego EKF on the grid, then every relative model (and the
global baseline) on the aligned targets, all built by :mod:`egotrack.experiments.setup`."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..._records import ArrayRecord
from ...analysis.bounds import pcrb
from ...analysis.metrics import estimate_position_noise, nees, nis_metrics, position_error
from ...errors import EgotrackError
from ...filters import run_filter
from ...filters.imm_smoother import smooth_imm
from ...filters.smoother import rts_smoother
from ...geometry import global_to_ego
from ...recordings import VEHICLE_CATEGORIES, EgoMotion, Recording
from ..config import EvaluationConfig
from ..setup import (
    BOUND_MODEL,
    EGO_FIELDS,
    MIN_SIGMA_M,
    NoiseModel,
    ego_estimator,
    global_baseline,
    global_baseline_initial,
    imm_filter,
    imm_initial,
    initial_estimate,
    recording_ego_sensor,
    relative_filter,
)
from .alignment import align_targets, hcat
from .result import EvaluationResult
from .truth import aligned_truth

GROUND_TRUTH_FORMATS = ("av2", "commonroad")
#: Synthetic position noise of ground-truth runs when none is configured (m).
DEFAULT_POSITION_STD_M = 0.3


class EvaluationError(EgotrackError, ValueError):
    """A recording cannot be evaluated (no ego, no suitable target)."""


@dataclass(eq=False)
class _Run(ArrayRecord):
    """Aligned arrays of one ego's targets: step j of column n is grid step k0[n] + j."""

    ids: list[str]
    t: np.ndarray          # (K, N) time, NaN past a track's end
    z: np.ndarray          # (K, N, 2) measurements, NaN where none
    truth: np.ndarray | None
    mask: np.ndarray       # (K, N)
    turning: np.ndarray    # (K, N) bool
    yaw_rate: np.ndarray   # (K, N) ego yaw rate (recorded/derived, not the estimate)
    target_speed: np.ndarray  # (K, N) over ground where the format gives it (CommonRoad)
    delta: dict = field(default_factory=dict)
    nees: dict = field(default_factory=dict)
    nis: dict = field(default_factory=dict)
    innovation: dict = field(default_factory=dict)
    estimate: dict = field(default_factory=dict)
    smooth_delta: dict = field(default_factory=dict)  # RTS smoother errors, like delta
    smooth_nees: dict = field(default_factory=dict)
    bound: dict = field(default_factory=dict)  # "pcrb", "smoother": (K, N) position MSE bounds, NaN unmeasured
    mode_probabilities: dict = field(default_factory=dict)  # "imm": (K, N, M), NaN unmeasured
    ego_nis: np.ndarray | None = None          # (K_grid,) the ego EKF's NIS
    ego_innovation: np.ndarray | None = None   # (K_grid, m)
    ego_channels: tuple[str, ...] = ()


def _noise(cfg: EvaluationConfig) -> NoiseModel:
    return NoiseModel(heading=cfg.ctra_target_noise, white=cfg.jerk_noise_m2ps6, ego=cfg.ego_noise)


def _run_one(ego: EgoMotion, targets, grid: np.ndarray, cfg: EvaluationConfig, *, ground_truth: bool,
             position_std: tuple[float, float], rng: np.random.Generator, label: str = "") -> _Run | None:
    """Ego EKF on *grid*, then A/B/C (and the global baseline) on every suitable target."""
    noise = _noise(cfg)
    channels, sensor_e = recording_ego_sensor(cfg, ground_truth)
    e = ego.at(grid)
    prop = np.column_stack([e[EGO_FIELDS[c]] for c in channels])
    good = np.all(np.isfinite(prop), axis=1)
    if not np.any(good):
        return None
    first, last = np.flatnonzero(good)[[0, -1]]
    grid, prop, yaw_rate = grid[first:last + 1], prop[first:last + 1], e["yaw_rate"][first:last + 1]
    if not np.all(np.isfinite(prop)):  # a hole inside the span: fill from neighbours (rare)
        for c in range(prop.shape[1]):
            bad = ~np.isfinite(prop[:, c])
            prop[bad, c] = np.interp(grid[bad], grid[~bad], prop[~bad, c])
    z_ego = prop + (rng.standard_normal(prop.shape) * np.sqrt(np.diag(sensor_e.R)) if ground_truth else 0.0)
    est = ego_estimator(sensor_e, noise)
    dt_grid = np.r_[cfg.dt_s, np.diff(grid)]
    ego_hist = run_filter(est.ekf, est.initial_state(z_ego[:1]), dt_grid, z_ego[:, None], sensor_e)
    xe, pe = ego_hist.x[:, 0], ego_hist.P[:, 0]

    aligned = align_targets(targets, grid, interpolate=not ground_truth, max_range_m=cfg.max_range_m,
                            min_track_s=cfg.min_track_s, label=label, with_speed=ground_truth)
    if aligned is None:
        return None
    gi, alive, truth = aligned.grid_index, aligned.alive, aligned.positions
    mask = np.isfinite(truth[..., 0])
    sig = np.asarray(position_std, dtype=float)
    z = truth + rng.standard_normal(truth.shape) * sig if ground_truth else truth.copy()
    dt = np.where(alive, dt_grid[gi], 1e-3)  # past a track's end: tiny steps, nothing measured
    dt[0] = cfg.dt_s
    run = _Run(aligned.ids, np.where(alive, grid[gi], np.nan), z, truth if ground_truth else None, mask,
               np.where(alive, np.abs(yaw_rate[gi]) > cfg.turning_yaw_rate_radps, False),
               np.where(alive, yaw_rate[gi], np.nan), aligned.speed)
    x_ego, p_ego = xe[gi], pe[gi]
    z_in = np.where(mask[..., None], z, 0.0)
    R = np.diag(sig**2)
    if ground_truth:
        run.delta["raw"] = np.where(mask, position_error(z, truth), np.nan)
    run.ego_nis, run.ego_innovation, run.ego_channels = ego_hist.nis[:, 0], ego_hist.innovation[:, 0], channels
    for variant in cfg.variants:
        for name in cfg.models:
            m, ekf, sensor = relative_filter(name, variant, noise, sig)
            hist = run_filter(ekf, initial_estimate(m, z_in[0], R), dt, z_in, sensor, x_ego=x_ego, P_ego=p_ego,
                              mask=mask)
            key = f"{variant}/{name}"
            run.estimate[key] = hist.x[..., :2]
            run.nis[key] = hist.nis
            run.innovation[key] = hist.innovation
            if ground_truth:
                run.delta[key] = np.where(mask, position_error(hist.x, truth), np.nan)
                tr0 = np.where(mask[..., None], truth, 0.0)
                run.nees[key] = np.where(mask, nees(tr0, hist.x[..., :2].copy(), hist.P[..., :2, :2]), np.nan)
                smooth = rts_smoother(ekf, hist, dt, x_ego=x_ego, P_ego=p_ego)
                run.smooth_delta[key] = np.where(mask, position_error(smooth.x, truth), np.nan)
                run.smooth_nees[key] = np.where(mask, nees(tr0, smooth.x[..., :2].copy(), smooth.P[..., :2, :2]),
                                                np.nan)
    if cfg.imm.enabled:
        _run_imm(run, cfg, noise, sig, z_in, R, dt, x_ego, p_ego, mask, truth if ground_truth else None)
    if ground_truth:
        run.bound = _bound(targets, aligned.ids, label, ego, grid, gi, noise, sig, z_in, dt, p_ego, mask)
    if ground_truth and cfg.global_baseline:
        ekf_g, sensor_g = global_baseline(sig, sensor_e, noise)
        start = global_baseline_initial(z_in[0], R, x_ego[0], p_ego[0])
        hist = run_filter(ekf_g, start, dt, np.concatenate([z_in, z_ego[gi]], axis=2), sensor_g, mask=mask)
        x = hist.x
        rel = np.stack(global_to_ego(x[..., 0], x[..., 1], x[..., 6], x[..., 7], x[..., 8]), axis=-1)
        run.estimate["global"] = rel
        run.nis["global"] = hist.nis
        run.innovation["global"] = hist.innovation
        run.delta["global"] = np.where(mask, position_error(rel, run.truth), np.nan)
    return run


def _bound(targets, ids, label, ego: EgoMotion, grid, gi, noise: NoiseModel, sig, z_in, dt, p_ego, mask) -> dict:
    """The bound of C's noise model (the filters' own) along the labelled tracks: position MSE
    bounds (K, N), NaN where nothing was measured or a track's truth cannot be derived."""
    m, ekf, sensor = relative_filter(BOUND_MODEL, "exact", noise, sig)
    target_g, ego_g = aligned_truth(targets, ids, label, ego, grid, gi)
    K, N, _ = target_g.shape
    ok = np.all(np.isfinite(target_g), axis=(0, 2)) & np.all(np.isfinite(ego_g), axis=(0, 2))
    out = {"pcrb": np.full((K, N), np.nan), "smoother": np.full((K, N), np.nan)}
    if np.any(ok):
        n = int(ok.sum())
        truth = m.to_relative(target_g[:, ok].reshape(K * n, -1), ego_g[:, ok].reshape(K * n, -1)).reshape(K, n, -1)
        P0 = initial_estimate(m, z_in[0, ok], np.diag(np.asarray(sig) ** 2)).P
        b = pcrb(ekf, truth, dt[:, ok], sensor, P0, x_ego=ego_g[:, ok], P_ego=p_ego[:, ok], mask=mask[:, ok])
        for which, smoothed in (("pcrb", False), ("smoother", True)):
            out[which][:, ok] = np.where(mask[:, ok], b.position_mse(smoothed), np.nan)
    return out


def _run_imm(run: _Run, cfg: EvaluationConfig, noise: NoiseModel, sig: np.ndarray, z: np.ndarray, R: np.ndarray,
             dt: np.ndarray, x_ego: np.ndarray, p_ego: np.ndarray, mask: np.ndarray, truth: np.ndarray | None) -> None:
    """The IMM of ``cfg.imm`` (docs/imm.md) on the aligned targets, key ``"imm"``; its smoother where
    there are labels."""
    imm, sensors = imm_filter(cfg.imm, noise, sig)
    start = imm_initial(imm, z[0], R, x_ego=x_ego[0], P_ego=p_ego[0])
    hist = imm.run(start, dt, z, sensors, x_ego=x_ego, P_ego=p_ego, mask=mask)
    run.estimate["imm"], run.nis["imm"], run.innovation["imm"] = hist.x[..., :2], hist.nis, hist.innovation
    run.mode_probabilities["imm"] = np.where(mask[..., None], hist.mode_probabilities, np.nan)
    if truth is None:
        return
    smooth = smooth_imm(imm, hist, dt, x_ego=x_ego, P_ego=p_ego)
    tr0 = np.where(mask[..., None], truth, 0.0)
    for out_delta, out_nees, est in ((run.delta, run.nees, hist), (run.smooth_delta, run.smooth_nees, smooth)):
        out_delta["imm"] = np.where(mask, position_error(est.x, truth), np.nan)
        out_nees["imm"] = np.where(mask, nees(tr0, est.x[..., :2].copy(), est.P[..., :2, :2]), np.nan)


def _pick_egos(rec: Recording, count: int) -> list[str]:
    """CommonRoad: the *count* longest vehicle tracks (ties: file order) with a heading throughout."""
    cand = [(-tr.duration, i, tid) for i, (tid, tr) in enumerate(rec.targets.items())
            if tr.category in VEHICLE_CATEGORIES and len(tr) >= 3 and np.all(np.isfinite(tr.yaw))]
    return [tid for _, _, tid in sorted(cand)[:count]]


def evaluate_recording(rec: Recording, config: EvaluationConfig | None = None) -> EvaluationResult:
    """Evaluate the relative models on a recording.

    Parameters
    ----------
    rec : Recording
        A loaded recording (:func:`egotrack.recordings.load`). Ground-truth formats (AV2,
        CommonRoad) are run against their labels with synthetic measurement noise; comma2k19 on
        its own radar objects, with the noise level estimated from them.
    config : EvaluationConfig, optional
        Every choice of the evaluation (default: ``EvaluationConfig()``).

    Returns
    -------
    EvaluationResult
        Errors, NEES, NIS and estimates per model; :meth:`EvaluationResult.summary` is
        results.json.

    Raises
    ------
    EvaluationError
        When the recording has no ego motion or no target that can be evaluated.
    """
    cfg = config or EvaluationConfig()
    t0 = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    ground_truth = rec.format in GROUND_TRUTH_FORMATS
    runs: list[_Run] = []
    egos: list[str] = []
    meta: dict = {}
    if ground_truth:
        sigma = cfg.position_std_m if cfg.position_std_m is not None else DEFAULT_POSITION_STD_M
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
            pos_std = (max(noise["sigma_x_m"], MIN_SIGMA_M), max(noise["sigma_y_m"], MIN_SIGMA_M))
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
        return {k: hcat([d[k] for d in dicts]) for k in dicts[0]}

    res = EvaluationResult(
        format=rec.format, name=rec.name, path=str(rec.path), config=cfg, ground_truth=ground_truth,
        position_std_m=pos_std, ids=[i for r in runs for i in r.ids], t=hcat([r.t for r in runs]),
        z=hcat([r.z for r in runs]), truth=hcat([r.truth for r in runs]) if ground_truth else None,
        mask=hcat([r.mask for r in runs], False), turning=hcat([r.turning for r in runs], False),
        yaw_rate=hcat([r.yaw_rate for r in runs]), target_speed=hcat([r.target_speed for r in runs]),
        delta=cat("delta"), nees=cat("nees"), nis=cat("nis"), smooth_delta=cat("smooth_delta"),
        smooth_nees=cat("smooth_nees"), bound=cat("bound"), mode_probabilities=cat("mode_probabilities"),
        innovation=cat("innovation"), estimate=cat("estimate"), egos=egos, noise_estimate=noise, meta=meta)
    res.seconds = time.perf_counter() - t0
    return res
