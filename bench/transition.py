"""Benchmark: one prediction step of the relative model C, per target, three ways.

What one *target-step* is: the predicted mean F (the transition), the Jacobians A (w.r.t. the
relative state), B (w.r.t. the ego state) and G (w.r.t. the noise), and the two covariances
Q_in = B P_ego Bᵀ and Q_proc = G V Gᵀ, for one target and dt = 0.04 s.

Methods, all timed in the same run on the same random targets:

* ``egotrack batched``: one public ``m.linearize(x_rel, x_ego, dt)`` call for all N targets
  (validates x_rel, x_ego, dt), then Q_in, Q_proc by NumPy matmul from the returned B, G.
  P_ego and V are per-run constants, so their PSD validation is *skipped* here (this is the
  headline path).
* ``+ covariance validation``: the same plus the PSD checks ``m.noise_covariances`` runs on
  P_ego and V every call (``egotrack.validation.covariance`` on the broadcast (N, ., .) stacks).
* ``m.noise_covariances``: the public call alone, timed separately for reference; it validates
  everything and runs its own ``linearize`` pass, but does not return F, A, B, G.
* ``per-target loop``: the headline path called once per target with N = 1 slices.
* ``NumPy backend``: the headline path on ``relative_model(..., backend="numpy")`` (the same
  generated statements as whole-array NumPy operations; the headline uses the default numba
  backend).
* ``numerical diff.``: A, B, G by central differences of the public ``m.transition``, batched
  over N (each column perturbed for the whole batch at once: 2 (6 + 6 + 4) + 1 = 33 transition
  calls), then the same matmul covariances.

At large N the per-target loop (and, in ``--quick`` mode, numerical differentiation) is timed on
the first targets only and extrapolated per target-step; the tables mark such rows with ``*``.
A breakdown splits the validated path into input validation, generated code, covariance matmuls
and covariance validation. A sanity check prints the largest difference between the analytic and
the numerical A, B, G.

Timing: ``time.perf_counter``; each sample runs a method enough times to last a minimum time;
the methods are interleaved within each repeat and the *best* sample of the repeats is reported
(the median is in the JSON). This machine is noisy, so read the ratios, not the absolute times.

Run (from the repository root)::

    python bench/transition.py            # full: N = 1, 100, 1e4, 1e5 (about a minute)
    python bench/transition.py --quick    # fewer repeats, no N = 1e5 (a few seconds)
    python bench/transition.py --json out.json
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

import egotrack as et
from _harness import Case, fmt_rate, fmt_time, run_cases
from egotrack import validation
from egotrack.codegen.cache import cache_dir

MODEL = "C"
DT = 0.04
SEED = 20240613


@dataclass(frozen=True)
class Settings:
    sizes: tuple[int, ...]
    repeats: int
    min_time: float  # seconds per sample (calls are repeated until a sample lasts this long)
    loop_cap: int  # targets timed in the per-target loop
    numdiff_cap: int  # targets timed by numerical differentiation


FULL = Settings(sizes=(1, 100, 10_000, 100_000), repeats=5, min_time=0.1, loop_cap=2000, numdiff_cap=100_000)
QUICK = Settings(sizes=(1, 100, 10_000), repeats=3, min_time=0.02, loop_cap=200, numdiff_cap=2000)


# --- inputs -------------------------------------------------------------------------------------


def make_inputs(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random model-C targets (x_rel, y_rel, psi_rel, psi_dot, v, a) and CTRA ego states."""
    x_rel = np.column_stack([
        rng.uniform(-60.0, 60.0, n), rng.uniform(-60.0, 60.0, n), rng.uniform(-np.pi, np.pi, n),
        rng.uniform(-0.5, 0.5, n), rng.uniform(0.0, 35.0, n), rng.uniform(-3.0, 3.0, n),
    ])
    x_ego = np.column_stack([
        rng.uniform(-1000.0, 1000.0, n), rng.uniform(-1000.0, 1000.0, n), rng.uniform(-np.pi, np.pi, n),
        rng.uniform(-0.5, 0.5, n), rng.uniform(5.0, 35.0, n), rng.uniform(-3.0, 3.0, n),
    ])
    return x_rel, x_ego


