"""Benchmark: one IMM step (mixing, two mode filters' predict + update, mode probabilities and
combination) per track, egotrack against FilterPy's IMMEstimator.

The task, the same for every method: two white-noise-jerk modes (jerk variance 0.5 and 200 m²/s⁶
per axis, held over the step), Markov matrix [[0.95, 0.05], [0.05, 0.95]], a 2-D position
measurement of σ = 0.2 m, Δt = 0.1 s. egotrack runs it as an IMM of two model-B EKFs with the
ego at rest (then model B is exactly the jerk chain in the ego's axes; tests/test_imm.py holds
it to a NumPy Kalman filter), so its IMM does what it does in the study — state conversions
between the modes (here identities), mixing, the fused EKF kernels, the combination — on a
task FilterPy can run too.

Methods, timed in the same run on the same measurements:

* ``egotrack`` (numba backend): ``InteractingMultipleModel.step`` for all N tracks per step;
  moment matching (``filters/_moment_match.py``) and the update's mixture step (mode
  probabilities, predictive measurement, NIS: ``filters/_imm_update.py``) compiled.
* ``egotrack, NumPy mixture steps``: the same IMM with ``imm.compiled = False`` (the NumPy form
  of mixing, combination and the mixture step, what the numba backend ran before 2026-12-20; the
  JSON keeps its key ``numpy_matching_speedup_vs_filterpy``).
* ``egotrack numpy backend``: ``EGOTRACK_BACKEND=numpy``'s path (NumPy kernels and matching).
* ``FilterPy IMMEstimator``: one estimator of two ``KalmanFilter`` s per track (F, Q, H, R written
  out here), per step ``predict()`` then ``update(z)``; timed on the first tracks only and
  reported per track-step.

A sanity check prints the largest difference of the combined means and mode probabilities
between egotrack and FilterPy after the last step, and the script exits with status 1 where they
differ by more than ``AGREEMENT_RTOL`` of the largest value. The initial states are made and
checked before timing: a timed call is its steps alone. Timing as in ``bench/filter_step.py`` (best
of the repeats, methods interleaved); this machine is noisy, so read the ratios.

Run (from the repository root)::

    python bench/imm_step.py            # about a minute
    python bench/imm_step.py --quick
    python bench/imm_step.py --json out.json
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys

import filterpy
import numpy as np
from filterpy.kalman import IMMEstimator, KalmanFilter

import egotrack as et
from _harness import Case, fmt_rate, run_cases
from egotrack import sensors
from egotrack.filters import Gaussian, relative_ekf
from egotrack.filters.imm import InteractingMultipleModel

DT = 0.1
SEED = 20261220
Q_LEVELS = (0.5, 200.0)
MARKOV = np.array([[0.95, 0.05], [0.05, 0.95]])
MU0 = np.array([0.5, 0.5])
SIGMA = 0.2
#: The sanity check's tolerance, relative to the largest |mean| (measured: 5e-14 in means, 2e-14 in μ).
AGREEMENT_RTOL = 1e-9
P0 = np.diag([0.2, 0.2, 2.0, 2.0, 1.0, 1.0]) ** 2
EGO_AT_REST = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0])  # (x, y, psi, psi_dot, v, a): standing still


def wnj_matrices(q: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of the jerk chain, states (x, y, x_dot, y_dot, x_ddot, y_ddot), written out."""
    f1 = np.array([[1, DT, DT**2 / 2], [0, 1, DT], [0, 0, 1]])
    g = np.array([DT**3 / 6, DT**2 / 2, DT])
    return np.kron(f1, np.eye(2)), q * np.kron(np.outer(g, g), np.eye(2))


def egotrack_imm(backend: str) -> tuple[InteractingMultipleModel, object]:
    B = et.relative_model("B", backend=backend)
    modes = [relative_ekf(B, np.diag([q, q, 0.0, 0.0])) for q in Q_LEVELS]
    return InteractingMultipleModel(modes, MARKOV, MU0), sensors.relative_position(B, SIGMA)


def start(imm, x0, n: int) -> tuple:
    """The IMM's initial state of the first n tracks and the ego (at rest; checked, as the ego
    estimator hands it on), made once before timing, as a user's loop makes them once: per call,
    the timed steps alone."""
    pe = Gaussian(np.broadcast_to(EGO_AT_REST, (n, 6)), np.zeros((n, 6, 6))).validated()
    return imm.initial_state(Gaussian(x0[:n], np.broadcast_to(P0, (n, 6, 6))), x_ego=pe.x, P_ego=pe.P), pe


def run_egotrack(imm, sensor, begin: tuple, z, n: int):
    state, pe = begin
    for j in range(1, z.shape[0]):
        state = imm.step(state, DT, z[j, :n], sensor, pe).state
    return state


def filterpy_imms(n: int) -> list[IMMEstimator]:
    out = []
    for _ in range(n):
        kfs = []
        for q in Q_LEVELS:
            f = KalmanFilter(dim_x=6, dim_z=2)
            f.F, f.Q = wnj_matrices(q)
            f.H, f.R = np.eye(2, 6), SIGMA**2 * np.eye(2)
            kfs.append(f)
        out.append(IMMEstimator(kfs, MU0.copy(), MARKOV.copy()))
    return out


