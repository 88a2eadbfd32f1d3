"""Parameter sweeps: the study over a grid of configuration values × seeds (``egotrack sweep``).

A grid maps dotted configuration names (``sensors.position_std_m``, ``trajectories``, ...) to
lists of values; the sweep runs :func:`egotrack.study.run_study` for every grid point (the
cartesian product) and every seed ``0 .. seeds-1`` and reduces each (point, model, variant) to
mean, std, min and max over seeds of the Table I metrics. Every grid point is validated with
:func:`egotrack.config.parse_config` before anything runs.

Parallelism is across (grid point, seed) tasks through any ``concurrent.futures.Executor`` (a
process pool, or Dask: ``egotrack.sim.executors``); each task is one ``run_study`` with one
worker, a pure function of its arguments, so the table is the same for any executor and any
number of workers, and a task re-run after a lost worker cannot be counted twice (results are
stored by (point, seed) and each key must arrive exactly once).
"""

from __future__ import annotations

import csv
import itertools
import json
import re
import time
import tomllib
from concurrent.futures import Executor
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ..errors import EgotrackError
from .config import ConfigError, StudyConfig, parse_config
from .executors import Progress, map_tasks, task_pool

#: The metrics reduced over seeds, in table order.
METRICS = ("av_max_error_m", "av_mean_error_m", "rmse_m", "anees")
#: The reductions over seeds (std: sample standard deviation, ddof = 1; 0 for one seed).
STATS = ("mean", "std", "min", "max")
#: The files ``egotrack sweep`` may write (its output family, docs/reliability.md).
FILES = ("sweep_*.png", "sweep.csv", "sweep.parquet", "sweep_timings.json", "sweep.json")


class SweepError(ConfigError):
    """A --param name or value is invalid, or a grid point is not a valid configuration."""


# --- names and values ----------------------------------------------------------------------------

def sweepable_names() -> list[str]:
    """Every configuration field a sweep can vary (all but ``seed``, which ``seeds`` sets)."""
    names = []
    for f in fields(StudyConfig):
        if callable(f.default_factory) and is_dataclass(f.default_factory):
            names += [f"{f.name}.{g.name}" for g in fields(f.default_factory)]
        elif f.name != "seed":
            names.append(f.name)
    return names


def _get(cfg: StudyConfig, name: str) -> Any:
    obj: Any = cfg
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def check_name(name: str) -> str:
    """*name* if it is a sweepable dotted configuration name, else :class:`SweepError`."""
    if name == "seed":
        raise SweepError("--param seed: the seed is swept by --seeds K (seeds 0..K-1), not by --param")
    valid = sweepable_names()
    if name not in valid:
        raise SweepError(f"--param {name}: unknown configuration field; valid names: {', '.join(valid)}")
    return name


