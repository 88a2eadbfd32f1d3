"""``egotrack track``: the multi-target tracker on a scene, scored against the truth (docs/tracking.md).

A run (:func:`run_tracking`):

1. builds the scenes (:mod:`egotrack.simulation.scenes`): the synthetic one, or every scene of a
   recording (CommonRoad: the ``egos`` longest vehicles in turn; AV2; comma2k19 with its own radar
   objects as detections);
2. simulates each scene's detections from the truth (:mod:`egotrack.simulation.detections`: field
   of view, P_D, clutter, noise; seeded) and the ego estimate: the ego EKF of
   :mod:`egotrack.experiments.setup` on the ego's proprioception (speed, yaw rate, accelerations;
   synthetic noise on ground-truth scenes, the car's own signals on comma2k19, whose radar noise
   the tracker takes as estimated from the data, floored at ``MIN_SIGMA_M``);
3. runs every tracker on the same detections and ego estimates, as independent tasks through
   :func:`~egotrack.experiments.executors.map_tasks` (inline, a process pool or Dask):
   ``egotrack-gnn`` and ``egotrack-jpda`` (:class:`egotrack.tracking.Tracker` over the relative
   EKF of ``model``), and with ``compare_stonesoup`` Stone Soup's ``MultiTargetTracker`` with GNN
   2-D assignment (:mod:`.tracking_stonesoup`): ``stonesoup-naive-cv`` (constant velocity in the
   ego frame, no ego compensation) and ``stonesoup-egotrack-model`` (egotrack's relative model
   through :mod:`egotrack.interop.stonesoup`);
4. scores every scan: GOSPA (p = 2, cut-off c, α = 2) with its parts and OSPA between the
   confirmed tracks' positions and the true targets inside the field of view, identity switches
   over the GOSPA assignment, confirmed-track counts, time per scan; and the same over the
   ego's turning scans (|yaw rate| > ``turning_yaw_rate_radps``) and straight ones; with TrackEval
   installed (``egotrack[mot]``) also CLEAR-MOT and HOTA
   (:func:`egotrack.analysis.multitarget.clear_mot_hota`).

:class:`TrackingResult` holds it all; :mod:`.tracking_report` writes results.json, the tracks table,
report.md and the figures.
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from .._records import ArrayRecord
from ..analysis.metrics import nis_metrics
from ..analysis.multitarget import clear_mot_hota, gospa, identity_switches, ospa
from ..errors import EgotrackError
from ..filters import run_filter
from ..recordings import Recording
from ..simulation.detections import DetectionSettings, simulate_scan
from ..simulation.scenes import Scene, recording_scenes, synthetic_recording
from ..tracking import Initiator, ScanResult, Tracker
from .config import TrackingConfig
from .executors import map_tasks
from .setup import EGO_FIELDS, MIN_SIGMA_M, NoiseModel, ego_estimator, recording_ego_sensor, tracking_filter

#: Tracker names (the keys of results.json's ``trackers``).
EGOTRACK_TRACKERS = {"gnn": "egotrack-gnn", "jpda": "egotrack-jpda"}
STONESOUP_TRACKERS = ("stonesoup-naive-cv", "stonesoup-egotrack-model")
#: Scene names ``--scene`` accepts.
SCENES = ("synthetic",)


class TrackingError(EgotrackError, ValueError):
    """A tracking run cannot be made (no scene, nothing to track)."""


@dataclass(frozen=True, eq=False)
class PreparedScene(ArrayRecord):
    """A scene with what every tracker gets: detections ``z`` (per scan (D_k, m)), their ``origin``
    (index of the true target, -1 clutter; None for real detections), the ego estimate ``x_ego``
    (K, 6), ``P_ego`` (K, 6, 6), and per scan the targets inside the field of view (``visible``,
    indices into the scene's targets) and whether the ego turns (``turning``)."""

    scene: Scene
    z: list[np.ndarray]
    origin: list[np.ndarray] | None
    x_ego: np.ndarray
    P_ego: np.ndarray
    visible: list[np.ndarray]
    turning: np.ndarray
    ego_nis: dict = field(default_factory=dict)
    position_std_m: float | None = None  # real detections: the noise the trackers assume
    position_std_source: str | None = None  # real detections: "estimated" (from the recording) or "configured"

    def detection_settings(self, cfg: TrackingConfig) -> DetectionSettings:
        """*cfg*'s detection settings with the noise every tracker of this scene assumes (on real
        detections its ``position_std_m``; egotrack's and Stone Soup's trackers alike)."""
        if self.position_std_m is None:
            return cfg.detections
        return cfg.detections.replace(position_std_m=self.position_std_m)


@dataclass(frozen=True)
class TrackerRun:
    """One tracker on one scene: its per-scan results (in its own state space) and where the
    position is in that state."""

    name: str
    scene: str
    results: list[ScanResult]
    position_indices: tuple[int, int] = (0, 1)
    state_names: tuple[str, ...] = ()

    def positions(self, k: int) -> np.ndarray:
        return self.results[k].x[:, list(self.position_indices)]


#: The filters' noise: the study's (the paper's CTRA and white-noise-jerk values, the ego's CTRA).
NOISE = NoiseModel()


def _ego(scene: Scene, cfg: TrackingConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
    """The ego EKF on the scene's proprioception: synthetic noise on ground-truth scenes, the car's
    own yaw rate, speed and longitudinal acceleration on real ones (comma2k19)."""
    channels, sensor = recording_ego_sensor(cfg, scene.ground_truth)
    e = scene.ego.at(scene.t)
    prop = np.column_stack([e[EGO_FIELDS[c]] for c in channels])
    for c in range(prop.shape[1]):  # holes (outside a stream's span): nearest values
        bad = ~np.isfinite(prop[:, c])
        if np.all(bad):
            raise TrackingError(f"{scene.name}: no {channels[c]} for the ego estimator")
        if np.any(bad):
            prop[bad, c] = np.interp(scene.t[bad], scene.t[~bad], prop[~bad, c])
    if scene.ground_truth:
        prop = prop + rng.standard_normal(prop.shape) * np.sqrt(np.diag(sensor.R))
    est = ego_estimator(sensor, NOISE)
    dt = np.r_[cfg.dt_s, np.diff(scene.t)]
    hist = run_filter(est.ekf, est.initial_state(prop[:1]), dt, prop[:, None], sensor)
    return hist.x[:, 0], hist.P[:, 0], nis_metrics(hist.nis[:, 0], hist.innovation[:, 0], len(channels))


def prepare(scene: Scene, cfg: TrackingConfig, seed: int) -> PreparedScene:
    """Detections and ego estimates of *scene* (module docstring, step 2), from *seed*."""
    rng = np.random.default_rng(seed)
    x_ego, P_ego, ego_nis = _ego(scene, cfg, rng)
    fov = cfg.detections.field_of_view
    yaw_rate = scene.ego.at(scene.t)["yaw_rate"]
    turning = np.abs(np.nan_to_num(yaw_rate)) > cfg.turning_yaw_rate_radps
    if not scene.ground_truth:
        noise = scene.meta.get("position_noise", {})
        sig = [noise.get("sigma_x_m"), noise.get("sigma_y_m")]
        if cfg.real_position_std_m is not None:
            std, source = cfg.real_position_std_m, "configured"
        elif None not in sig:
            std, source = max(MIN_SIGMA_M, *sig), "estimated"
        else:  # too few samples to estimate it
            std, source = cfg.detections.position_std_m, "configured"
        return PreparedScene(scene, [np.asarray(d, dtype=float) for d in scene.detections], None, x_ego, P_ego,
                             [np.zeros(0, dtype=np.intp)] * scene.steps, turning, ego_nis, float(std), source)
    zs, origins, visible = [], [], []
    radar = cfg.detections.sensor == "radar"
    for k in range(scene.steps):
        p = scene.positions[k]
        det = simulate_scan(p, cfg.detections, rng, scene.velocities[k] if radar else None)
        zs.append(det.z)
        origins.append(det.origin)
        visible.append(np.flatnonzero(fov.contains(p)))
    return PreparedScene(scene, zs, origins, x_ego, P_ego, visible, turning, ego_nis)


def tracker_config(cfg: TrackingConfig, association: str, real_detections: bool):
    """The tracker's settings: *association*, and on simulated detections the simulated sensor's
    P_D and clutter density (floored at 0.01 false detections per scan)."""
    t = cfg.tracker.replace(association=association)
    if real_detections:
        return t
    d = cfg.detections
    lam = (d if d.clutter_per_scan >= 0.01 else d.replace(clutter_per_scan=0.01)).clutter_density
    return t.replace(detection_probability=min(d.pd, 0.999), clutter_density=lam, new_target_density=lam)


def run_egotrack(prepared: PreparedScene, cfg: TrackingConfig, association: str,
                 progress: Callable[[int, int], None] | None = None) -> TrackerRun:
    """egotrack's tracker (*association* gnn or jpda) on a prepared scene."""
    m, ekf, sensor = tracking_filter(cfg.model, cfg.variant, NOISE, prepared.detection_settings(cfg))
    tcfg = tracker_config(cfg, association, not prepared.scene.ground_truth)
    def make() -> Tracker:
        return Tracker(ekf, sensor, Initiator(m, sensor, tcfg.initiation), tcfg, coverage=cfg.detections.field_of_view)

    # warm-up: one untimed pass over the scene loads every compiled function the run uses (numba
    # loads each from its cache on first use, ~0.1 s in all, once per process), so that the timing
    # is the steady per-scan cost
    make().run(prepared.scene.t, prepared.z, prepared.x_ego, prepared.P_ego)
    results = make().run(prepared.scene.t, prepared.z, prepared.x_ego, prepared.P_ego, progress)
    return TrackerRun(EGOTRACK_TRACKERS[association], prepared.scene.name, results, (0, 1), m.state_names)


def _task(prepared: PreparedScene, cfg: TrackingConfig, name: str) -> TrackerRun:
    if name in STONESOUP_TRACKERS:
        from .tracking_stonesoup import run_stonesoup

        return run_stonesoup(prepared, cfg, name)
    association = next(a for a, n in EGOTRACK_TRACKERS.items() if n == name)
    return run_egotrack(prepared, cfg, association)


# -- scoring --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Scores(ArrayRecord):
    """Per-scan scores of one run: ``gospa`` (K,), its ``localisation``, ``missed``, ``false`` parts
    (K,) (m²), ``ospa`` (K,), ``confirmed`` (K,), ``seconds`` (K,), ``id_switches``; NaN GOSPA
    for scenes without truth."""

    gospa: np.ndarray
    localisation: np.ndarray
    missed: np.ndarray
    false: np.ndarray
    ospa: np.ndarray
    confirmed: np.ndarray
    seconds: np.ndarray = field(compare=False)  # (a wall time: two equal results may differ in it)
    id_switches: int


def score(prepared: PreparedScene, run: TrackerRun, c: float) -> Scores:
    """GOSPA, OSPA, identity switches, counts and time of *run* on *prepared* (module docstring)."""
    K = len(run.results)
    out = {k: np.full(K, np.nan) for k in ("gospa", "localisation", "missed", "false", "ospa")}
    confirmed = np.array([r.ids.size for r in run.results], dtype=float)
    seconds = np.array([r.seconds for r in run.results])
    truth_ids, matched = [], []
    if prepared.scene.ground_truth:
        for k, r in enumerate(run.results):
            vis = prepared.visible[k]
            X = prepared.scene.positions[k, vis]
            Y = run.positions(k)
            g = gospa(X, Y, c)
            out["gospa"][k], out["localisation"][k], out["missed"][k], out["false"][k] = \
                g.distance, g.localisation, g.missed, g.false
            out["ospa"][k] = ospa(X, Y, c)
            truth_ids.append([prepared.scene.target_ids[i] for i in vis])
            matched.append([int(r.ids[a]) if a >= 0 else None for a in g.assignment])
    switches = identity_switches(truth_ids, matched) if truth_ids else 0
    return Scores(out["gospa"], out["localisation"], out["missed"], out["false"], out["ospa"], confirmed, seconds,
                  switches)


def _has_trackeval() -> bool:
    return importlib.util.find_spec("trackeval") is not None


def _mean(v: np.ndarray) -> float | None:
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else None


@dataclass
class TrackingResult:
    """Everything one ``egotrack track`` run measured; :meth:`summary` is results.json."""

    config: TrackingConfig
    source: str
    prepared: list[PreparedScene]
    runs: dict[str, list[TrackerRun]]
    scores: dict[str, list[Scores]]
    seconds: float = 0.0

    @property
    def ground_truth(self) -> bool:
        return all(p.scene.ground_truth for p in self.prepared)

    def _cat(self, name: str, attr: str) -> np.ndarray:
        return np.concatenate([getattr(s, attr) for s in self.scores[name]])

    def tracker_summary(self, name: str) -> dict:
        turning = np.concatenate([p.turning for p in self.prepared])
        g = self._cat(name, "gospa")
        out = {
            "gospa_mean": _mean(g), "gospa_localisation": _mean(self._cat(name, "localisation")),
            "gospa_missed": _mean(self._cat(name, "missed")), "gospa_false": _mean(self._cat(name, "false")),
            "ospa_mean": _mean(self._cat(name, "ospa")),
            "gospa_turning_mean": _mean(g[turning]), "gospa_straight_mean": _mean(g[~turning]),
            "time_per_scan_ms": 1e3 * float(np.mean(self._cat(name, "seconds"))),
            "confirmed_tracks_mean": float(np.mean(self._cat(name, "confirmed"))),
            "id_switches": int(sum(s.id_switches for s in self.scores[name])),
            "scans": int(g.size),
        }
        out["clear_mot"] = self._clear_mot(name) if self.ground_truth and _has_trackeval() else None
        lifetimes, nis = [], []
        for run in self.runs[name]:
            seen: dict[int, list[float]] = {}
            for r in run.results:
                for i in r.ids:
                    seen.setdefault(int(i), []).append(r.t)
                if r.nis is not None:
                    nis.append(r.nis)
            lifetimes += [max(v) - min(v) for v in seen.values()]
        out["tracks_confirmed"] = len(lifetimes)
        out["track_lifetime_mean_s"] = float(np.mean(lifetimes)) if lifetimes else None
        if nis:
            out["nis"] = nis_metrics(np.concatenate(nis), None, self.prepared[0].z[0].shape[1])
        return out

    def _clear_mot(self, name: str) -> dict:
        """CLEAR-MOT and HOTA over every scene (TrackEval; ids prefixed by the scene)."""
        gi, gp, ti, tp = [], [], [], []
        for prep, run in zip(self.prepared, self.runs[name], strict=True):
            sc = prep.scene
            for k, r in enumerate(run.results):
                gi.append([f"{sc.name}/{sc.target_ids[i]}" for i in prep.visible[k]])
                gp.append(sc.positions[k, prep.visible[k]])
                ti.append([f"{sc.name}/{i}" for i in r.ids])
                tp.append(run.positions(k))
        return clear_mot_hota(gi, gp, ti, tp, self.config.gospa_cutoff_m)

    def used_detection_settings(self) -> dict:
        """The simulator's P_D and clutter (None on real detections), and what the trackers
        assumed: P_D, clutter density, and σ, which on real ones (comma2k19's radar) is estimated
        from the recording or configured (``position_std_source``). The simulator's values had
        been reported on real detections, though unused (review)."""
        d, real = self.config.detections, not self.ground_truth
        t = tracker_config(self.config, "gnn", real)
        stds = sorted({p.position_std_m for p in self.prepared if p.position_std_m is not None})
        std = (stds[0] if len(stds) == 1 else stds) if real and stds else d.position_std_m
        sources = sorted({p.position_std_source for p in self.prepared if p.position_std_source})
        return {"detections": "real" if real else "simulated",
                # the simulator's (None on real detections), then what the trackers assume
                "pd": None if real else d.pd, "clutter_per_scan": None if real else d.clutter_per_scan,
                "tracker_pd": t.detection_probability, "tracker_clutter_density": t.clutter_density,
                "position_std_m": std, "position_std_source": "/".join(sources) if real else "configured"}

    def summary(self) -> dict:
        d = self.config.detections
        scans = sum(p.scene.steps for p in self.prepared)
        dets = [z.shape[0] for p in self.prepared for z in p.z]
        clutter = [int(np.sum(o < 0)) for p in self.prepared if p.origin is not None for o in p.origin]
        return {
            "scene": {"source": self.source, "scenes": [p.scene.name for p in self.prepared], "scans": scans,
                      "ground_truth": self.ground_truth,
                      "targets": int(sum(len(p.scene.target_ids) for p in self.prepared)),
                      "turning_scans": int(sum(int(p.turning.sum()) for p in self.prepared)),
                      "detections_per_scan": float(np.mean(dets)) if dets else 0.0,
                      "clutter_per_scan_measured": float(np.mean(clutter)) if clutter else None},
            "settings": {**self.used_detection_settings(), "sensor": d.sensor, "fov_deg": d.fov_deg,
                         "range_m": d.range_m, "model": self.config.model,
                         "variant": self.config.variant, "seed": self.config.seed,
                         "gospa_cutoff_m": self.config.gospa_cutoff_m, "gospa_p": 2, "gospa_alpha": 2,
                         "turning_yaw_rate_radps": self.config.turning_yaw_rate_radps,
                         "config": self.config.to_dict()},
            "trackers": {name: self.tracker_summary(name) for name in self.runs},
            "ego_filter": self.prepared[0].ego_nis if self.prepared else {},
            "seconds": self.seconds,
        }


def scenes_of(cfg: TrackingConfig, recording: Recording | None = None, scene: str | None = None) -> list[Scene]:
    """The scenes of a run: every scene of *recording*, or the named synthetic *scene*."""
    if recording is not None:
        return recording_scenes(recording, egos=cfg.egos, dt_s=cfg.dt_s)
    if scene not in (None, *SCENES):
        raise TrackingError(f"--scene: expected one of {', '.join(SCENES)} (or give a recording path), got {scene!r}")
    rec = synthetic_recording(cfg.seed, duration_s=cfg.duration_s, targets=cfg.targets)
    return recording_scenes(rec)


def tracker_names(cfg: TrackingConfig) -> list[str]:
    names = [EGOTRACK_TRACKERS[a] for a in cfg.associations]
    return names + (list(STONESOUP_TRACKERS) if cfg.compare_stonesoup else [])


def run_tracking(cfg: TrackingConfig | None = None, recording: Recording | None = None, scene: str | None = None, *,
                 executor: Executor | None = None, workers: int = 1,
                 progress: Callable[[int, int], None] | None = None) -> TrackingResult:
    """Run and score every tracker on a recording's scenes or the synthetic scene.

    Parameters
    ----------
    cfg : TrackingConfig, optional
        Every choice (default ``TrackingConfig()``).
    recording : Recording, optional
        A loaded recording; without it, the synthetic *scene*.
    scene : str, optional
        ``"synthetic"`` (the default when no recording is given).
    executor, workers, progress
        Where the (tracker, scene) tasks run (:func:`~egotrack.experiments.executors.map_tasks`).

    Returns
    -------
    TrackingResult

    Raises
    ------
    TrackingError
        On an unknown scene name.
    """
    cfg = cfg or TrackingConfig()
    if cfg.compare_stonesoup:
        from .tracking_stonesoup import require_stonesoup

        require_stonesoup()
    t0 = time.perf_counter()
    scenes = scenes_of(cfg, recording, scene)
    seeds = np.random.SeedSequence(cfg.seed).spawn(len(scenes))
    prepared = [prepare(s, cfg, sd) for s, sd in zip(scenes, seeds, strict=True)]
    names = tracker_names(cfg)
    tasks = [(p, cfg, n) for n in names for p in prepared]
    outputs = map_tasks(_task, tasks, executor=executor, workers=workers, progress=progress)
    runs: dict[str, list[TrackerRun]] = {n: [] for n in names}
    scores: dict[str, list[Scores]] = {n: [] for n in names}
    for (p, _, n), run in zip(tasks, outputs, strict=True):
        runs[n].append(run)
        scores[n].append(score(p, run, cfg.gospa_cutoff_m))
    source = "synthetic" if recording is None else f"{recording.format}:{recording.path}"
    return TrackingResult(cfg, source, prepared, runs, scores, time.perf_counter() - t0)


__all__ = ["EGOTRACK_TRACKERS", "SCENES", "STONESOUP_TRACKERS", "PreparedScene", "Scores", "TrackerRun",
           "TrackingError", "TrackingResult", "prepare", "run_egotrack", "run_tracking", "scenes_of", "score",
           "tracker_config", "tracker_names"]