def run_filterpy(imms: list[IMMEstimator], x0, z) -> tuple[np.ndarray, np.ndarray]:
    k = z.shape[0]
    for i, imm in enumerate(imms):
        for f in imm.filters:
            f.x, f.P = x0[i][:, None].copy(), P0.copy()
        imm.mu = MU0.copy()
        imm.x, imm.P = x0[i][:, None].copy(), P0.copy()
        imm._compute_mixing_probabilities()
    zc = z[..., None]
    for j in range(1, k):
        for i, imm in enumerate(imms):
            imm.predict()
            imm.update(zc[j, i])
    return np.array([imm.x[:, 0] for imm in imms]), np.array([imm.mu for imm in imms])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps, tracks and repeats")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args(argv)
    sizes, k, repeats, min_time, n_fp = ((1, 100, 1000), 30, 5, 0.15, 40) if not args.quick else \
        ((1, 100, 1000), 10, 3, 0.03, 10)
    rng = np.random.default_rng(SEED)
    n_max = max(sizes)
    x0 = np.array([20.0, -2.0, 5.0, 1.0, 0.5, -0.5]) + rng.normal(size=(n_max, 6)) @ np.linalg.cholesky(P0).T
    F, _ = wnj_matrices(Q_LEVELS[1])
    truth = [x0]
    for _ in range(k - 1):
        truth.append(truth[-1] @ F.T)
    z = np.stack(truth)[..., :2] + rng.normal(size=(k, n_max, 2)) * SIGMA

    imm, sensor = egotrack_imm("numba")
    imm_numpy_match, _ = egotrack_imm("numba")
    imm_numpy_match.compiled = False
    imm_np, sensor_np = egotrack_imm("numpy")
    fps = filterpy_imms(n_fp)

    cases = {"filterpy": Case("FilterPy IMMEstimator", lambda: run_filterpy(fps, x0, z), n_fp * (k - 1))}
    for n in sizes:
        for key, label, f, sen in (("egotrack", "egotrack", imm, sensor),
                                   ("numpy_match", "egotrack, NumPy mixture steps", imm_numpy_match, sensor),
                                   ("numpy", "egotrack numpy backend", imm_np, sensor_np)):
            cases[key, n] = Case(f"{label}, N = {n}", functools.partial(run_egotrack, f, sen, start(f, x0, n), z, n),
                                 n * (k - 1))
    run_cases(cases, repeats, min_time)

    # sanity: the same IMM as FilterPy's
    fp_x, fp_mu = run_filterpy(fps, x0, z)
    st = run_egotrack(imm, sensor, start(imm, x0, n_fp), z, n_fp)
    dx = float(np.max(np.abs(st.x - fp_x)))
    dmu = float(np.max(np.abs(st.mode_probabilities - fp_mu)))
    agree = dx <= AGREEMENT_RTOL * float(np.max(np.abs(fp_x))) and dmu <= AGREEMENT_RTOL

    fp_rate = cases["filterpy"].units / cases["filterpy"].best()
    print(f"IMM step of two white-noise-jerk modes, {k - 1} steps per call; best of {repeats} repeats "
          f"(numpy {np.__version__}, filterpy {filterpy.__version__}, python {platform.python_version()})")
    print(f"  {'method':<48}{'track-steps/s':>16}{'vs FilterPy':>14}")
    print(f"  {cases['filterpy'].label:<48}{fmt_rate(fp_rate):>16}{1.0:>13.2f}x")
    out = {"filterpy_track_steps_per_s": fp_rate, "speedup_vs_filterpy": {}, "numpy_matching_speedup_vs_filterpy": {},
           "numpy_backend_speedup_vs_filterpy": {}, "max_abs_mean_difference_vs_filterpy": dx,
           "max_abs_mode_probability_difference_vs_filterpy": dmu, "agreement_rtol": AGREEMENT_RTOL,
           "agrees_with_filterpy": agree, "steps": k - 1, "track_steps_per_s": {},
           "settings": {"quick": args.quick, "sizes": sizes, "repeats": repeats, "min_time_s": min_time,
                        "filterpy_tracks": n_fp}, "statistic": "best of repeats",
           "python": platform.python_version(), "numpy": np.__version__, "filterpy": filterpy.__version__,
           "machine": platform.machine(), "cpus": os.cpu_count()}
    for n in sizes:
        for key, field in (("egotrack", "speedup_vs_filterpy"), ("numpy_match", "numpy_matching_speedup_vs_filterpy"),
                           ("numpy", "numpy_backend_speedup_vs_filterpy")):
            c = cases[key, n]
            rate = c.units / c.best()
            out[field][str(n)] = rate / fp_rate
            out["track_steps_per_s"].setdefault(key, {})[str(n)] = rate
            print(f"  {c.label:<48}{fmt_rate(rate):>16}{rate / fp_rate:>13.2f}x")
    print(f"  sanity: egotrack against FilterPy after the last step, {n_fp} tracks: max |Δx| {dx:.2e}, "
          f"max |Δμ| {dmu:.2e}: {'agree' if agree else 'DISAGREE'} to {AGREEMENT_RTOL:.0e} of the largest value")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=2)
    return 0 if agree else 1  # a peer that computes something else voids the ratios


if __name__ == "__main__":
    sys.exit(main())