def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets and quotes."""
    parts, depth, quote, cur = [], 0, None, []
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    if quote or depth:
        raise SweepError(f"unbalanced {'quote' if quote else 'brackets'} in {text!r}")
    parts.append("".join(cur).strip())
    return parts


_BARE = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")


def parse_value(text: str) -> Any:
    """One value with TOML typing (``1`` int, ``0.5`` float, ``true`` bool, ``"x"`` string,
    ``[1, 2]`` list); a bare word such as ``estimate`` is a string, and so are bare words inside a
    list (``[followed,oncoming]``)."""
    text = text.strip()
    if not text:
        raise SweepError("empty value")
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    if text.startswith("[") and text.endswith("]"):
        inner = text[1:-1].strip()
        return [parse_value(p) for p in _split_top(inner)] if inner else []
    if _BARE.match(text):
        return text
    raise SweepError(f"cannot read {text!r} as a TOML value (number, true/false, string or [list])")


def _expand(value: Any, current: Any) -> Any:
    """Scalar shorthand: a number for a pair field means both entries, a string for a list-of-names
    field means a one-element list."""
    if isinstance(current, tuple) and not isinstance(value, list):
        if len(current) == 2 and all(isinstance(c, float) for c in current) and isinstance(value, int | float) \
                and not isinstance(value, bool):
            return [value, value]
        if all(isinstance(c, str) for c in current) and isinstance(value, str):
            return [value]
    return value


def parse_param(spec: str, base: StudyConfig | None = None) -> tuple[str, list[Any]]:
    """``NAME=V1,V2,...`` -> (name, values). Values are separated by commas outside brackets;
    ``;`` also separates values (``[0.5,0.5];[1,1]``). See :func:`parse_value` and the scalar
    shorthand of :func:`_expand`."""
    base = base if base is not None else StudyConfig()
    name, sep, rest = spec.partition("=")
    name = name.strip()
    if not sep or not name:
        raise SweepError(f"--param {spec!r}: expected NAME=V1,V2,... (e.g. sensors.position_std_m=0.5,1,2)")
    check_name(name)
    try:  # (the splitting inside too: an unbalanced bracket or quote had not named the --param)
        texts = [t for chunk in _split_top(rest) for t in chunk.split(";")] if ";" in rest else _split_top(rest)
        if not rest.strip() or any(not t.strip() for t in texts):
            raise SweepError("empty value in the list (expected NAME=V1,V2,...)")
        values = [_expand(parse_value(t), _get(base, name)) for t in texts]
    except SweepError as exc:
        raise SweepError(f"--param {name}: {exc}") from None
    return name, values


# --- the grid -------------------------------------------------------------------------------------

def _with(data: dict, name: str, value: Any) -> dict:
    if "." in name:
        sec, key = name.split(".", 1)
        data[sec] = dict(data[sec], **{key: value})
    else:
        data[name] = value
    return data


def grid_configs(base: StudyConfig, grid: dict[str, list]) -> tuple[list[dict[str, Any]], list[StudyConfig]]:
    """The grid points (name -> value, in the cartesian order of *grid*) and their validated
    configurations (seed still the base's). Every problem raises :class:`SweepError` here."""
    if not isinstance(grid, dict) or not grid:
        raise SweepError("a sweep needs at least one --param NAME=V1,V2,...")
    names = list(grid)
    for name in names:
        check_name(name)
        values = grid[name]
        if not isinstance(values, list | tuple) or not values:
            raise SweepError(f"--param {name}: expected a non-empty list of values, got {values!r}")
    base_data = base.to_dict()
    points, cfgs = [], []
    for combo in itertools.product(*(grid[n] for n in names)):
        data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base_data.items()}
        for n, v in zip(names, combo, strict=True):
            _with(data, n, _expand(v, _get(base, n)))
        try:
            cfg = parse_config(data)
        except ConfigError as exc:
            raise SweepError(f"grid point {dict(zip(names, combo, strict=True))}: {exc}") from None
        points.append({n: _get(cfg, n) for n in names})
        cfgs.append(cfg)
    for n in names:
        if len({repr(p[n]) for p in points}) != len(grid[n]):
            raise SweepError(f"--param {n}: repeated values {list(grid[n])!r}")
    return points, cfgs


# --- running ------------------------------------------------------------------------------------

def _sweep_task(point: int, seed: int, cfg: StudyConfig) -> tuple[int, int, dict[str, dict[str, float]], float]:
    """One study: (point, seed, {"variant/model": metrics}, jerk noise). Pure in its arguments."""
    from .study import run_study

    result = run_study(cfg, workers=1)
    metrics = {f"{v}/{m}": {k: result.metrics(v, m)[k] for k in METRICS} for v in cfg.variants for m in cfg.models}
    return point, seed, metrics, result.jerk_noise


def _display(value: Any) -> Any:
    if isinstance(value, tuple):
        if len(value) == 2 and all(isinstance(v, float) for v in value) and value[0] == value[1]:
            return value[0]
        return "[" + ", ".join(str(v) for v in value) + "]"
    return value


