"""`egotrack observability`: the observability analysis along the study's trajectories.

Three parts (sec_numerical_observability_analysis and the paper's outlook):

1. det G (local form, W = I, at the filter's estimates), the smallest singular value and the
   fraction of poorly observable steps for every model, along the configured study;
2. a *stopping* scenario (realistic motion, a followed car that brakes to a standstill, waits
   4 s and pulls away): model C's error and det G around the standstill, where C loses
   observability (v = a = 0: psi_rel and psi_dot unobservable, docs/observability.md);
3. the global-frame baseline (eq_target_dyn_global): the target's position covariance when it is
   estimated jointly with a dead-reckoned ego, against the relative models' on the same data.
"""

from __future__ import annotations

from concurrent.futures import Executor
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..simulation.scenarios import STOP_BRAKE_S, STOP_PULL_AWAY_S, STOP_STANDSTILL_S
from .config import StudyConfig, top_variant
from .executors import task_pool
from .outputs import json_text, write_atomically
from .study import POOR_CONDITION, StudyResult, run_study


def stopping_config(cfg: StudyConfig) -> StudyConfig:
    """The study's configuration with only stopping targets in realistic motion."""
    return cfg.replace(scenario=cfg.scenario.replace(kind="realistic", targets=("stopping",)))


def _table_rows(res: StudyResult, variant: str) -> list[dict]:
    rows = []
    for m in res.config.models:
        key = f"{variant}/{m}"
        det, cond = res.gramian_det[key], res.condition[key]
        rows.append({"model": m, "gramian_det_min": float(det.min()), "gramian_det_max": float(det.max()),
                     "gramian_det_median": float(np.median(det)),
                     "poorly_observable_fraction": float(np.mean(cond > POOR_CONDITION)),
                     "min_singular_value": float(res.min_singular[key].min()),
                     "gramian_det_true_min": float(res.gramian_det_true[key].min()),
                     "gramian_det_true_max": float(res.gramian_det_true[key].max()),
                     "estimate_vs_true_det_ratio_median": float(np.median(det / np.maximum(
                         res.gramian_det_true[key], 1e-300))),
                     "condition_median": float(np.median(cond)),
                     "final_position_variance_m2": float(np.median(res.position_var[key][:, -1]))})
    return rows


def _window_mean(values: np.ndarray, steps: np.ndarray, reduce=np.mean) -> float | None:
    """*reduce* over the steps selected by *steps*; None (null in JSON) when no step is selected."""
    return float(reduce(values[:, steps])) if np.any(steps) else None


def _stop_window(res: StudyResult, dt: float) -> dict:
    """Model C's error and det around the standstill of the stopping profile: before braking (from
    1 s on, after the start-up), at standstill, and from 2 s to 6 s after pulling away. A window
    the configured duration does not reach is null, and ``windows_s`` says which span it needs."""
    t = np.arange(res.config.steps) * dt
    out = {}
    spans = {"before": (1.0, STOP_BRAKE_S), "standstill": (STOP_STANDSTILL_S, STOP_PULL_AWAY_S),
             "after": (STOP_PULL_AWAY_S + 2.0, STOP_PULL_AWAY_S + 6.0)}
    sel = {w: (t >= lo) & (t < hi) for w, (lo, hi) in spans.items()}
    for key, d in res.delta.items():
        if not key.endswith("/C"):
            continue
        out[key] = {"error_before_m": _window_mean(d, sel["before"]),
                    "error_standstill_m": _window_mean(d, sel["standstill"]),
                    "error_after_m": _window_mean(d, sel["after"]),
                    "gramian_det_standstill_median": _window_mean(res.gramian_det[key], sel["standstill"], np.median),
                    "gramian_det_moving_median": _window_mean(res.gramian_det[key], sel["before"], np.median),
                    "windows_s": {w: list(span) for w, span in spans.items()},
                    "windows_not_reached": [w for w in spans if not np.any(sel[w])]}
    return out


def _relative_model(models: tuple[str, ...]) -> str:
    """The relative model compared with the global baseline: C (the paper's best) if it is run."""
    return "C" if "C" in models else models[-1]


