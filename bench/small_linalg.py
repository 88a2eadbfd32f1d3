"""Benchmark: the study's stacked small linear algebra, compiled loops against NumPy's LAPACK calls.

Cases, timed interleaved in the same run on the same random stacks (the shapes of one study task
of 25 trajectories × 501 steps):

* ``singular values``: (N, 12, 6) observability matrices, ``np.linalg.svd(compute_uv=False)``
  against ``egotrack.analysis._singular_values.singular_values`` (Householder QR, one-sided
  Jacobi), N = 12 525;
* ``solve, 6 right-hand sides``: the RTS smoother's gains, SPD (N, 6, 6) systems with (N, 6, 6)
  right-hand sides, ``np.linalg.solve`` against ``egotrack._batched_solve.solve``, N = 37 575;
* ``solve, 1 right-hand side``: NEES, (N, 6, 6) with (N, 6, 1), N = 12 525.

Each row prints both times and the ratio NumPy / compiled (the speed-up), and the largest
difference of the results relative to their scale. The machine is noisy: read the ratios.

Run (from the repository root)::

    python bench/small_linalg.py            # 7 repeats
    python bench/small_linalg.py --quick    # 3 repeats
    python bench/small_linalg.py --json out.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from _harness import Case, fmt_time, run_cases
from egotrack import _batched_solve
from egotrack.analysis import _singular_values


def _stacks(rng: np.random.Generator) -> dict[str, tuple]:
    O = rng.normal(size=(12525, 12, 6)) * 10.0 ** np.linspace(-1, 1, 6)  # columns graded like state units
    M = rng.normal(size=(37575, 6, 6))
    P = M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(6)
    return {"singular values": (O,), "solve, 6 right-hand sides": (P, rng.normal(size=(37575, 6, 6))),
            "solve, 1 right-hand side": (P[:12525], rng.normal(size=(12525, 6, 1)))}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 repeats instead of 7")
    ap.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = ap.parse_args(argv)
    stacks = _stacks(np.random.default_rng(0))
    numpy_fns = {"singular values": lambda O: np.linalg.svd(O, compute_uv=False),
                 "solve, 6 right-hand sides": np.linalg.solve, "solve, 1 right-hand side": np.linalg.solve}
    compiled_fns = {"singular values": _singular_values.singular_values,
                    "solve, 6 right-hand sides": _batched_solve.solve, "solve, 1 right-hand side": _batched_solve.solve}
    cases = {}
    for name, arrays in stacks.items():
        n = len(arrays[0])
        cases[name, "numpy"] = Case(f"{name} (NumPy)", lambda f=numpy_fns[name], a=arrays: f(*a), n)
        cases[name, "compiled"] = Case(f"{name} (compiled)", lambda f=compiled_fns[name], a=arrays: f(*a), n)
    run_cases(cases, repeats=3 if args.quick else 7, min_time=0.2)
    out = {}
    print(f"{'case':28s} {'N':>7s} {'NumPy':>11s} {'compiled':>11s} {'speed-up':>9s} {'max diff':>9s}")
    for name, arrays in stacks.items():
        ref, got = numpy_fns[name](*arrays), compiled_fns[name](*arrays)
        diff = float(np.abs(got - ref).max() / np.abs(ref).max())
        t_np, t_c = cases[name, "numpy"].best(), cases[name, "compiled"].best()
        out[name] = {"n": len(arrays[0]), "numpy_s": t_np, "compiled_s": t_c, "speedup": t_np / t_c,
                     "max_rel_diff": diff}
        print(f"{name:28s} {len(arrays[0]):7d} {fmt_time(t_np)} {fmt_time(t_c)} {t_np / t_c:8.2f}× {diff:9.1e}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