@dataclass
class SweepResult:
    """Per (grid point, seed) metrics of a sweep; :meth:`table` reduces them over seeds."""

    base: StudyConfig
    grid: dict[str, list]
    seeds: int
    points: list[dict[str, Any]]  # grid point -> {name: validated value}
    configs: list[StudyConfig]
    runs: dict[tuple[int, int], dict[str, dict[str, float]]]  # (point, seed) -> "variant/model" -> metrics
    jerk_noise: dict[tuple[int, int], float] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def names(self) -> list[str]:
        return list(self.grid)

    def columns(self) -> list[str]:
        return ["point", *self.names, "variant", "model", "seeds",
                *(f"{m}_{s}" for m in METRICS for s in STATS)]

    def display_values(self, name: str) -> list[Any]:
        """The column values of *name* per grid point: numbers where every value is a number (a
        pair with equal entries counts as that number), else strings."""
        vals = [_display(p[name]) for p in self.points]
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
            return vals
        return [v if isinstance(v, str) else json.dumps(v) for v in vals]

    def table(self) -> list[dict[str, Any]]:
        """One row per grid point × variant × model: mean, std (ddof 1), min, max over seeds."""
        shown = {n: self.display_values(n) for n in self.names}
        rows = []
        for i, cfg in enumerate(self.configs):
            for v in cfg.variants:
                for m in cfg.models:
                    row: dict[str, Any] = {"point": i, **{n: shown[n][i] for n in self.names}, "variant": v,
                                           "model": m, "seeds": self.seeds}
                    for metric in METRICS:
                        x = np.array([self.runs[(i, s)][f"{v}/{m}"][metric] for s in range(self.seeds)])
                        row[f"{metric}_mean"] = float(np.mean(x))
                        row[f"{metric}_std"] = float(np.std(x, ddof=1)) if len(x) > 1 else 0.0
                        row[f"{metric}_min"] = float(np.min(x))
                        row[f"{metric}_max"] = float(np.max(x))
                    rows.append(row)
        return rows

    def write_csv(self, path: str | Path) -> Path:
        rows, cols = self.table(), self.columns()
        with Path(path).open("w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            for r in rows:
                w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
        return Path(path)

    def write_parquet(self, path: str | Path) -> Path | None:
        """Write the table as Parquet; ``None`` (nothing written) when pyarrow is not installed."""
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            return None
        rows, cols = self.table(), self.columns()
        pq.write_table(pa.table({c: [r.get(c) for r in rows] for c in cols}), str(path))
        return Path(path)

    def grid_values(self, name: str) -> list[Any]:
        """The validated values of *name* in the grid's order (as the configurations hold them, so
        that ``1`` and ``1.0`` are one value)."""
        return list({repr(p[name]): p[name] for p in self.points}.values())

    def summary(self) -> dict[str, Any]:
        # the grid as validated: as given, `=1,2` and `=1.0,2.0` wrote different sweep.json (review)
        return {"grid": {n: [list(v) if isinstance(v, tuple) else v for v in self.grid_values(n)] for n in self.names},
                "seeds": list(range(self.seeds)), "points": len(self.points), "base_config": self.base.to_dict(),
                "metrics": list(METRICS), "stats": list(STATS), "std_ddof": 1}

    def figures(self, folder: str | Path, dpi: int = 80) -> list[Path]:
        """One PNG per swept parameter: error (mean ± std over seeds) against that parameter, one
        panel per model and metric, one line per variant × combination of the other parameters."""
        folder = Path(folder)
        rows = self.table()
        models = list(dict.fromkeys(r["model"] for r in rows))
        variants = list(dict.fromkeys(r["variant"] for r in rows))
        out = []
        for name in self.names:
            xs = list(dict.fromkeys(r[name] for r in rows))
            numeric = all(isinstance(x, int | float) for x in xs)
            pos = {x: (x if numeric else i) for i, x in enumerate(xs)}
            others = [n for n in self.names if n != name]
            fig = Figure(figsize=(3.6 * len(models), 5.6))
            axes = fig.subplots(2, len(models), squeeze=False, sharex=True)
            for col, model in enumerate(models):
                for ri, metric in enumerate(("av_max_error_m", "av_mean_error_m")):
                    ax = axes[ri][col]
                    for vi, variant in enumerate(variants):
                        sel = [r for r in rows if r["model"] == model and r["variant"] == variant]
                        groups = dict.fromkeys(tuple(r[n] for n in others) for r in sel)
                        for gi, g in enumerate(groups):
                            pts = sorted((pos[r[name]], r[f"{metric}_mean"], r[f"{metric}_std"]) for r in sel
                                         if tuple(r[n] for n in others) == g)
                            label = variant + "".join(f", {n.split('.')[-1]}={v}" for n, v in zip(others, g,
                                                                                                  strict=True))
                            ax.errorbar([p[0] for p in pts], [p[1] for p in pts], yerr=[p[2] for p in pts],
                                        marker="o", ms=3, lw=1, capsize=2, ls="-" if vi == 0 else "--",
                                        color=f"C{gi}", label=label)
                    ax.set_title(f"model {model}", fontsize=9)
                    if col == 0:
                        ax.set_ylabel(metric.removesuffix("_m") + " [m]", fontsize=8)
                    if ri == 1:
                        ax.set_xlabel(name, fontsize=8)
                    if not numeric:
                        ax.set_xticks(list(pos.values()), [str(x) for x in xs], fontsize=7)
                    ax.tick_params(labelsize=7)
                    ax.grid(alpha=0.3)
            axes[0][-1].legend(fontsize=6)
            fig.suptitle(f"sweep over {name}: mean ± std over {self.seeds} seeds", fontsize=10)
            fig.tight_layout()
            path = folder / f"sweep_{name.replace('.', '_')}.png"
            fig.savefig(path, dpi=dpi)
            out.append(path)
        return out

    def write(self, out: str | Path, *, figures: bool = True) -> list[Path]:
        """sweep.csv, sweep.parquet (with pyarrow), figures, sweep_timings.json and sweep.json into
        *out*, published as one set (family ``sweep``, sweep.json last; the run time in
        sweep_timings.json, so that sweep.json depends only on the grid, seeds and configuration)."""
        from .outputs import json_text, write_atomically

        def write_files(tmp: Path) -> list[str]:
            names = [p.name for p in self.figures(tmp)] if figures else []
            self.write_csv(tmp / "sweep.csv")
            if self.write_parquet(tmp / "sweep.parquet"):
                names.append("sweep.parquet")
            (tmp / "sweep_timings.json").write_text(json_text({"seconds": self.seconds}), encoding="utf-8")
            (tmp / "sweep.json").write_text(json_text(self.summary()), encoding="utf-8")
            return [*names, "sweep.csv", "sweep_timings.json", "sweep.json"]

        return write_atomically(out, write_files, "sweep")


def run_sweep(base_cfg: StudyConfig, grid: dict[str, list], seeds: int, executor: Executor | None = None,
              workers: int = 1, progress: Progress | None = None) -> SweepResult:
    """Run the study of *base_cfg* with every grid point of *grid* (name -> values; cartesian
    product) and seeds ``0 .. seeds-1``; (point, seed) tasks go through *executor* (or a process
    pool of *workers*). Raises :class:`SweepError` before running anything if a name, value or
    grid point is invalid."""
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise SweepError(f"--seeds: expected an integer >= 1, got {seeds!r}")
    grid = {n: list(v) if isinstance(v, list | tuple) else v for n, v in grid.items()} if isinstance(grid, dict) \
        else grid
    points, cfgs = grid_configs(base_cfg, grid)
    t0 = time.perf_counter()
    from .study import warm_up

    with task_pool(executor, workers) as pool:
        for cfg in {(c.variants, c.models, c.sensors.position_std_m): c for c in cfgs}.values():
            warm_up(cfg, executor=pool)  # compile every model once, before the tasks
        tasks = [(i, s, replace(cfg, seed=s)) for i, cfg in enumerate(cfgs) for s in range(seeds)]
        results = map_tasks(_sweep_task, tasks, executor=pool, progress=progress)
    runs: dict[tuple[int, int], dict] = {}
    jerk: dict[tuple[int, int], float] = {}
    for (i, s, _), (ri, rs, metrics, q) in zip(tasks, results, strict=True):
        if (ri, rs) != (i, s) or (i, s) in runs:
            raise EgotrackError(f"sweep task ({i}, {s}) came back as ({ri}, {rs}): lost or duplicated result")
        runs[(i, s)], jerk[(i, s)] = metrics, q
    return SweepResult(base_cfg, grid, seeds, points, cfgs, runs, jerk, time.perf_counter() - t0)


def format_table(result: SweepResult) -> str:
    """The sweep's table as text: per grid point, each model's av max / av mean error (mean ± std over
    seeds). One column per model run at any grid point (in the order they first appear); a grid
    point that does not run a model shows ``—`` in its column."""
    rows = result.table()
    variant = "exact" if any(r["variant"] == "exact" for r in rows) else rows[0]["variant"]
    names = result.names
    models = list(dict.fromkeys(m for cfg in result.configs for m in cfg.models))
    width = 22
    lines = [f"sweep: {len(result.points)} grid points x {result.seeds} seeds, variant {variant}; "
             f"av_max_error_m / av_mean_error_m, mean ± std over seeds",
             "  ".join(f"{n:>24}" for n in names) + "".join(f"{'model ' + m:>{width}}" for m in models)]
    for i in range(len(result.points)):
        sel = {r["model"]: r for r in rows if r["point"] == i and r["variant"] == variant}
        vals = next(r for r in rows if r["point"] == i)
        line = "  ".join(f"{vals[n]!s:>24}" for n in names)
        for m in models:
            r = sel.get(m)
            cell = "—" if r is None else (f"{r['av_max_error_m_mean']:.2f}±{r['av_max_error_m_std']:.2f}"
                                          f"/{r['av_mean_error_m_mean']:.2f}")
            line += f"{cell:>{width}}"
        lines.append(line)
    return "\n".join(lines)
