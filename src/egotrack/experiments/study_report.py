"""Study outputs: the printed Table I, results.json, per-trajectory CSV, figures, report.md.

:func:`write_outputs` writes everything into a fresh temporary folder inside the output folder
and publishes it as one set (:mod:`egotrack.experiments.outputs`: moved into place only when all
files exist, the old set restored on failure, ``reproduce-manifest.json`` last): an interrupted or
failed run never leaves a partial set that looks like a result.
"""

from __future__ import annotations

import contextlib
import csv
from pathlib import Path

import numpy as np

from .outputs import json_text, write_atomically
from .setup import BOUND_MODEL
from .study import PAPER_GRAMIAN, PAPER_TABLE, StudyResult
from .study_figures import drawing


def _fmt(x: float | list | None, spec: str = ".2f") -> str:
    if isinstance(x, list):  # an interval
        return "[" + ", ".join(format(v, spec) for v in x) + "]"
    return "—" if x is None else format(x, spec)


def table(result: StudyResult) -> str:
    """Table I side by side: paper | egotrack-paper | egotrack-exact (as far as configured)."""
    summary = result.summary()
    s = summary["variants"]
    cols = [v for v in ("paper", "exact") if v in s]
    head = f"{'model':<6}{'metric':<24}{'paper':>10}" + "".join(f"{'egotrack-' + v:>17}" for v in cols)
    lines = [head, "-" * len(head)]
    for m in result.config.models:
        rows = [("av_j max_k Δ [m]", "av_max_error_m", PAPER_TABLE[m][0], ".2f"),
                ("av_j av_k Δ [m]", "av_mean_error_m", PAPER_TABLE[m][1], ".2f"),
                ("RMSE [m]", "rmse_m", None, ".2f"), ("ANEES", "anees", None, ".1f"), ("ANIS", "anis", None, ".2f")]
        if any("gramian_det_min" in s[v][m] for v in cols):
            lo, hi = PAPER_GRAMIAN[m]
            rows.append(("|G| min", "gramian_det_min", lo, ".2e"))
            rows.append(("|G| max", "gramian_det_max", hi, ".2e"))
            rows.append(("poorly observable", "poorly_observable_fraction", None, ".1%"))
        rows += [("ANEES 95% interval", "anees_95_interval", None, ".2f"),
                 ("bound RMSE [m]", "pcrb_rmse_m", None, ".2f"), ("RMSE / bound", "efficiency", None, ".2f"),
                 ("RTS smoother RMSE [m]", "smoother_rmse_m", None, ".2f"),
                 ("RTS RMSE / bound", "smoother_efficiency", None, ".2f"), ("RTS ANEES", "smoother_anees", None, ".1f")]
        for i, (label, key, paper, spec) in enumerate(rows):
            lines.append(f"{m if i == 0 else '':<6}{label:<24}{_fmt(paper, spec):>10}"
                         + "".join(f"{_fmt(s[v][m].get(key), spec):>17}" for v in cols))
    n = result.config
    lines.append(f"({n.trajectories} trajectories x {n.steps} steps, seed {n.seed}, scenario {n.scenario.kind}, "
                 f"jerk noise {result.jerk_noise:.0f} m^2/s^6; paper: ~325)")
    if result.bound:
        its = n.filters.smoother_iterations
        lines.append(f"(bounds: model {BOUND_MODEL} exact with the scenario's noise and heading perturbation, "
                     f"linearised along the truth, the PCRB for a linear-Gaussian model and not a guaranteed "
                     f"lower bound here: RMSE {summary['pcrb_rmse_m']:.3f} m, smoother bound "
                     f"{summary['smoother_bound_rmse_m']:.3f} m; filters' heading perturbation "
                     f"{'modelled' if n.filters.matched_perturbation else 'not modelled (paper)'}; RTS smoother "
                     f"{f'iterated {its}x' if its else 'plain'}; ANEES interval: "
                     f"per-step J n degrees of freedom, J = {n.trajectories}; docs/bounds.md)")
    if "imm" in summary:
        lines += _imm_lines(summary["imm"], n)
    return "\n".join(lines)


