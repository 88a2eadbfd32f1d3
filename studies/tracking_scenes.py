"""The measured table of docs/tracking.md: egotrack's trackers against Stone Soup on every NGSIM and AV2 scene.

    python studies/tracking_scenes.py [--seeds 1] [--json OUT]

Per recording (CommonRoad/NGSIM: the 3 longest vehicles as ego in turn; AV2: the car) and seed,
``run_tracking`` with the default settings (P_D 0.9, 5 clutter detections per scan, σ 0.5 m, a
120° / 80 m field of view, model C) and ``compare_stonesoup``; prints GOSPA overall and over the
ego's turning scans, the parts, identity switches and time per scan of every tracker, and the
ratios the issue asks for: egotrack-gnn's turning GOSPA against the naive ego-frame tracker's, and
Stone Soup's time per scan against egotrack-gnn's (both measured in the same run).
"""

import argparse
import json
import sys

from egotrack.experiments.config import TrackingConfig
from egotrack.experiments.tracking import run_tracking
from egotrack.recordings import load

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tests"))
from shared_data import AV2_LOGS, NGSIM_DIR

RECORDINGS = [NGSIM_DIR / f"{n}.xml" for n in ("USA_Lanker-1_1_T-1", "USA_Peach-4_8_T-1", "USA_US101-3_3_T-1",
                                               "USA_US101-4_1_T-1")] + \
             [AV2_LOGS / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede", AV2_LOGS / "3b3570b4-7b0b-3268-a571-b0889dbf40b6"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--json")
    args = p.parse_args()
    rows = []
    for path in RECORDINGS:
        rec = load(path)
        for seed in range(args.seeds):
            s = run_tracking(TrackingConfig(seed=seed, compare_stonesoup=True), rec).summary()
            rows.append({"recording": rec.name, "seed": seed, "scans": s["scene"]["scans"],
                         "turning_scans": s["scene"]["turning_scans"], "trackers": s["trackers"]})
            t = s["trackers"]
            g, naive, ssm = t["egotrack-gnn"], t["stonesoup-naive-cv"], t["stonesoup-egotrack-model"]
            sc = s["scene"]
            print(f"{rec.name[:24]:<24} seed {seed}: {sc['scans']} scans ({sc['turning_scans']} turning)")
            for name, r in t.items():
                print(f"  {name:<26} GOSPA {r['gospa_mean']:.3f} turning {r['gospa_turning_mean'] or float('nan'):.3f} "
                      f"loc {r['gospa_localisation']:.3f} missed {r['gospa_missed']:.3f} false {r['gospa_false']:.3f} "
                      f"IDSW {r['id_switches']:>3} {r['time_per_scan_ms']:8.3f} ms/scan")
            turn = (g["gospa_turning_mean"] / naive["gospa_turning_mean"]) if naive["gospa_turning_mean"] else None
            print(f"  turning GOSPA gnn / naive CV: {turn if turn is None else round(turn, 3)}; time per scan: "
                  f"naive CV {naive['time_per_scan_ms'] / g['time_per_scan_ms']:.1f}x, "
                  f"Stone Soup + egotrack model {ssm['time_per_scan_ms'] / g['time_per_scan_ms']:.1f}x egotrack-gnn")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=2)


if __name__ == "__main__":
    main()
