"""The study's figures (``egotrack reproduce``): example trajectories, the error over time and the
distribution of the per-trajectory maximum error.

Each figure is drawn by its own function from the arrays it shows, so that :func:`drawing` can draw
them side by side in worker processes (the main process then never imports matplotlib); the PNG
files are the same either way.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from .executors import process_pool
from .study import StudyResult

DPI = 110


#: Margins in inches (left, right, bottom, top) and the gap between panels: fixed, instead of
#: ``tight_layout``, which measures every tick label's text and took a third of the figures' time
#: (0.15 s of 0.5 s for the error over time, measured).
MARGINS_IN = (0.75, 0.15, 0.55, 0.4)
PANEL_GAP_IN = 0.8


def _figure(figsize: tuple[float, float], panels: int = 1):
    """A figure of *figsize* inches laid out for a row of *panels* titled, labelled axes: the
    margins :data:`MARGINS_IN` and gaps of :data:`PANEL_GAP_IN` between the panels."""
    from matplotlib.figure import Figure  # imported where a figure is drawn: a parallel draw's main process never does

    fig = Figure(figsize=figsize)
    (left, right, bottom, top), (w, h) = MARGINS_IN, figsize
    panel = (w - left - right - (panels - 1) * PANEL_GAP_IN) / panels
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=PANEL_GAP_IN / panel)
    return fig


def _trajectories(ex: dict, folder: Path) -> str:
    n_show = min(3, ex["ego"].shape[1])
    fig = _figure((12, 5), panels=2)
    axes = fig.subplots(1, 2)
    for j in range(n_show):
        (line,) = axes[0].plot(ex["ego"][:, j, 0], ex["ego"][:, j, 1], "-", lw=1.5, label=f"ego {j}")
        axes[0].plot(ex["target"][:, j, 0], ex["target"][:, j, 1], "--", color=line.get_color(), lw=1.2,
                     label=f"target {j} ({ex['kinds'][j]})")
        axes[1].plot(ex["relative"][:, j, 0], ex["relative"][:, j, 1], "-", color=line.get_color(), lw=1.5,
                     label=f"true {j}")
        for key, style in (("exact/C", ":"), ("exact/A", "-.")):
            if key in ex.get("estimates", {}):
                est = ex["estimates"][key][:, j]
                axes[1].plot(est[:, 0], est[:, 1], style, color=line.get_color(), lw=0.8,
                             label=f"{key} {j}" if j == 0 else None)
    axes[0].set(title="global frame (reference trajectories)", xlabel="x [m]", ylabel="y [m]", aspect="equal")
    axes[1].set(title="ego frame: true and estimated relative position", xlabel="x_rel [m]", ylabel="y_rel [m]")
    for ax in axes:
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.savefig(folder / "trajectories.png", dpi=DPI)
    return "trajectories.png"


def _error_over_time(t: np.ndarray, delta: dict[str, np.ndarray], variants: tuple[str, ...],
                     models: tuple[str, ...], folder: Path) -> str:
    fig = _figure((6 * len(variants), 4.5), panels=len(variants))
    axes = fig.subplots(1, len(variants), sharey=True, squeeze=False)
    for ax, v in zip(axes[0], variants, strict=True):
        for m in models:
            lo, med, hi = np.percentile(delta[f"{v}/{m}"], [10, 50, 90], axis=0)
            (line,) = ax.plot(t, med, lw=1.3, label=f"{m} median")
            ax.fill_between(t, lo, hi, color=line.get_color(), alpha=0.2, label=f"{m} 10-90%")
        ax.set(title=f"Δ over time, variant {v}", xlabel="t [s]", ylabel="Δ [m]", yscale="log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(folder / "error_over_time.png", dpi=DPI)
    return "error_over_time.png"


def _max_error_distribution(maxima: dict[str, np.ndarray], folder: Path) -> str:
    fig = _figure((7, 4.5))
    ax = fig.subplots()
    ax.boxplot(list(maxima.values()), tick_labels=list(maxima))
    ax.set(title="per-trajectory maximum error max_k Δ_jk", ylabel="[m]")
    ax.grid(alpha=0.3)
    fig.savefig(folder / "max_error_distribution.png", dpi=DPI)
    return "max_error_distribution.png"


def _drawings(result: StudyResult) -> list[tuple]:
    """(function, arguments...) of each figure, with only the arrays it shows."""
    cfg = result.config
    keys = [f"{v}/{m}" for v in cfg.variants for m in cfg.models]
    examples = [(_trajectories, result.examples)] if result.examples else []
    return [*examples,
            (_error_over_time, np.arange(cfg.steps) * cfg.dt_s, {k: result.delta[k] for k in keys}, cfg.variants,
             cfg.models),
            (_max_error_distribution, {k: result.delta[k].max(axis=1) for k in keys})]


@contextlib.contextmanager
def drawing(result: StudyResult, folder: Path, workers: int = 1) -> Iterator[Callable[[], list[str]]]:
    """Start drawing the study's figures into *folder*, in up to *workers* processes at once, and
    yield a function that waits for them and returns the files' names (in the report's order):
    the caller writes its other files meanwhile. With one worker they are drawn here, when asked.

    Parameters
    ----------
    result : StudyResult
    folder : Path
        Where the PNG files go.
    workers : int
        Processes to draw in (1: here, one after the other).

    Yields
    ------
    callable
        ``() -> list of str``.
    """
    jobs = [(*job, folder) for job in _drawings(result)]
    if workers <= 1 or len(jobs) < 2:
        yield lambda: [fn(*args) for fn, *args in jobs]
        return
    with process_pool(min(workers, len(jobs))) as pool:
        futures = [pool.submit(*job) for job in jobs]
        yield lambda: [f.result() for f in futures]


def draw(result: StudyResult, folder: Path, workers: int = 1) -> list[str]:
    """Draw the study's figures into *folder* (:func:`drawing`) and return the files' names."""
    with drawing(result, folder, workers) as names:
        return names()