def make_covariances(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A correlated ego covariance P_ego (6, 6) and a diagonal noise covariance V (4, 4)."""
    std = np.array([0.5, 0.5, 0.01, 0.005, 0.1, 0.3])
    m = rng.normal(size=(6, 6))
    c = m @ m.T
    d = np.sqrt(np.diag(c))
    corr = 0.5 * c / np.outer(d, d) + 0.5 * np.eye(6)
    p_ego = corr * np.outer(std, std)
    v = np.diag(np.array([0.5, 2.0, 0.5, 2.0]) ** 2)  # yaw accelerations (rad/s²), jerks (m/s³)
    return p_ego, v


# --- the methods --------------------------------------------------------------------------------


def generated_linearize(m) -> Callable:
    """The generated, unvalidated ``linearize`` of *m*."""
    return m.kernels.linearize


def covariances(B, G, P, V) -> tuple[np.ndarray, np.ndarray]:
    """Q_in = B P Bᵀ, Q_proc = G V Gᵀ, as the EKF computes them."""
    return B @ P @ np.swapaxes(B, 1, 2), G @ V @ np.swapaxes(G, 1, 2)


def egotrack_step(m, x_rel, x_ego, dt, P, V):
    F, A, B, G = m.linearize(x_rel, x_ego, dt)
    return F, A, B, G, *covariances(B, G, P, V)


def egotrack_step_checked(m, x_rel, x_ego, dt, P, V):
    F, A, B, G = m.linearize(x_rel, x_ego, dt)
    n = F.shape[0]
    P = validation.covariance("P_ego", P, m.n_ego, n)
    V = validation.covariance("V", V, m.n_noise, n)
    return F, A, B, G, *covariances(B, G, P, V)


def loop_step(m, x_rel, x_ego, dt, P, V, count: int) -> None:
    for i in range(count):
        egotrack_step(m, x_rel[i : i + 1], x_ego[i : i + 1], dt, P, V)


def _difference(f, x: np.ndarray, j: int, h: np.ndarray) -> np.ndarray:
    """Central difference of f along column j of x, with per-row steps h, shape (N, n_out)."""
    xp, xm = x.copy(), x.copy()
    xp[:, j] += h
    xm[:, j] -= h
    return (f(xp) - f(xm)) / (xp[:, j] - xm[:, j])[:, None]


def numdiff_step(m, x_rel, x_ego, dt, P, V):
    """F, A, B, G by batched central differences of ``m.transition``, then the covariances."""
    n = x_rel.shape[0]
    root_eps = np.finfo(float).eps ** (1 / 3)
    F = m.transition(x_rel, x_ego, dt)
    A = np.empty((n, m.n, m.n))
    B = np.empty((n, m.n, m.n_ego))
    G = np.empty((n, m.n, m.n_noise))
    for j in range(m.n):
        h = root_eps * np.maximum(1.0, np.abs(x_rel[:, j]))
        A[:, :, j] = _difference(lambda x: m.transition(x, x_ego, dt), x_rel, j, h)
    for j in range(m.n_ego):
        h = root_eps * np.maximum(1.0, np.abs(x_ego[:, j]))
        B[:, :, j] = _difference(lambda x: m.transition(x_rel, x, dt), x_ego, j, h)
    zero = np.zeros((n, m.n_noise))
    for j in range(m.n_noise):
        G[:, :, j] = _difference(lambda nu: m.transition(x_rel, x_ego, dt, nu), zero, j, np.full(n, root_eps))
    return F, A, B, G, *covariances(B, G, P, V)


# --- timing -------------------------------------------------------------------------------------


def bench_size(m, n: int, settings: Settings, rng: np.random.Generator, P, V, m_numpy) -> dict:
    x_rel, x_ego = make_inputs(rng, n)
    dt_arr = np.full(n, DT)
    n_loop = min(n, settings.loop_cap)
    n_nd = min(n, settings.numdiff_cap)
    xr_nd, xe_nd = x_rel[:n_nd], x_ego[:n_nd]
    _, _, B, G = m.linearize(x_rel, x_ego, DT)

    methods = {
        "egotrack": Case("egotrack batched", lambda: egotrack_step(m, x_rel, x_ego, DT, P, V), n),
        "checked": Case("  + covariance validation", lambda: egotrack_step_checked(m, x_rel, x_ego, DT, P, V), n),
        "noise_cov": Case("m.noise_covariances alone", lambda: m.noise_covariances(x_rel, x_ego, DT, P, V), n),
        "loop": Case("per-target loop", lambda: loop_step(m, x_rel, x_ego, DT, P, V, n_loop), n_loop),
        "numdiff": Case("numerical diff. (batched)", lambda: numdiff_step(m, xr_nd, xe_nd, DT, P, V), n_nd),
    }
    # the pure-NumPy backend: the same generated statements as whole-array operations
    methods["numpy"] = Case("egotrack batched, NumPy backend", lambda: egotrack_step(m_numpy, x_rel, x_ego, DT, P, V),
                            n)
    raw_linearize = generated_linearize(m)
    parts = {
        "validate_inputs": Case("input validation (x_rel, x_ego, dt)", lambda: m._args(x_rel, x_ego, DT), n),
        "generated": Case("generated code (linearize only)", lambda: raw_linearize(x_rel, x_ego, dt_arr), n),
        "matmul": Case("covariance matmuls", lambda: covariances(B, G, P, V), n),
        "validate_cov": Case("covariance validation (P_ego, V)", lambda: (
            validation.covariance("P_ego", P, m.n_ego, n), validation.covariance("V", V, m.n_noise, n)), n),
    }
    run_cases(methods | parts, settings.repeats, settings.min_time)

    # sanity check: analytic vs numerical Jacobians and covariances on the numdiff subset
    ours = egotrack_step(m, xr_nd, xe_nd, DT, P, V)
    theirs = numdiff_step(m, xr_nd, xe_nd, DT, P, V)
    names = ("F", "A", "B", "G", "Q_in", "Q_proc")
    diff = {k: float(np.max(np.abs(a - b))) for k, a, b in zip(names, ours, theirs, strict=True)}
    scale = {k: float(np.max(np.abs(a))) for k, a in zip(names, ours, strict=True)}

    def figures(case: Case) -> dict:
        per_best, per_median = case.best() / case.units, case.median() / case.units
        return {"label": case.label.strip(), "targets_timed": case.units, "extrapolated": case.units < n,
                "calls_per_sample": case.number, "best_s_per_call": case.best(), "median_s_per_call": case.median(),
                "best_s_per_target_step": per_best, "median_s_per_target_step": per_median,
                "target_steps_per_s": 1.0 / per_best}

    ego = methods["egotrack"].best() / n
    return {
        "n": n,
        "methods": {k: figures(c) for k, c in methods.items()},
        "breakdown": {k: figures(c) for k, c in parts.items()},
        "speedup_vs_loop": methods["loop"].best() / n_loop / ego,
        "speedup_vs_numdiff": methods["numdiff"].best() / n_nd / ego,
        "numba_speedup_vs_numpy": (methods["numpy"].best() / n) / ego,
        "max_abs_diff_vs_numdiff": diff,
        "max_abs_value": scale,
    }


# --- reporting ----------------------------------------------------------------------------------


def generated_code_stats(m) -> dict | None:
    """Lines and array operations of the generated ``linearize`` (read from the disk cache)."""
    folder = cache_dir()
    path = folder / f"{m.dynamics.key(m.variant)}.py" if folder is not None else None
    if path is None or not path.is_file():
        return None
    tree = ast.parse(path.read_text(encoding="utf-8"))
    fn = next(f for f in tree.body if isinstance(f, ast.FunctionDef) and f.name == "linearize")
    nodes = list(ast.walk(fn))
    arith = sum(isinstance(x, ast.BinOp | ast.UnaryOp) and not all(
        isinstance(c, ast.Constant) for c in ast.iter_child_nodes(x) if isinstance(c, ast.expr)) for x in nodes)
    calls = [x.func.attr for x in nodes if isinstance(x, ast.Call) and isinstance(x.func, ast.Attribute)]
    stores = sum(isinstance(s, ast.Assign) and isinstance(s.targets[0], ast.Subscript) for s in fn.body)
    trig = sum(c in ("cos", "sin") for c in calls)
    return {"statements": len(fn.body), "arithmetic_ops": arith, "cos_sin_calls": trig,
            "other_calls": len(calls) - trig, "column_stores": stores}


def report(results: list[dict], settings: Settings, stats: dict | None, m) -> None:
    print(f"egotrack benchmark: model {m.name} ({m.variant.name}), dt = {DT} s, "
          f"state {', '.join(m.state_names)}")
    print("one target-step = F + A, B, G + Q_in = B P_ego Bᵀ + Q_proc = G V Gᵀ")
    print(f"timing: time.perf_counter, best of {settings.repeats} interleaved repeats (median in --json), "
          f"each sample >= {settings.min_time * 1e3:.0f} ms of calls")
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}, "
          f"{os.cpu_count()} CPUs")
    if stats:
        print(f"generated linearize: {stats['statements']} statements, ~{stats['arithmetic_ops']} array "
              f"arithmetic ops, {stats['cos_sin_calls']} cos/sin, {stats['column_stores']} column stores")
    print("egotrack batched = public m.linearize (validates x_rel, x_ego, dt) + matmul covariances; "
          "P_ego/V PSD validation skipped")
    print("* = timed on the first targets only, per target-step extrapolated")
    for r in results:
        n = r["n"]
        print(f"\nN = {n}")
        print(f"  {'method':<40}{'timed':>7}{'per call':>11}{'µs/target-step':>16}{'target-steps/s':>16}{'share':>6}")
        total = sum(b["best_s_per_call"] for b in r["breakdown"].values())
        for key, f in (*r["methods"].items(), *r["breakdown"].items()):
            label, share = f["label"], ""
            if key in r["breakdown"]:
                if key == "validate_inputs":
                    print("  breakdown of the validated batched path (parts timed alone, "
                          f"sum {fmt_time(total).strip()}):")
                label, share = f"  {label}", f"{f['best_s_per_call'] / total:6.0%}"
            star = "*" if f["extrapolated"] else " "
            print(f"  {label:<40}{f['targets_timed']:>6}{star}{fmt_time(f['best_s_per_call']):>11}"
                  f"{f['best_s_per_target_step'] * 1e6:>16.3f}{fmt_rate(f['target_steps_per_s']):>16}{share}")
        d, s = r["max_abs_diff_vs_numdiff"], r["max_abs_value"]
        keys = ("A", "B", "G", "Q_in", "Q_proc")
        print(f"  analytic vs numerical ({r['methods']['numdiff']['targets_timed']} targets), max |diff|: "
              + ", ".join(f"{k} {d[k]:.1e}" for k in keys))
        print("    relative to the largest entry: " + ", ".join(f"{k} {d[k] / s[k]:.1e}" for k in keys))
    print("\nspeed-up of egotrack batched per target-step, measured in the same run (the headline):")
    print(f"  {'N':>7}{'vs per-target loop':>20}{'vs numerical diff.':>20}")
    for r in results:
        print(f"  {r['n']:>7}{r['speedup_vs_loop']:>19.1f}x{r['speedup_vs_numdiff']:>19.1f}x")
    print("\nbackends, same run: numba (the default, the rows above) against EGOTRACK_BACKEND=numpy:")
    print(f"  {'N':>7}{'numba vs numpy backend':>24}{'numpy target-steps/s':>22}")
    for r in results:
        rate = r["methods"]["numpy"]["target_steps_per_s"]
        print(f"  {r['n']:>7}{r['numba_speedup_vs_numpy']:>23.1f}x{fmt_rate(rate):>22}")
    one = next((r for r in results if r["n"] == 1), None)
    if one:
        mm = one["methods"]
        print(f"\nN = 1, µs per call: egotrack batched {mm['egotrack']['best_s_per_call'] * 1e6:.0f}, "
              f"+ covariance validation {mm['checked']['best_s_per_call'] * 1e6:.0f}, "
              f"m.noise_covariances {mm['noise_cov']['best_s_per_call'] * 1e6:.0f}, "
              f"generated linearize alone {one['breakdown']['generated']['best_s_per_call'] * 1e6:.0f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, skip N = 1e5 (a few seconds)")
    parser.add_argument("--json", metavar="FILE", help="write all figures to FILE")
    args = parser.parse_args(argv)
    settings = QUICK if args.quick else FULL

    m = et.relative_model(MODEL, backend="numba")
    rng = np.random.default_rng(SEED)
    P, V = make_covariances(rng)
    x_rel, x_ego = make_inputs(rng, 4)  # warm-up: builds or loads the generated code
    egotrack_step_checked(m, x_rel, x_ego, DT, P, V)
    numdiff_step(m, x_rel, x_ego, DT, P, V)

    m_numpy = et.relative_model(MODEL, backend="numpy")
    egotrack_step(m_numpy, x_rel, x_ego, DT, P, V)
    t0 = time.perf_counter()
    results = [bench_size(m, n, settings, rng, P, V, m_numpy) for n in settings.sizes]
    stats = generated_code_stats(m)
    report(results, settings, stats, m)
    print(f"\n(benchmark wall time {time.perf_counter() - t0:.0f} s)")
    if args.json:
        doc = {"model": MODEL, "variant": m.variant.name, "dt": DT, "seed": SEED, "settings": asdict(settings),
               "statistic": "best of repeats (median also given)", "python": platform.python_version(),
               "numpy": np.__version__, "machine": platform.machine(), "cpus": os.cpu_count(),
               "argv": sys.argv[1:], "generated_linearize": stats, "results": results}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