def _imm_lines(imm: dict, cfg) -> list[str]:
    """The IMM's rows under Table I (docs/imm.md)."""
    modes = imm["modes"]
    mu = ", ".join(f"{label} {p:.2f}" for label, p in zip(modes, imm["mode_probability_mean"], strict=True))
    sm = imm["smoother"]
    kinds = ", ".join(f"{k} {r['rmse_m']:.3f} | {r['best_single_rmse_m']:.3f} ({r['best_single_model']})"
                      for k, r in imm["by_kind"].items())
    return [f"IMM of {' + '.join(modes)} ({cfg.imm.variant}; estimate in {modes[imm['output_mode']]}'s state): "
            f"av max Δ {imm['av_max_error_m']:.2f} m, av mean Δ {imm['av_mean_error_m']:.2f} m, RMSE "
            f"{imm['rmse_m']:.2f} m, ANEES {imm['anees']:.1f} {_fmt(imm['anees_95_interval'])}, ANIS "
            f"{imm['anis']:.2f}",
            f"    mean mode probabilities {mu}; IMM smoother RMSE {sm['rmse_m']:.2f} m, ANEES {sm['anees']:.1f}",
            f"    RMSE [m] per target kind, IMM | best single model: {kinds}"]


def _csv(result: StudyResult, path: Path) -> None:
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["trajectory", "target_kind", "variant", "model", "max_error_m", "mean_error_m", "rmse_m",
                    "mean_nees", "mean_nis"])
        for key, d in result.delta.items():
            v, m = key.split("/")
            for j in range(d.shape[0]):
                w.writerow([j, result.kinds[j], v, m, f"{d[j].max():.6f}", f"{d[j].mean():.6f}",
                            f"{np.sqrt(np.mean(d[j] ** 2)):.6f}", f"{result.nees[key][j].mean():.6f}",
                            f"{np.nanmean(result.nis[key][j]):.6f}"])
        if result.imm:
            d = result.imm["delta"]
            for j in range(d.shape[0]):
                w.writerow([j, result.kinds[j], result.config.imm.variant, "IMM", f"{d[j].max():.6f}",
                            f"{d[j].mean():.6f}", f"{np.sqrt(np.mean(d[j] ** 2)):.6f}",
                            f"{result.imm['nees'][j].mean():.6f}", f"{np.nanmean(result.imm['nis'][j]):.6f}"])


def _report(result: StudyResult, figures: list[str]) -> str:
    cfg = result.config
    lines = [
        "# egotrack reproduce: the paper's numerical study",
        "",
        f"{cfg.trajectories} trajectories of {cfg.duration_s:g} s at Δt = {cfg.dt_s * 1000:g} ms, seed {cfg.seed}, "
        f"scenario `{cfg.scenario.kind}`, targets {', '.join(cfg.scenario.targets)}; run time {result.seconds:.1f} s.",
        "",
        "```",
        table(result),
        "```",
        "",
        "The paper's columns are Table I (tab_estimation_errors). The `paper` variant uses the paper's closed",
        "forms (frame turning at the initial yaw rate, first order in ψ̈ noise), the `exact` variant the true",
        "discrete-time counterpart. See docs/study.md for every choice the paper leaves open.",
        "",
    ]
    captions = {"trajectories.png": "Example reference trajectories in the global frame, and in the ego frame "
                                    "with estimates.",
                "error_over_time.png": "Δ_jk over time: median and 10–90 % band over trajectories.",
                "max_error_distribution.png": "Distribution of the per-trajectory maximum error."}
    for f in figures:
        lines += [f"![{captions.get(f, f)}]({f})", "", captions.get(f, ""), ""]
    return "\n".join(lines)


#: The files ``egotrack reproduce`` may write (its output family, docs/reliability.md).
FILES = ("trajectories.png", "error_over_time.png", "max_error_distribution.png", "errors.csv", "report.md",
         "timings.json", "results.json")


def write_outputs(result: StudyResult, out: str | Path, *, figures: bool = True, workers: int = 1) -> list[Path]:
    """Write results.json, errors.csv, figures, report.md and timings.json into *out*, published as
    one set (:func:`egotrack.experiments.outputs.write_atomically`, family ``reproduce``).

    results.json holds only what the configuration and seed determine, so two runs with the same
    configuration write it byte for byte the same; the wall-clock run time goes to timings.json.
    With ``workers > 1`` the figures are drawn side by side in that many processes
    (:func:`~.study_figures.drawing`)."""

    def write(tmp: Path) -> list[str]:
        # the figures are drawn (in worker processes) while the other files are written
        with drawing(result, tmp, workers) if figures else contextlib.nullcontext(list) as figure_names:
            _csv(result, tmp / "errors.csv")
            (tmp / "timings.json").write_text(json_text({"seconds": result.seconds}), encoding="utf-8")
            (tmp / "results.json").write_text(json_text(result.summary()), encoding="utf-8")
            names = figure_names()
        (tmp / "report.md").write_text(_report(result, names), encoding="utf-8")
        return [*names, "errors.csv", "report.md", "timings.json", "results.json"]

    return write_atomically(out, write, "reproduce")
