"""Why the joint global baseline beats model C on AV2 (docs/real-data.md), measured.

    python studies/ego_information.py [--workers 2] [--trajectories 50]

Three parts, each printing one table:

1. AV2, both logs: C (exact) against the joint global EKF while the proprioceptive noise (the
   synthetic channel noise and the ego EKF's R alike) is scaled by 0.01 ... 10 and the ego
   yaw-acceleration variance of the filters (the ego EKF's and the relative filters' V) is 1 (the
   paper's) or 0.1 rad^2/s^4.
2. AV2: the ego's real yaw acceleration (derivative of its yaw rate) against the filters' CTRA
   assumption, and the ego EKF's yaw-rate error against its own standard deviation (and the
   study's ego EKF's, for comparison).
3. The study (default configuration, the study's ego estimate): C against the joint global EKF,
   with the study's proprioception and with the yaw-rate channels degraded.
"""

import argparse
from dataclasses import replace

import numpy as np

from egotrack.experiments.config import EvaluationConfig, load_config
from egotrack.experiments.evaluation import evaluate_recording
from egotrack.experiments.setup import EGO_FIELDS, NoiseModel, ego_estimator, ego_sensor
from egotrack.experiments.study import reference_trajectories, run_study
from egotrack.filters import run_filter
from egotrack.recordings import load, local_poly_derivatives

LOGS = {"7fab2350": "../shared/data/argoverse2-api-testdata/sensor_logs/7fab2350-7eaf-3b7e-a39d-6937a4c1bede",
        "3b3570b4": "../shared/data/argoverse2-api-testdata/sensor_logs/3b3570b4-7b0b-3268-a571-b0889dbf40b6"}
BASE = replace(EvaluationConfig(models=("C",)), imm=replace(EvaluationConfig().imm, enabled=False))


def scaled(cfg: EvaluationConfig, scale: float, yaw_accel_var: float) -> EvaluationConfig:
    return replace(cfg, yaw_rate_std_radps=cfg.yaw_rate_std_radps * scale, speed_std_mps=cfg.speed_std_mps * scale,
                   accel_lon_std_mps2=cfg.accel_lon_std_mps2 * scale,
                   accel_lat_std_mps2=cfg.accel_lat_std_mps2 * scale, ego_noise=(yaw_accel_var, cfg.ego_noise[1]))


def part_av2(recs: dict) -> None:
    print("AV2: av mean error / RMSE (m), C (exact) vs the joint global EKF")
    print(f"{'log':<10}{'proprio x':>10}{'ego psi_ddot var':>18}{'C':>16}{'global':>16}{'C - global':>12}")
    for name, rec in recs.items():
        for var in (1.0, 0.1):
            for scale in (0.01, 0.3, 1.0, 3.0, 10.0):
                s = evaluate_recording(rec, scaled(BASE, scale, var)).summary()
                c, g = s["models"]["C"], s["baselines"]["global"]
                gap = c["av_mean_error_m"] - g["av_mean_error_m"]
                print(f"{name:<10}{scale:>10g}{var:>18g}{c['av_mean_error_m']:>8.3f}/{c['rmse_m']:.3f}"
                      f"{g['av_mean_error_m']:>8.3f}/{g['rmse_m']:.3f}{gap:>+12.3f}", flush=True)


