"""The ``egotrack`` command line: thin wrappers that parse arguments and call the library."""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import NoReturn

import sympy as sp

from .defaults import PAPER_TRAJECTORIES
from .errors import EgotrackError, InputError
from .experiments.executors import EXECUTORS, check_executor, default_workers, make_executor, max_local_workers
from .symbolic.coordinates import COORDINATE_MAPS
from .symbolic.derive import PAPER_MODELS, derive, derived_fields
from .symbolic.models import MODELS

_FORMS = {"general": "general form (eq_cont_dynamics); ego state at time t",
          "exact": "ego trajectory inserted (eq_cont_dynamics_general), axes following the ego's actual "
                   "rotation; ego symbols are the values at the start of the step, t the time since",
          "paper": "ego trajectory inserted, axes turning at the constant initial yaw rate (the paper's "
                   "closed forms); ego symbols are the values at the start of the step"}


def _derive(args: argparse.Namespace) -> int:
    if args.model is not None and (args.target or args.coordinates):
        raise EgotrackError("give a paper model (A, B, C) or --target/--coordinates, not both")
    if args.model is not None:
        dyn = derive(args.model, ego=args.ego)
    elif args.target and args.coordinates:
        dyn = derive(target=args.target, ego=args.ego or "ctra", coordinates=args.coordinates)
    else:
        raise EgotrackError("derive needs a paper model (A, B, C) or both --target and --coordinates")
    fields = derived_fields(dyn)
    forms = list(_FORMS) if args.form == "all" else [args.form]
    if args.format == "json":
        out = {"model": dyn.name, "target": dyn.target.name, "ego": dyn.ego.name, "coordinates": dyn.coordinates.name,
               "state_names": list(dyn.state_names), "ego_state_names": list(dyn.ego_state_names),
               "noise_names": list(dyn.noise_names), "time": "t",
               "fields": {f: [str(e) for e in fields[f]] for f in forms}}
        print(json.dumps(out, indent=2))
        return 0
    if args.format == "latex":
        for f in forms:
            print(f"% {dyn.name}: {_FORMS[f]}")
            print(sp.latex(sp.Eq(sp.Matrix([sp.Symbol(rf"\dot{{{sp.latex(s)}}}") for s in dyn.state]),
                                 fields[f], evaluate=False)))
        return 0
    print(f"model {dyn.name}: target {dyn.target.name}, ego {dyn.ego.name}, coordinates {dyn.coordinates.name}")
    print(f"  relative state: {', '.join(dyn.state_names)}")
    print(f"  ego state:      {', '.join(dyn.ego_state_names)}")
    print(f"  noise:          {', '.join(dyn.noise_names)}")
    for f in forms:
        print(f"\n{_FORMS[f]}:")
        for s, e in zip(dyn.state_names, fields[f], strict=True):
            print(f"  d/dt {s} = {e}")
    return 0


class _Progress:
    """A plain progress bar on stderr (no dependency)."""

    def __init__(self, label: str, enabled: bool):
        self.label, self.enabled, self.t0 = label, enabled, time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        width = 30
        filled = int(width * done / total)
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} "
                         f"{time.perf_counter() - self.t0:5.1f}s")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _reproduce(args: argparse.Namespace) -> int:
    from .experiments.config import default_config_text, load_config
    from .experiments.outputs import check_output_dir
    from .experiments.study import run_study
    from .experiments.study_report import FILES, table, write_outputs

    if args.print_config:
        print(default_config_text(), end="")
        return 0
    cfg = load_config(args.config, seed=args.seed, trajectories=args.trajectories)
    check_executor(args.executor, args.workers, args.scheduler)
    check_output_dir(args.out, "reproduce", FILES)
    show = not args.quiet and sys.stderr.isatty()
    with make_executor(args.executor, args.workers, args.scheduler) as executor:
        result = run_study(cfg, executor=executor, workers=args.workers, progress=_Progress("trajectories", show))
    written = write_outputs(result, args.out, figures=not args.no_figures, workers=args.workers)
    print(table(result))
    print(f"wrote {len(written)} files to {Path(args.out)} ({', '.join(p.name for p in written)})")
    return 0


#: Trajectories per part of ``egotrack observability`` without --config or --trajectories.
OBSERVABILITY_TRAJECTORIES = 10


