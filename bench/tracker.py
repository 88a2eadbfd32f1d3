"""Benchmark: time per scan of the multi-target tracker, egotrack against Stone Soup in the same run.

The case of issue 14: **64 tracks and 200 detections per scan**. 64 targets stand at random in an
all-round field of view (360°, 10-140 m, at least 8 m apart) and move at small random velocities
relative to the ego, which drives straight at 15 m/s; every scan detects each target (P_D = 1,
σ = 0.3 m) and adds 136 false detections uniform over the field of view (λ = 2.2e-3 / m²), so that
every scan holds exactly 200 detections (shuffled). The ego estimate is the truth with a fixed
covariance. After ``--warmup`` scans (births and confirmation) the next ``--scans`` are timed.

Trackers, on the same detections and ego estimates (``egotrack.experiments.tracking``):

* ``egotrack-gnn`` / ``egotrack-jpda`` — :class:`egotrack.tracking.Tracker` over model C's EKF
  (``Tracker.step``: predict all tracks, gate 64 × 200, associate, update, manage, births);
* ``stonesoup-naive-cv`` / ``stonesoup-egotrack-model`` — Stone Soup's ``MultiTargetTracker`` with
  ``GNNWith2DAssignment``, ``DistanceHypothesiser`` (Mahalanobis, the same χ² gate), a
  ``MultiMeasurementInitiator`` and deleters (``egotrack.experiments.tracking_stonesoup``): a
  constant-velocity model, and egotrack's model C through ``egotrack.interop.stonesoup``.

Time per scan is taken per scan (``time.perf_counter`` around ``Tracker.step`` and around one
iteration of Stone Soup's tracker); each egotrack tracker runs ``--repeats`` times on fresh trackers
(Stone Soup's ``--stonesoup-repeats`` times: it takes seconds per scan), the trackers' runs
interleaved (round r runs every tracker that has an r-th run), and the best run's median
over the timed scans is reported, with the ratio to egotrack-gnn. The machine is
shared and noisy: read the ratios, measured in the same run, not the absolute times.

Run: ``python bench/tracker.py [--quick] [--json OUT]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys

import numpy as np

from egotrack.experiments.config import TrackingConfig
from egotrack.experiments.tracking import PreparedScene, run_egotrack
from egotrack.recordings import EgoMotion
from egotrack.simulation.detections import DetectionSettings
from egotrack.simulation.scenes import Scene

TRACKS, DETECTIONS, DT = 64, 200, 0.1
CONFIG = TrackingConfig(detections=DetectionSettings(fov_deg=360.0, range_m=150.0, min_range_m=1.0,
                                                     position_std_m=0.3, pd=1.0,
                                                     clutter_per_scan=float(DETECTIONS - TRACKS)))


def scene(scans: int, seed: int = 0) -> PreparedScene:
    rng = np.random.default_rng(seed)
    fov = CONFIG.detections.field_of_view
    grid = []
    while len(grid) < TRACKS:  # rejection sampling: 10-140 m, >= 8 m from every other
        p = fov.sample(1, rng)[0]
        if 10 < np.hypot(*p) < 140 and all(np.hypot(*(p - q)) >= 8.0 for q in grid):
            grid.append(p)
    p0 = np.array(grid)
    v = rng.uniform(-1.0, 1.0, size=(TRACKS, 2))
    t = np.arange(scans) * DT
    truth = p0[None] + t[:, None, None] * v[None]  # (K, 64, 2)
    zs = []
    for k in range(scans):
        z = np.concatenate([truth[k] + rng.normal(size=(TRACKS, 2)) * 0.3, fov.sample(DETECTIONS - TRACKS, rng)])
        zs.append(z[rng.permutation(DETECTIONS)])
    speed = np.full(scans, 15.0)
    zero = np.zeros(scans)
    ego = EgoMotion(t=t, x=15.0 * t, y=zero, yaw=zero, speed=speed, yaw_rate=zero, accel_lon=zero, accel_lat=zero,
                    vx=speed, vy=zero)
    sc = Scene("bench-64x200", t, ego, tuple(f"t{i}" for i in range(TRACKS)), truth, np.broadcast_to(v, truth.shape))
    x_ego = np.tile([0.0, 0.0, 0.0, 0.0, 15.0, 0.0], (scans, 1))
    P_ego = np.tile(np.diag([0.0, 0.0, 0.0, 1e-4, 0.01, 0.01]), (scans, 1, 1))
    return PreparedScene(sc, zs, None, x_ego, P_ego, [np.arange(TRACKS)] * scans, np.zeros(scans, bool))


def timed(name: str, prep: PreparedScene, cfg: TrackingConfig, warmup: int) -> tuple[float, float]:
    """(median seconds per timed scan, mean confirmed tracks over them) of one fresh run."""
    if name.startswith("egotrack-"):
        run = run_egotrack(prep, cfg, name.removeprefix("egotrack-"))
    else:
        from egotrack.experiments.tracking_stonesoup import run_stonesoup

        run = run_stonesoup(prep, cfg, name)
    res = run.results[warmup:]
    return float(np.median([r.seconds for r in res])), float(np.mean([r.ids.size for r in res]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer scans and repeats")
    ap.add_argument("--scans", type=int, default=None, help="timed scans (default 30, quick 10)")
    ap.add_argument("--warmup", type=int, default=10, help="scans before timing (births, confirmation)")
    ap.add_argument("--repeats", type=int, default=None, help="runs per egotrack tracker (default 3, quick 1)")
    ap.add_argument("--stonesoup-repeats", type=int, default=1,
                    help="runs per Stone Soup tracker (default 1: it takes seconds per scan)")
    ap.add_argument("--no-stonesoup", action="store_true", help="egotrack only")
    ap.add_argument("--json", help="write the numbers here")
    args = ap.parse_args(argv)
    scans = args.scans or (10 if args.quick else 30)
    repeats = args.repeats or (1 if args.quick else 3)
    cfg = CONFIG.replace(compare_stonesoup=not args.no_stonesoup)
    prep = scene(args.warmup + scans)
    names = ["egotrack-gnn", "egotrack-jpda"] + ([] if args.no_stonesoup else
                                                 ["stonesoup-naive-cv", "stonesoup-egotrack-model"])
    reps = {name: repeats if name.startswith("egotrack-") else args.stonesoup_repeats for name in names}
    runs: dict[str, list] = {name: [] for name in names}
    for r in range(max(reps.values())):  # the trackers' runs interleaved, so that a phase of the machine hits all
        for name in names:
            if r < reps[name]:
                runs[name].append(timed(name, prep, cfg, args.warmup))
    out = {}
    for name in names:
        best = min(runs[name])
        out[name] = {"ms_per_scan": 1e3 * best[0], "confirmed_tracks": best[1],
                     "runs_ms": [1e3 * r[0] for r in runs[name]]}
    ref = out["egotrack-gnn"]["ms_per_scan"]
    print(f"{TRACKS} targets, {DETECTIONS} detections per scan, {scans} timed scans after {args.warmup}, "
          f"best of {repeats} run(s) (Stone Soup: {args.stonesoup_repeats}); "
          f"CPU {platform.processor() or platform.machine()}, "
          f"EGOTRACK_BACKEND={os.environ.get('EGOTRACK_BACKEND', 'default')}")
    print(f"{'tracker':<28}{'ms / scan':>12}{'confirmed':>11}{'x egotrack-gnn':>16}")
    for name, r in out.items():
        print(f"{name:<28}{r['ms_per_scan']:>12.3f}{r['confirmed_tracks']:>11.1f}{r['ms_per_scan'] / ref:>16.1f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"tracks": TRACKS, "detections": DETECTIONS, "scans": scans, "repeats": repeats,
                       "python": sys.version.split()[0], "trackers": out}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
