"""The ``egotrack`` command line: thin wrappers that parse arguments and call the library."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence

import sympy as sp

from .derive import PAPER_MODELS, derive, derived_fields
from .errors import EgotrackError
from .frames import FRAMES
from .models import MODELS
from .sim.executors import add_executor_arguments, check_executor_arguments, make_executor

_FORMS = {"general": "general form (eq_cont_dynamics); ego state at time t",
          "exact": "ego trajectory inserted (eq_cont_dynamics_general), frame following the ego's actual "
                   "rotation; ego symbols are the values at the start of the step, t the time since",
          "paper": "ego trajectory inserted, frame turning at the constant initial yaw rate (the paper's "
                   "closed forms); ego symbols are the values at the start of the step"}


def _derive(args: argparse.Namespace) -> int:
    if args.model is not None and (args.target or args.frame):
        raise EgotrackError("give a paper model (A, B, C) or --target/--frame, not both")
    if args.model is not None:
        dyn = derive(args.model, ego=args.ego)
    elif args.target and args.frame:
        dyn = derive(target=args.target, ego=args.ego or "ctra", frame=args.frame)
    else:
        raise EgotrackError("derive needs a paper model (A, B, C) or both --target and --frame")
    fields = derived_fields(dyn)
    forms = list(_FORMS) if args.form == "all" else [args.form]
    if args.format == "json":
        out = {"model": dyn.name, "target": dyn.target.name, "ego": dyn.ego.name, "frame": dyn.frame.name,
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
    print(f"model {dyn.name}: target {dyn.target.name}, ego {dyn.ego.name}, frame {dyn.frame.name}")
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
    from .config import default_config_text, load_config
    from .report import check_output_dir, table, write_outputs
    from .study import run_study

    if args.print_config:
        print(default_config_text(), end="")
        return 0
    cfg = load_config(args.config, seed=args.seed, trajectories=args.trajectories)
    check_executor_arguments(args)
    check_output_dir(args.out)
    show = not args.quiet and sys.stderr.isatty()
    with make_executor(args) as executor:
        result = run_study(cfg, executor=executor, workers=args.workers, progress=_Progress("trajectories", show))
    print(table(result))
    written = write_outputs(result, args.out, figures=not args.no_figures)
    print(f"wrote {len(written)} files to {args.out}/ ({', '.join(p.name for p in written)})")
    return 0


def _observability(args: argparse.Namespace) -> int:
    from .config import load_config
    from .observability_study import run_observability, table, write
    from .report import check_output_dir

    cfg = load_config(args.config, seed=args.seed, trajectories=args.trajectories)
    check_executor_arguments(args)
    check_output_dir(args.out)
    with make_executor(args) as executor:
        summary = run_observability(cfg, executor=executor, workers=args.workers,
                                    progress=_Progress("trajectories", not args.quiet and sys.stderr.isatty()))
    print(table(summary))
    written = write(summary, args.out)
    print(f"wrote {', '.join(p.name for p in written)} to {args.out}/")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="egotrack", description="Target tracking in ego-relative coordinates.")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("derive", help="derive and print a relative vector field",
                       description="Derive the continuous relative dynamics of a paper model or any "
                                   "target/ego/frame combination.")
    d.add_argument("model", nargs="?", help=f"paper model: {', '.join(PAPER_MODELS)}")
    d.add_argument("--target", help=f"target model: {', '.join(MODELS)}")
    d.add_argument("--ego", help=f"ego model (default ctra): {', '.join(MODELS)}")
    d.add_argument("--frame", help=f"coordinate map: {', '.join(FRAMES)}")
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
    r.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="worker processes (default: up to 2)")
    r.add_argument("--out", default="egotrack-results", help="output folder (default egotrack-results/)")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    add_executor_arguments(r)
    r.set_defaults(func=_reproduce)
    o = sub.add_parser("observability", help="observability along the study; where model C goes blind",
                       description="det of the observability Gramian along the study, a stopping target, and "
                                   "the global-frame baseline's covariance growth.")
    o.add_argument("--config", help="TOML configuration (default: the paper's setup)")
    o.add_argument("--seed", type=int)
    o.add_argument("--trajectories", type=int, default=10, help="trajectories per part (default 10)")
    o.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    o.add_argument("--out", default="egotrack-results", help="output folder (default egotrack-results/)")
    o.add_argument("--quiet", action="store_true")
    add_executor_arguments(o)
    o.set_defaults(func=_observability)
    from .evaluate import add_evaluate_parser
    from .sweep import add_sweep_parser

    add_evaluate_parser(sub)
    add_sweep_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except EgotrackError as exc:
        print(f"egotrack: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