def run_observability(cfg: StudyConfig, *, executor: Executor | None = None, workers: int = 1,
                      progress=None) -> dict:
    """Run the three parts; returns a JSON-ready dict and keeps the two StudyResults.

    The stopping part reports model C only (the model that loses observability at standstill),
    so it is empty without C; the global baseline is compared with C, or with the last
    configured model without C (``global_vs_relative["relative_model"]`` says which)."""
    with task_pool(executor, workers) as pool:  # the workers keep their kernels for the second study
        main = run_study(cfg, executor=pool, progress=progress, global_baseline=True)
        stop = run_study(stopping_config(cfg), executor=pool, global_baseline=True)
    variant = top_variant(cfg.variants)
    model = _relative_model(cfg.models)
    g, r = main.position_var["global"], main.position_var[f"{variant}/{model}"]
    return {"variant": variant, "study": _table_rows(main, variant), "stopping": _stop_window(stop, cfg.dt_s),
            "global_vs_relative": {
                "relative_model": model,
                "global_final_median_m2": float(np.median(g[:, -1])),
                f"relative_{model}_final_median_m2": float(np.median(r[:, -1])),
                "global_growth_factor_second_half": float(np.median(g[:, -1] / g[:, g.shape[1] // 2]))},
            "_results": (main, stop)}


def table(summary: dict) -> str:
    lines = [f"observability along the study (variant {summary['variant']}, local form, W = I, at the estimates)",
             f"{'model':<6}{'det min':>11}{'det median':>12}{'det max':>11}{'min s.v.':>11}{'poorly obs.':>13}"
             f"{'median cond':>13}{'det at truth: min':>19}{'max':>10}{'est/true':>10}"]
    for row in summary["study"]:
        lines.append(f"{row['model']:<6}{row['gramian_det_min']:>11.2e}{row['gramian_det_median']:>12.2e}"
                     f"{row['gramian_det_max']:>11.2e}{row['min_singular_value']:>11.2e}"
                     f"{row['poorly_observable_fraction']:>13.1%}{row['condition_median']:>13.2e}"
                     f"{row['gramian_det_true_min']:>19.2e}{row['gramian_det_true_max']:>10.2e}"
                     f"{row['estimate_vs_true_det_ratio_median']:>10.3f}")
    lines.append(f"(poorly observable: condition number of O above {POOR_CONDITION:.0e})")
    lines.append("stopping target, model C: mean error before / at standstill / after, det moving -> standstill")
    def f(x: float | None, spec: str) -> str:
        return "—" if x is None else format(x, spec)

    for key, s in summary["stopping"].items():
        lines.append(f"  {key}: {f(s['error_before_m'], '.2f')} / {f(s['error_standstill_m'], '.2f')} / "
                     f"{f(s['error_after_m'], '.2f')} m, det {f(s['gramian_det_moving_median'], '.2e')} -> "
                     f"{f(s['gramian_det_standstill_median'], '.2e')}"
                     + (f" (not reached: {', '.join(s['windows_not_reached'])})" if s["windows_not_reached"] else ""))
    if not summary["stopping"]:
        lines.append("  (model C is not configured)")
    gv = summary["global_vs_relative"]
    m = gv["relative_model"]
    lines.append(f"position variance after {summary['_results'][0].config.duration_s:g} s (median): global frame "
                 f"{gv['global_final_median_m2']:.3g} m^2 (x{gv['global_growth_factor_second_half']:.1f} over the "
                 f"second half), relative {m} {gv[f'relative_{m}_final_median_m2']:.3g} m^2")
    return "\n".join(lines)


#: The files ``egotrack observability`` writes (its output family, docs/reliability.md).
FILES = ("observability.png", "observability.json")


def write(summary: dict, out: str | Path) -> list[Path]:
    """observability.png and observability.json into *out*, published as one set (family
    ``observability``; NaN and infinities as null, listed under ``non_finite``)."""
    main, stop = summary["_results"]
    v = summary["variant"]
    t = np.arange(main.config.steps) * main.config.dt_s

    def write_files(tmp: Path) -> list[str]:
        fig = Figure(figsize=(12, 4.5))
        axes = fig.subplots(1, 2)
        s = t >= 0.5  # skip the initialisation, where every unmeasured entry is zero (v = 0: det = 0)
        for m in main.config.models:
            det = stop.gramian_det[f"{v}/{m}"]
            axes[0].semilogy(t[s], np.median(det, axis=0)[s], label=f"{m} det G (median)")
        if f"{v}/C" in stop.delta:
            ax2 = axes[0].twinx()
            ax2.plot(t[s], np.median(stop.delta[f"{v}/C"], axis=0)[s], "k:", lw=0.8, label="C error (median)")
            ax2.set_ylabel("Δ [m]")
        axes[0].axvspan(STOP_STANDSTILL_S, STOP_PULL_AWAY_S, color="grey", alpha=0.15, label="target at standstill")
        axes[0].set(title="stopping target: det G and C's error", xlabel="t [s]", ylabel="det G")
        axes[0].legend(fontsize=7, loc="lower left")
        for key, label in (("global", "global frame (joint with ego)"), (f"{v}/C", "relative C"),
                           (f"{v}/B", "relative B"), (f"{v}/A", "relative A")):
            if key in main.position_var:
                axes[1].semilogy(t, np.median(main.position_var[key], axis=0), label=label)
        axes[1].set(title="target position variance P_xx + P_yy (median)", xlabel="t [s]", ylabel="[m²]")
        axes[1].legend(fontsize=7)
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(tmp / "observability.png", dpi=110)
        data = {k: val for k, val in summary.items() if not k.startswith("_")}
        (tmp / "observability.json").write_text(json_text(data), encoding="utf-8")
        return ["observability.png", "observability.json"]

    return write_atomically(out, write_files, "observability")