def _observability(args: argparse.Namespace) -> int:
    from .experiments.config import load_config
    from .experiments.observability_study import FILES, run_observability, table, write
    from .experiments.outputs import check_output_dir

    # a configuration's own count is kept where no --trajectories is given (it was overridden by 10; review)
    trajectories = args.trajectories if args.trajectories is not None or args.config else OBSERVABILITY_TRAJECTORIES
    cfg = load_config(args.config, seed=args.seed, trajectories=trajectories)
    check_executor(args.executor, args.workers, args.scheduler)
    check_output_dir(args.out, "observability", FILES)
    with make_executor(args.executor, args.workers, args.scheduler) as executor:
        summary = run_observability(cfg, executor=executor, workers=args.workers,
                                    progress=_Progress("trajectories", not args.quiet and sys.stderr.isatty()))
    print(table(summary))
    written = write(summary, args.out)
    print(f"wrote {', '.join(p.name for p in written)} to {Path(args.out)}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from .experiments.config import EvaluationConfig
    from .experiments.evaluation import evaluate_recording, write_evaluation
    from .experiments.evaluation.report import FILES
    from .experiments.outputs import check_output_dir, safe_name
    from .recordings import FORMATS, load

    if args.format is not None and args.format not in FORMATS:
        raise InputError(f"unknown recording format {args.format!r}; known: {', '.join(FORMATS)}")
    variants = {"exact": ("exact",), "paper": ("paper",), "both": ("paper", "exact")}.get(args.variant)
    if variants is None:
        raise InputError(f"--variant: expected exact, paper or both, got {args.variant!r}")
    cfg = EvaluationConfig(variants=variants, position_std_m=args.position_std, seed=args.seed, egos=args.egos,
                           max_range_m=args.max_range, min_track_s=args.min_track)
    if args.out is not None:
        check_output_dir(args.out, "evaluate", FILES)
    rec = load(args.path, args.format)
    # the default folder is named after the recording: one safe path component, never ".." or "a/b"
    out = args.out if args.out is not None else str(Path("egotrack-results") / "evaluate" / safe_name(rec.name))
    check_output_dir(out, "evaluate", FILES)
    res = evaluate_recording(rec, cfg)
    print(res.table())
    written = write_evaluation(res, out, figures=not args.no_figures)
    print(f"wrote {', '.join(p.name for p in written)} to {Path(out)}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from .experiments.config import load_config
    from .experiments.outputs import check_output_dir
    from .experiments.sweep import FILES, SweepError, format_table, grid_configs, parse_param, run_sweep

    base = load_config(args.config, trajectories=args.trajectories)
    grid: dict[str, list] = {}
    for spec in args.param or []:
        name, values = parse_param(spec, base)
        if name in grid:
            raise SweepError(f"--param {name}: given twice")
        grid[name] = values
    if not grid:
        raise SweepError("egotrack sweep needs at least one --param NAME=V1,V2,...")
    if args.seeds < 1:
        raise SweepError(f"--seeds: expected an integer >= 1, got {args.seeds}")
    grid_configs(base, grid)  # validates every grid point before anything runs
    check_executor(args.executor, args.workers, args.scheduler)
    check_output_dir(args.out, "sweep", FILES)
    with make_executor(args.executor, args.workers, args.scheduler) as executor:
        result = run_sweep(base, grid, args.seeds, executor=executor, workers=args.workers,
                           progress=_Progress("studies", not args.quiet and sys.stderr.isatty()))
    print(format_table(result))
    written = result.write(args.out, figures=not args.no_figures)
    print(f"wrote {len(written)} files to {Path(args.out)} ({', '.join(p.name for p in written)}) "
          f"in {result.seconds:.1f} s")
    return 0


def _track(args: argparse.Namespace) -> int:
    from .experiments.config import TrackingConfig
    from .experiments.outputs import check_output_dir, safe_name
    from .experiments.tracking import run_tracking
    from .experiments.tracking_report import FILES, report_text, write_tracking
    from .recordings import load
    from .simulation.scenes import REAL_DETECTION_FORMATS

    if (args.path is None) == (args.scene is None):
        raise InputError("egotrack track needs a recording PATH or --scene NAME (not both)")
    base = TrackingConfig()
    det = base.detections.replace(**{k: v for k, v in (("pd", args.pd), ("clutter_per_scan", args.clutter),
                                                        ("fov_deg", args.fov_deg), ("range_m", args.range_m),
                                                        ("position_std_m", args.position_std),
                                                        ("sensor", args.sensor)) if v is not None})
    cfg = base.replace(detections=det, seed=args.seed, egos=args.egos,
                       compare_stonesoup=args.compare == "stonesoup",
                       **{k: v for k, v in (("model", args.model), ("duration_s", args.duration),
                                            ("associations", (args.association,) if args.association else None))
                          if v is not None})
    check_executor(args.executor, args.workers, args.scheduler)
    if args.out is not None:  # an explicit folder (even '') is checked before the recording is read
        check_output_dir(args.out, "track", FILES)
    rec = load(args.path) if args.path is not None else None
    if rec is not None and rec.format in REAL_DETECTION_FORMATS:  # (they had been echoed in the report, unused)
        unused = [f"--{n}" for n, v in (("pd", args.pd), ("clutter", args.clutter), ("sensor", args.sensor))
                  if v is not None]
        if unused:
            raise InputError(f"{', '.join(unused)}: set the simulated detections, but {rec.name} has real ones "
                             f"({rec.format}'s radar): the trackers take them with their own P_D and clutter "
                             "density; leave them out")
        if args.position_std is not None:  # the noise the trackers assume, in place of the recording's estimate
            cfg = cfg.replace(real_position_std_m=args.position_std)
    out = args.out if args.out is not None else \
        str(Path("egotrack-results") / "track" / safe_name(rec.name if rec else args.scene))
    check_output_dir(out, "track", FILES)
    with make_executor(args.executor, args.workers, args.scheduler) as executor:
        res = run_tracking(cfg, rec, args.scene, executor=executor, workers=args.workers,
                           progress=_Progress("tracker runs", not args.quiet and sys.stderr.isatty()))
    print(report_text(res, [], None))
    written = write_tracking(res, out, figures=not args.no_figures)
    print(f"wrote {', '.join(p.name for p in written)} to {Path(out)}")
    return 0


def _add_workers_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=default_workers(),
                   help=f"worker processes (default: up to 2; at most {max_local_workers()} here: 4 per CPU, at "
                        "least 8)")


def _add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--executor {process,dask}`` and ``--scheduler ADDRESS`` (egotrack.experiments.executors)."""
    parser.add_argument("--executor", choices=EXECUTORS, default=None,
                        help="where tasks run: 'process' (a local process pool of --workers, the default) or "
                             "'dask' (a local Dask cluster of --workers processes, or the cluster at --scheduler)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="address of a running Dask scheduler, e.g. tcp://host:8786 (implies --executor dask)")


def _cache(args: argparse.Namespace) -> int:
    from .codegen.cache import generator_fingerprint, survey

    report = survey(remove=args.prune)
    if report.folder is None:
        print("the disk cache is disabled (EGOTRACK_CACHE_DIR is empty)")
        return 0
    mib = 1024 * 1024
    print(f"cache folder {report.folder} (generator {generator_fingerprint()}): {report.entries} entries, "
          f"{report.bytes / mib:.1f} MiB; {report.stale} written by other generators and never read again, "
          f"{report.stale_bytes / mib:.1f} MiB with their numba files and leftovers")
    if args.prune:
        print(f"removed {report.removed} file(s)")
    elif report.stale_bytes:
        print("egotrack cache --prune removes them")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="egotrack", description="Target tracking in ego-relative coordinates.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("derive", help="derive and print a relative vector field",
                       description="Derive the continuous relative dynamics of a paper model or any "
                                   "target/ego/coordinates combination.")
    d.add_argument("model", nargs="?", help=f"paper model: {', '.join(PAPER_MODELS)}")
    d.add_argument("--target", help=f"target model: {', '.join(MODELS)}")
    d.add_argument("--ego", help=f"ego model (default ctra): {', '.join(MODELS)}")
    d.add_argument("--coordinates", help=f"coordinate map: {', '.join(COORDINATE_MAPS)}")
    d.add_argument("--form", choices=[*_FORMS, "all"], default="all", help="which form to print (default all)")
    d.add_argument("--format", choices=["text", "latex", "json"], default="text")
    d.set_defaults(func=_derive)
    r = sub.add_parser("reproduce", help="run the paper's numerical study and print Table I",
                       description="Run the paper's Monte Carlo study (section Numerical results) and write "
                                   "results.json, errors.csv, figures and report.md.")
    r.add_argument("--config", help="TOML configuration (default: the paper's setup; see --print-config)")
    r.add_argument("--print-config", action="store_true", help="print the default configuration and exit")
    r.add_argument("--seed", type=int, help="random seed (overrides the configuration)")
    r.add_argument("--trajectories", type=int, help="number of trajectories (overrides the configuration)")
    _add_workers_argument(r)
    r.add_argument("--out", default="egotrack-results", help="output folder (default egotrack-results/)")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_executor_arguments(r)
    r.set_defaults(func=_reproduce)
    o = sub.add_parser("observability", help="observability along the study; where model C goes blind",
                       description="det of the observability Gramian along the study, a stopping target, and "
                                   "the global-frame baseline's covariance growth.")
    o.add_argument("--config", help="TOML configuration (default: the paper's setup)")
    o.add_argument("--seed", type=int, help="random seed (overrides the configuration)")
    o.add_argument("--trajectories", type=int, default=None,
                   help=f"trajectories per part (default: with --config the configuration's, which is the "
                        f"paper's {PAPER_TRAJECTORIES} where it sets none; without it {OBSERVABILITY_TRAJECTORIES})")
    _add_workers_argument(o)
    o.add_argument("--out", default="egotrack-results", help="output folder (default egotrack-results/)")
    o.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_executor_arguments(o)
    o.set_defaults(func=_observability)
    e = sub.add_parser("evaluate", help="evaluate models A, B, C on a real recording (AV2, comma2k19, CommonRoad)",
                       description="Run the ego EKF and the relative target filters A, B, C on a real recording: "
                                   "against the labels (AV2, CommonRoad/NGSIM, synthetic measurement noise) or on "
                                   "the car's own radar (comma2k19, NIS consistency). See docs/real-data.md.")
    e.add_argument("path", help="recording: AV2 log folder, comma2k19 segment folder or CommonRoad .xml")
    e.add_argument("--format", default=None, help="av2, comma2k19 or commonroad (default: detected)")
    e.add_argument("--out", default=None, help="output folder (default egotrack-results/evaluate/<name>)")
    e.add_argument("--variant", default="exact", help="transition variant: exact (default), paper or both")
    e.add_argument("--position-std", type=float, default=None,
                   help="position measurement noise in m (default 0.3 synthetic; comma2k19: estimated from the radar)")
    e.add_argument("--seed", type=int, default=0, help="seed of the synthetic noise (default 0)")
    e.add_argument("--egos", type=int, default=3, help="CommonRoad: how many of the longest vehicles act as ego")
    e.add_argument("--max-range", type=float, default=60.0, help="targets farther than this (m) are not measured")
    e.add_argument("--min-track", type=float, default=3.0, help="minimum in-range track span in s (default 3)")
    e.add_argument("--no-figures", action="store_true", help="skip the figures")
    e.set_defaults(func=_evaluate)
    w = sub.add_parser("sweep", help="run the study over a grid of configuration values and seeds",
                       description="Run the study for every combination of --param values and seeds 0..K-1 and "
                                   "write one table (sweep.csv, sweep.parquet with pyarrow) of mean/std/min/max "
                                   "over seeds per grid point, model and variant, plus one figure per parameter. "
                                   "See docs/sweeps.md.")
    w.add_argument("--param", action="append", metavar="NAME=V1,V2,...",
                   help="a configuration field by dotted name and its values, e.g. "
                        "sensors.position_std_m=0.5,1,2 (a number sets both entries of a pair; "
                        "[0.5,1];[1,2] gives pairs), filters.jerk_noise=estimate,325; repeat for a grid")
    w.add_argument("--seeds", type=int, default=3, help="seeds 0..K-1 per grid point (default 3)")
    w.add_argument("--config", help="base TOML configuration (default: the paper's setup)")
    w.add_argument("--trajectories", type=int, help="trajectories per study (overrides the configuration)")
    _add_workers_argument(w)
    _add_executor_arguments(w)
    w.add_argument("--out", default="egotrack-sweep", help="output folder (default egotrack-sweep/)")
    w.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.set_defaults(func=_sweep)
    k = sub.add_parser("track", help="multi-target tracking from detections around a moving ego (GNN, JPDA)",
                       description="Track every target of a scene from unlabelled detections (simulated from the "
                                   "truth with a field of view, P_D and clutter, or comma2k19's own radar objects) "
                                   "with egotrack's GNN and JPDA trackers, scored by GOSPA/OSPA against the truth; "
                                   "--compare stonesoup adds Stone Soup's GNN tracker (naive CV, egotrack's model). "
                                   "See docs/tracking.md.")
    k.add_argument("path", nargs="?", help="recording: AV2 log folder, comma2k19 segment folder or CommonRoad .xml")
    k.add_argument("--scene", default=None, help="a synthetic scene instead of a recording: synthetic")
    k.add_argument("--pd", type=float, default=None, help="detection probability (default 0.9)")
    k.add_argument("--clutter", type=float, default=None, help="mean false detections per scan (default 5)")
    k.add_argument("--fov-deg", type=float, default=None, help="field of view opening angle (default 120)")
    k.add_argument("--range-m", type=float, default=None, help="sensor range (default 80 m)")
    k.add_argument("--position-std", type=float, default=None, help="position noise per axis (default 0.5 m)")
    k.add_argument("--sensor", default=None, help="simulated sensor: position (default) or radar")
    k.add_argument("--association", choices=("gnn", "jpda"), default=None,
                   help="run only this egotrack tracker (default: both)")
    k.add_argument("--model", default=None, help="relative model A, B or C (default C)")
    k.add_argument("--duration", type=float, default=None, help="synthetic scene: duration in s (default 20)")
    k.add_argument("--egos", type=int, default=3, help="CommonRoad: how many of the longest vehicles act as ego")
    k.add_argument("--seed", type=int, default=0, help="seed of the detections and noise (default 0)")
    k.add_argument("--compare", choices=("stonesoup",), default=None,
                   help="also run Stone Soup's MultiTargetTracker on the same detections")
    _add_workers_argument(k)
    _add_executor_arguments(k)
    k.add_argument("--out", default=None, help="output folder (default egotrack-results/track/<scene>)")
    k.add_argument("--no-figures", action="store_true", help="skip the figures")
    k.add_argument("--quiet", action="store_true", help="no progress bar")
    k.set_defaults(func=_track)
    c = sub.add_parser("cache", help="what the cache of generated code holds; --prune removes stale entries",
                       description="Count the entries of the cache folder (EGOTRACK_CACHE_DIR, or ~/.cache/egotrack) "
                                   "and those written by other versions of the code generators, which are never read "
                                   "again. --prune removes those (and their numba files); nothing else in the folder "
                                   "is touched. See docs/reliability.md.")
    c.add_argument("--prune", action="store_true", help="remove the stale entries")
    c.set_defaults(func=_cache)
    return p


def _discard_stdout() -> None:
    """Standard output to the null device: what is left in its buffer would fail again at exit."""
    with contextlib.suppress(OSError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = None
    try:
        previous = _catch_sigterm()  # (inside the try: a SIGTERM right after it is handled below)
        code = args.func(args)
        sys.stdout.flush()  # (a refused write to standard output shows here, not as a traceback at exit)
        return code
    except EgotrackError as exc:
        print(f"egotrack: error: {exc}", file=sys.stderr)
        return 2
    except BrokenProcessPool as exc:  # a worker was killed (the OOM killer, a signal to it alone), or its
        print(f"egotrack: error: {_broken_pool(exc)}; output folders keep whole sets only (docs/reliability.md)",
              file=sys.stderr)        # result could not be read back (then the cause says why)
        _EXIT_AT_ONCE.append(True)  # (run: past the exit handlers, which would join the broken pool)
        return 1
    except BrokenPipeError:  # the reader went away (egotrack ... | head): nothing more to say
        _discard_stdout()
        return 1
    except OSError as exc:  # (after egotrack's own, some of which are OSErrors) a write refused: a full device
        print(f"egotrack: error: {exc.strerror or exc}{f': {exc.filename}' if exc.filename else ''}",
              file=sys.stderr)
        _discard_stdout()
        return 1
    except KeyboardInterrupt as exc:  # Ctrl-C (or SIGTERM): a message, not a traceback
        return _interrupted(exc)
    except SystemError as exc:  # numba's dispatcher reports a Ctrl-C that came while it loaded code so
        interrupt = _from_interrupt(exc)
        if interrupt is None:
            raise
        return _interrupted(interrupt)
    except Exception as exc:
        lost = _killed_dask_worker(exc)
        if lost is None:
            raise
        print(f"egotrack: error: {lost}; output folders keep whole sets only (docs/reliability.md)", file=sys.stderr)
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


#: Set when a command ends on a broken pool or an interrupt: :func:`run` then ends the process
#: without the exit handlers (every output is written or removed by then).
_EXIT_AT_ONCE: list[bool] = []


def _broken_pool(exc: BrokenProcessPool) -> str:
    """What broke the pool: a worker that ended (no cause), or a result it could not hand back."""
    cause = exc.__cause__
    if cause is None:
        return "a worker process ended abruptly (killed, or out of memory?)"
    text = str(cause).strip()
    return f"a worker's result could not be read back ({text.splitlines()[-1] if text else type(cause).__name__})"


def _killed_dask_worker(exc: BaseException) -> str | None:
    """One line for Dask's ``KilledWorker`` (every worker that ran a task died: killed, or out of
    memory; the cluster gave up on it), None for any other error (Dask is an optional extra: the
    class is known by its module and name, not imported)."""
    cls = type(exc)
    if cls.__name__ != "KilledWorker" or not cls.__module__.startswith("distributed"):
        return None
    args = exc.args
    tries = args[2] + 1 if len(args) > 2 and isinstance(args[2], int) else None
    worker = getattr(args[1], "address", None) if len(args) > 1 else None
    died = "its workers died" if tries is None else f"{tries} worker{'s' if tries > 1 else ''} died"
    return (f"Dask gave up on a task after {died} running it (killed, or out of memory?)"
            f"{f'; the last was {worker}, whose log says why' if worker else ''}")


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a job scheduler, a container stopping), raised as an interrupt so that
    everything a Ctrl-C cleans up (a half-written output set, the worker pool) is cleaned up too."""