def part_ego(recs: dict) -> None:
    print("AV2 ego: real yaw acceleration and the ego EKF's yaw-rate error (the evaluation's channels and noise)")
    rng = np.random.default_rng(0)
    for name, rec in recs.items():
        ego = rec.ego
        grid = rec.t
        e = ego.at(grid)
        psi_ddot, _ = local_poly_derivatives(grid, e["yaw_rate"], 0.3)
        sigmas = {"yaw_rate": BASE.yaw_rate_std_radps, "speed": BASE.speed_std_mps,
                  "longitudinal_acceleration": BASE.accel_lon_std_mps2, "lateral_acceleration": BASE.accel_lat_std_mps2}
        sensor = ego_sensor(sigmas)
        prop = np.column_stack([e[EGO_FIELDS[c]] for c in sigmas])
        ok = np.all(np.isfinite(prop), axis=1)
        prop, g, true_rate = prop[ok], grid[ok], e["yaw_rate"][ok]
        z = prop + rng.standard_normal(prop.shape) * np.sqrt(np.diag(sensor.R))
        est = ego_estimator(sensor, NoiseModel(ego=BASE.ego_noise))
        hist = run_filter(est.ekf, est.initial_state(z[:1]), np.r_[BASE.dt_s, np.diff(g)], z[:, None], sensor)
        err = hist.x[5:, 0, 3] - true_rate[5:]
        sd = np.sqrt(hist.P[5:, 0, 3, 3])
        print(f"  {name}: |psi_ddot| p50 {np.nanpercentile(np.abs(psi_ddot), 50):.3f}, p99 "
              f"{np.nanpercentile(np.abs(psi_ddot), 99):.3f}, RMS {np.sqrt(np.nanmean(psi_ddot**2)):.3f} rad/s^2 "
              f"(filters assume sigma {np.sqrt(BASE.ego_noise[0]):.1f}); ego EKF yaw-rate error RMS "
              f"{np.sqrt(np.mean(err**2)):.4f} rad/s against its sigma {np.mean(sd):.4f}")


def part_study_ego(trajectories: int) -> None:
    """The study's ego EKF on its own proprioception: yaw-rate error against its sigma."""
    cfg = load_config(trajectories=trajectories)
    sensor = ego_sensor(cfg.sensors.proprioceptive_sigmas())
    est = ego_estimator(sensor, NoiseModel(ego=cfg.filters.ego_noise))
    rng = np.random.default_rng(0)
    ego = reference_trajectories(cfg).ego  # (K, J, 6)
    z = np.stack([sensor.simulate(e, rng=rng) for e in ego])
    hist = run_filter(est.ekf, est.initial_state(z[0]), np.full(cfg.steps, cfg.dt_s), z, sensor)
    err, sd = hist.x[10:, :, 3] - ego[10:, :, 3], np.sqrt(hist.P[10:, :, 3, 3])
    print(f"  study: ego EKF yaw-rate error RMS {np.sqrt(np.mean(err**2)):.4f} rad/s against its sigma "
          f"{np.mean(sd):.4f}")


def part_study(trajectories: int, workers: int) -> None:
    print("study (default configuration): av mean error / RMSE (m), C (exact) vs the joint global EKF")
    base = load_config(trajectories=trajectories)
    base = replace(base, models=("C",), variants=("exact",), imm=replace(base.imm, enabled=False))
    cases = {"study proprioception": base.sensors,
             "yaw rate sigma x10, no lateral acceleration": replace(base.sensors, yaw_rate_std_radps=0.1,
                                                                    lateral_acceleration_std_mps2=0.0),
             "no yaw rate, no lateral acceleration": replace(base.sensors, yaw_rate_std_radps=0.0,
                                                             lateral_acceleration_std_mps2=0.0)}
    for label, sensors in cases.items():
        s = run_study(replace(base, sensors=sensors), workers=workers, global_baseline=True).summary()
        c, g = s["models"]["C"], s["global_baseline"]
        print(f"  {label:<46} C {c['av_mean_error_m']:.3f}/{c['rmse_m']:.3f}  global "
              f"{g['av_mean_error_m']:.3f}/{g['rmse_m']:.3f}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--trajectories", type=int, default=50)
    p.add_argument("--part", choices=("av2", "ego", "study", "all"), default="all")
    args = p.parse_args()
    recs = {name: load(path) for name, path in LOGS.items()} if args.part in ("av2", "ego", "all") else {}
    if args.part in ("ego", "all"):
        part_ego(recs)
        part_study_ego(args.trajectories)
    if args.part in ("av2", "all"):
        part_av2(recs)
    if args.part in ("study", "all"):
        part_study(args.trajectories, args.workers)


if __name__ == "__main__":
    main()
