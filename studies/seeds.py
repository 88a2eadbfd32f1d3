"""The full ordering check of docs/study.md: the default study for seeds 0..9.

    python studies/seeds.py [--seeds 10] [--workers 2]

Prints, per seed and variant, av_j(max_k Delta) / av_j(av_k Delta) for A, B, C and whether
the paper's ordering C < B < A holds on both metrics; then the count of seeds where it holds.
"""

import argparse
from dataclasses import replace

from egotrack.experiments.config import load_config
from egotrack.experiments.study import run_study


def ordered(d: dict, key: str) -> bool:
    return d["C"][key] < d["B"][key] < d["A"][key]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--config")
    args = p.parse_args()
    base = load_config(args.config)
    hold = dict.fromkeys(base.variants, 0)
    for seed in range(args.seeds):
        s = run_study(replace(base, seed=seed), workers=args.workers).summary()["variants"]
        cells = []
        for v, d in s.items():
            ok = ordered(d, "av_max_error_m") and ordered(d, "av_mean_error_m")
            hold[v] += ok
            cells.append(f"{v}: " + " ".join(f"{m} {d[m]['av_max_error_m']:.2f}/{d[m]['av_mean_error_m']:.2f}"
                                             for m in "ABC") + f" C<B<A {ok}")
        print(f"seed {seed}: " + " | ".join(cells), flush=True)
    print("ordering C < B < A on both metrics: " + ", ".join(f"{v} {n}/{args.seeds}" for v, n in hold.items()))


if __name__ == "__main__":
    main()
