"""The sensitivity table of docs/study.md: the default study with one choice changed at a time.

    python studies/sensitivity.py [--workers 2] [--trajectories 50]

Each row changes one setting the paper leaves open (or one of its own) and prints
av_j(max_k Delta) / av_j(av_k Delta) in m for A, B, C in both variants, and the jerk noise used.
"""

import argparse
from dataclasses import replace

from egotrack.experiments.config import load_config
from egotrack.experiments.study import run_study


def rows(base):
    sc, se, fi = base.scenario, base.sensors, base.filters
    yield "default", base
    for s in (0.5, 2.0):
        yield f"position noise {s} m", replace(base, sensors=replace(se, position_std_m=(s, s)))
    for h in (0.0, 0.002, 0.005):
        yield f"heading perturbation {h} rad", replace(base, scenario=replace(sc, heading_perturbation_std_rad=h))
    for t in ("followed", "oncoming", "crossing"):
        yield f"targets: {t} only", replace(base, scenario=replace(sc, targets=(t,)))
    yield "scenario realistic", replace(base, scenario=replace(sc, kind="realistic"))
    yield "initialisation two-point", replace(base, filters=replace(fi, initialization="two_point"))
    yield "jerk noise fixed 325", replace(base, filters=replace(fi, jerk_noise=325.0))
    yield "proprioception: yaw rate + speed only", replace(
        base, sensors=replace(se, longitudinal_acceleration_std_mps2=0.0, lateral_acceleration_std_mps2=0.0))
    yield "filters: ego psi_ddot noise 0", replace(base, filters=replace(fi, ego_noise=(0.0, fi.ego_noise[1])))
    yield "filters: second-order noise terms", replace(base, filters=replace(fi, second_order_noise=True))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--trajectories", type=int, default=50)
    args = p.parse_args()
    base = load_config(trajectories=args.trajectories)
    print("| change | jerk q | " + " | ".join(f"{v} {m}" for v in base.variants for m in base.models) + " |")
    print("|---|---|" + "---|" * (len(base.variants) * len(base.models)))
    for label, cfg in rows(base):
        r = run_study(cfg, workers=args.workers)
        s = r.summary()["variants"]
        cells = [f"{s[v][m]['av_max_error_m']:.2f} / {s[v][m]['av_mean_error_m']:.2f}"
                 for v in base.variants for m in base.models]
        print(f"| {label} | {r.jerk_noise:.0f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