def _on_sigterm(signum, frame) -> None:
    """The first SIGTERM: an interrupt, and SIGTERM back to its default, so that a second one
    ends the process at once (as before) even while the first one's cleanup waits on something."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    raise Terminated()


def _catch_sigterm():
    """Take SIGTERM as :class:`Terminated` while a command runs, where it would otherwise end the
    process on the spot (Python's default) and this is the main thread; returns the handler to
    restore, or None where nothing was changed (a program that handles SIGTERM itself keeps
    its handler)."""
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        return None
    return signal.signal(signal.SIGTERM, _on_sigterm)


def _interrupted(interrupt: KeyboardInterrupt) -> int:
    """The one line for an interrupt, and the exit status a shell gives its signal (128 + n).
    The command then leaves past the exit handlers, as after a broken pool: the interrupt ended
    the pool's workers, and CPython's exit handler, which joins the pool's manager thread, can
    block on such a pool (a SIGTERM'd run did not end in 120 s, once in a full test run)."""
    _EXIT_AT_ONCE.append(True)
    if isinstance(interrupt, Terminated):
        print("egotrack: terminated (SIGTERM); output folders keep whole sets only (docs/reliability.md)",
              file=sys.stderr)
        return 128 + signal.SIGTERM
    print("egotrack: interrupted (Ctrl-C); output folders keep whole sets only (docs/reliability.md)", file=sys.stderr)
    return 128 + signal.SIGINT


def _from_interrupt(exc: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt *exc* was raised because of (among its causes and contexts), or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def run() -> NoReturn:
    """The ``egotrack`` command: :func:`main` in a process of its own, which then ends without the
    garbage collector's last pass over every object left (``gc.freeze``; about 0.3 s of a warm
    ``egotrack reproduce``, measured). Every file is written and every pool shut down by then."""
    code = main()
    if _EXIT_AT_ONCE:  # a broken pool or an interrupt: CPython's exit handler joins the pool's manager
        # thread, which can block
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    gc.freeze()
    sys.exit(code)


if __name__ == "__main__":  # pragma: no cover
    run()
