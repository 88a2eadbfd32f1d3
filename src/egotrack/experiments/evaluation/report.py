"""Outputs of ``egotrack evaluate``: figures, report.md and results.json, published as a set."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..config import top_variant
from ..outputs import json_text, write_atomically
from .result import EvaluationResult


def _figures(res: EvaluationResult, folder: Path) -> list[str]:
    names = []
    top = top_variant(res.config.variants)
    # tracks in the ego frame: the longest few
    lengths = res.mask.sum(axis=0)
    show = np.argsort(-lengths, kind="stable")[:4]
    fig = Figure(figsize=(7, 5.5))
    ax = fig.subplots()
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
    names.append("tracks_ego_frame.png")
    # errors (or NIS) over the track's own time
    fig = Figure(figsize=(8, 4))
    ax = fig.subplots()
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


#: The files ``egotrack evaluate`` may write (its output family, docs/reliability.md).
FILES = ("tracks_ego_frame.png", "errors_over_time.png", "report.md", "timings.json", "results.json")


def write_evaluation(res: EvaluationResult, out: str | Path, *, figures: bool = True) -> list[Path]:
    """results.json, report.md, timings.json and figures into *out*, published as one set (family
    ``evaluate``, results.json last; the run time in timings.json, so that results.json depends
    only on the recording and the configuration)."""
    def write(tmp: Path) -> list[str]:
        names = _figures(res, tmp) if figures else []
        (tmp / "report.md").write_text(_report(res, names), encoding="utf-8")
        (tmp / "timings.json").write_text(json_text({"seconds": res.seconds}), encoding="utf-8")
        (tmp / "results.json").write_text(json_text(res.summary()), encoding="utf-8")
        return [*names, "report.md", "timings.json", "results.json"]

    return write_atomically(out, write, "evaluate")
