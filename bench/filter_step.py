"""Benchmark: one Kalman filter step (predict + update) per track, egotrack against FilterPy and Stone Soup.

What one *track-step* is: the time update over dt = 0.04 s and the measurement update with one
2-D position measurement, for one track, in the 6-state white-noise-jerk (constant acceleration)
model, state (x, y, x_dot, y_dot, x_ddot, y_ddot) — note the interleaved order — with noise
(jerk_x, jerk_y) of covariance V = q I held constant over the step (the discrete-time counterpart):
F is the exact polynomial transition, Q = G V Gᵀ with G = dF/dν, per axis (dt³/6, dt²/2, dt).

Methods, all timed in the same run on the same pre-generated data (N random tracks, K steps,
measurements drawn once and shared), all with the Joseph-form covariance update:

* ``egotrack batched``: ``global_ekf(WHITE_NOISE_JERK, V)`` and a ``compile_sensor`` position
  sensor; per step one ``ekf.predict`` and one ``ekf.update`` call for all N tracks (each call
  validates its inputs, covariances included, and the update also returns innovations, S, NIS and
  the log-likelihood). Timed at N = 1, 100, 1000, 10⁴.
* ``FilterPy KalmanFilter`` / ``ExtendedKalmanFilter``: one filter object per track (built before
  timing, state reset inside the timed call), per step ``predict()`` then ``update(z)``
  (``update(z, HJacobian, Hx)`` for the EKF). Both use the Joseph form.
* ``Stone Soup Kalman`` / ``Extended Kalman``: ``KalmanPredictor``/``KalmanUpdater`` and
  ``ExtendedKalmanPredictor``/``ExtendedKalmanUpdater`` with ``use_joseph_cov=True``; the
  transition model is a small ``LinearGaussianTransitionModel`` subclass returning the same F and
  Q (cached per time interval: Stone Soup's own ``ConstantAcceleration`` has a different Q), the
  measurement model ``LinearGaussian``. Per step a ``Detection``, a prediction, a
  ``SingleHypothesis`` and an update are built, as a Stone Soup user does.
* ``NumPy loop``: the textbook equations on (6,), (6, 6) arrays, one track at a time.
* ``NumPy batched (reference)``: the same equations hand-vectorised over N with no validation,
  NIS or likelihood: roughly the floor for batched NumPy on (N, 6, 6) stacks.

The one-track-at-a-time methods do not depend on N: they are timed once, on the first tracks
only (a per-method cap), and reported per track-step. Then model C (``et.relative_model("C")``,
relative CTRA target with a CTRA ego input and its covariance P_ego, relative-position sensor)
runs through egotrack alone at the same N values. A breakdown splits one egotrack step
(predict + update) into state validation, the other input checks, the generated code, and the
NumPy linear algebra, each part timed alone. A sanity check prints the largest difference of F
and Q against egotrack's, and of the final means and covariances of every method against egotrack.

Timing: ``time.perf_counter``; each sample runs a method enough times to last a minimum time;
the methods are interleaved within each repeat and the *best* sample of the repeats is reported
(the median is in the JSON). This machine is noisy, so read the ratios, not the absolute times.

Run (from the repository root)::

    python bench/filter_step.py            # full (about 1.5 minutes)
    python bench/filter_step.py --quick    # fewer steps, tracks and repeats (about 15 s)
    python bench/filter_step.py --json out.json
"""

from __future__ import annotations

import argparse
import datetime
import functools
import json
import os
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import filterpy
import numpy as np
import stonesoup
from filterpy.kalman import ExtendedKalmanFilter as FilterPyEKF
from filterpy.kalman import KalmanFilter as FilterPyKF
from stonesoup.models.base import TimeVariantModel
from stonesoup.models.measurement.linear import LinearGaussian
from stonesoup.models.transition.linear import LinearGaussianTransitionModel
from stonesoup.predictor.kalman import ExtendedKalmanPredictor, KalmanPredictor
from stonesoup.types.detection import Detection
from stonesoup.types.hypothesis import SingleHypothesis
from stonesoup.types.state import GaussianState
from stonesoup.updater.kalman import ExtendedKalmanUpdater, KalmanUpdater

import egotrack as et
from _harness import Case, fmt_rate, fmt_time, run_cases
from egotrack import sensors
from egotrack import validation as check
from egotrack.compiled.global_model import GlobalTransition
from egotrack.filters import Gaussian, global_ekf, relative_ekf
from egotrack.filters import core as ekf_core
from egotrack.sensors import compile_sensor
from egotrack.symbolic.models import WHITE_NOISE_JERK

DT = 0.04
SEED = 20240614
Q_JERK = 50.0  # jerk noise variance per axis (m²/s⁶)
SIGMA_POS = 0.3  # position measurement noise (m)
P0 = np.diag([1.0, 1.0, 2.0, 2.0, 1.0, 1.0]) ** 2  # initial estimate covariance (WNJ)
# model C: target (x, y, psi, psi_dot, v, a) relative to a CTRA ego
V_C = np.diag([0.3, 4.0, 1.0, 25.0])  # target yaw acc., jerk; ego yaw acc., jerk (the paper's CTRA noise)
P_EGO = np.diag([0.0, 0.0, 1e-4, 0.01**2, 0.1**2, 0.2**2])
P0_C = np.diag([0.3, 0.3, 0.05, 0.05, 0.5, 0.5]) ** 2


@dataclass(frozen=True)
class Settings:
    sizes: tuple[int, ...]
    steps: int  # K: predict + update steps per track in one timed call
    repeats: int
    min_time: float  # seconds per sample (calls are repeated until a sample lasts this long)
    filterpy_tracks: int  # tracks timed one at a time (FilterPy, NumPy loop)
    stonesoup_tracks: int  # tracks timed one at a time (Stone Soup)


FULL = Settings(sizes=(1, 100, 1000, 10_000), steps=50, repeats=5, min_time=0.15, filterpy_tracks=200,
                stonesoup_tracks=20)
QUICK = Settings(sizes=(1, 100, 1000, 10_000), steps=10, repeats=3, min_time=0.02, filterpy_tracks=30,
                 stonesoup_tracks=4)


# --- the model, written out for the peers -------------------------------------------------------


def wnj_matrices(dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F (6, 6), G (6, 2) and Q = G V Gᵀ of the white-noise-jerk model, interleaved state order."""
    f1 = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    g1 = np.array([dt**3 / 6, dt**2 / 2, dt])
    F = np.kron(f1, np.eye(2))  # (x, y, x_dot, y_dot, x_ddot, y_ddot)
    G = np.kron(g1[:, None], np.eye(2))
    return F, G, G @ (Q_JERK * np.eye(2)) @ G.T


H_POS = np.eye(2, 6)
R_POS = SIGMA_POS**2 * np.eye(2)


class WhiteNoiseJerk(LinearGaussianTransitionModel, TimeVariantModel):
    """Stone Soup transition model with the same F and Q as egotrack's (cached per interval)."""

    @property
    def ndim_state(self) -> int:
        return 6

    @staticmethod
    @functools.lru_cache(maxsize=16)
    def _matrices(seconds: float) -> tuple[np.ndarray, np.ndarray]:
        F, _, Q = wnj_matrices(seconds)
        return F, Q

    def matrix(self, time_interval, **kwargs):
        return self._matrices(time_interval.total_seconds())[0]

    def covar(self, time_interval, **kwargs):
        return self._matrices(time_interval.total_seconds())[1]


# --- data ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Data:
    x0: np.ndarray  # (N, 6) initial estimates
    P0: np.ndarray  # (N, 6, 6)
    z: np.ndarray  # (K + 1, N, 2); z[k] is used in step k = 1 .. K


def make_wnj_data(rng: np.random.Generator, n: int, k: int) -> Data:
    F, G, _ = wnj_matrices(DT)
    x = np.column_stack([rng.uniform(-100, 100, (n, 2)), rng.normal(0, 10, (n, 2)), rng.normal(0, 1, (n, 2))])
    x0 = x + rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0).T
    z = np.full((k + 1, n, 2), np.nan)
    for j in range(1, k + 1):
        x = x @ F.T + rng.normal(0, np.sqrt(Q_JERK), (n, 2)) @ G.T
        z[j] = x[:, :2] + rng.normal(0, SIGMA_POS, (n, 2))
    return Data(x0, np.broadcast_to(P0, (n, 6, 6)).copy(), z)


@dataclass(frozen=True)
class DataC:
    x0: np.ndarray  # (N, 6)
    P0: np.ndarray  # (N, 6, 6)
    z: np.ndarray  # (K + 1, N, 2)
    ego: np.ndarray  # (K + 1, 6): one ego for every target


def make_c_data(m, rng: np.random.Generator, n: int, k: int) -> DataC:
    """One CTRA ego trajectory; targets from model C's own transition with the ego's noise shared."""
    ctra = GlobalTransition("ctra")
    ego = [np.array([[0.0, 0.0, 0.3, 0.05, 20.0, 0.5]])]
    rel = np.column_stack([rng.uniform(15, 50, n), rng.uniform(-8, 8, n), rng.uniform(-0.3, 0.3, n),
                           rng.uniform(-0.2, 0.2, n), rng.uniform(12, 25, n), rng.uniform(-1, 1, n)])
    x0 = rel + rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0_C).T
    z = np.full((k + 1, n, 2), np.nan)
    for j in range(1, k + 1):
        nu_e = rng.multivariate_normal(np.zeros(2), V_C[2:, 2:], 1)
        nu_t = rng.multivariate_normal(np.zeros(2), V_C[:2, :2], n)
        rel = m.transition(rel, np.broadcast_to(ego[-1], (n, 6)), DT, np.column_stack([nu_t, np.repeat(nu_e, n, 0)]))
        ego.append(ctra.transition(ego[-1], DT, nu_e))
        z[j] = rel[:, :2] + rng.normal(0, SIGMA_POS, (n, 2))
    return DataC(x0, np.broadcast_to(P0_C, (n, 6, 6)).copy(), z, np.concatenate(ego))


# --- the methods: each runs K steps over the first n tracks and returns the final (x, P) ---------


def run_egotrack(ekf, sensor, data: Data, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    state = Gaussian(data.x0[:n], data.P0[:n])
    z = data.z[:, :n]
    for j in range(1, k + 1):
        state = ekf.update(ekf.predict(state, DT), z[j], sensor).state
    return state.x, state.P


def run_egotrack_c(ekf, sensor, data: DataC, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    state = Gaussian(data.x0[:n], data.P0[:n])
    z = data.z[:, :n]
    egos = [np.broadcast_to(e, (n, 6)) for e in data.ego]
    for j in range(1, k + 1):
        state = ekf.update(ekf.predict(state, DT, egos[j - 1], P_EGO), z[j], sensor).state
    return state.x, state.P


def run_numpy_batched(data: Data, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The textbook equations vectorised over n tracks (no checks, no NIS/likelihood)."""
    F, _, Q = wnj_matrices(DT)
    H, R, I = H_POS, R_POS, np.eye(6)
    x, P, z = data.x0[:n], data.P0[:n], data.z[:, :n]
    for j in range(1, k + 1):
        x = x @ F.T
        P = F @ P @ F.T + Q
        HP = H @ P
        S = HP @ H.T + R
        K = np.swapaxes(np.linalg.solve(S, HP), 1, 2)
        x = x + np.einsum("nij,nj->ni", K, z[j] - x @ H.T)
        I_KH = I - K @ H
        P = I_KH @ P @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
    return x, P


def run_numpy_loop(data: Data, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    F, _, Q = wnj_matrices(DT)
    H, R, I = H_POS, R_POS, np.eye(6)
    xs, Ps = [data.x0[i].copy() for i in range(n)], [data.P0[i].copy() for i in range(n)]
    for j in range(1, k + 1):
        zj = data.z[j]
        for i in range(n):
            x, P = xs[i], Ps[i]
            x = F @ x
            P = F @ P @ F.T + Q
            S = H @ P @ H.T + R
            K = P @ H.T @ np.linalg.inv(S)
            x = x + K @ (zj[i] - H @ x)
            I_KH = I - K @ H
            xs[i], Ps[i] = x, I_KH @ P @ I_KH.T + K @ R @ K.T
    return np.array(xs), np.array(Ps)


def filterpy_filters(kind: str, n: int) -> list:
    F, _, Q = wnj_matrices(DT)
    out = []
    for _ in range(n):
        f = FilterPyKF(dim_x=6, dim_z=2) if kind == "kf" else FilterPyEKF(dim_x=6, dim_z=2)
        f.F, f.Q, f.R = F.copy(), Q.copy(), R_POS.copy()
        if kind == "kf":
            f.H = H_POS.copy()
        out.append(f)
    return out


def _hx(x):
    return H_POS @ x


def _h_jacobian(x):
    return H_POS


def run_filterpy(filters: list, kind: str, data: Data, k: int) -> tuple[np.ndarray, np.ndarray]:
    n = len(filters)
    for i, f in enumerate(filters):
        f.x, f.P = data.x0[i][:, None].copy(), data.P0[i].copy()
    zc = data.z[..., None]  # (K + 1, N, 2, 1) column vectors
    if kind == "kf":
        for j in range(1, k + 1):
            zj = zc[j]
            for i in range(n):
                f = filters[i]
                f.predict()
                f.update(zj[i])
    else:
        for j in range(1, k + 1):
            zj = zc[j]
            for i in range(n):
                f = filters[i]
                f.predict()
                f.update(zj[i], _h_jacobian, _hx)
    return np.array([f.x[:, 0] for f in filters]), np.array([f.P for f in filters])


@dataclass(frozen=True)
class StoneSoup:
    predictor: object
    updater: object
    measurement_model: object
    times: list  # datetime per step


def stonesoup_setup(kind: str, k: int) -> StoneSoup:
    transition = WhiteNoiseJerk()
    mm = LinearGaussian(ndim_state=6, mapping=(0, 1), noise_covar=R_POS.copy())
    if kind == "kf":
        pred, upd = KalmanPredictor(transition), KalmanUpdater(mm, use_joseph_cov=True)
    else:
        pred, upd = ExtendedKalmanPredictor(transition), ExtendedKalmanUpdater(mm, use_joseph_cov=True)
    start = datetime.datetime(2024, 6, 14, 12, 0, 0)
    return StoneSoup(pred, upd, mm, [start + datetime.timedelta(seconds=DT * j) for j in range(k + 1)])


def run_stonesoup(ss: StoneSoup, data: Data, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    t0 = ss.times[0]
    tracks = [GaussianState(data.x0[i][:, None].copy(), data.P0[i].copy(), timestamp=t0) for i in range(n)]
    zc = data.z[..., None]
    predict, update, mm = ss.predictor.predict, ss.updater.update, ss.measurement_model
    for j in range(1, k + 1):
        t, zj = ss.times[j], zc[j]
        for i in range(n):
            detection = Detection(zj[i], timestamp=t, measurement_model=mm)
            prediction = predict(tracks[i], timestamp=t)
            tracks[i] = update(SingleHypothesis(prediction, detection))
    return (np.array([np.asarray(s.state_vector, dtype=float)[:, 0] for s in tracks]),
            np.array([np.asarray(s.covar, dtype=float) for s in tracks]))


# --- breakdown of one egotrack step -------------------------------------------------------------


def breakdown_parts(ekf, sensor, data: Data, n: int) -> tuple[dict[str, Callable[[], object]], set[str]]:
    """Callables for the parts of one ``ekf.predict`` + ``ekf.update`` at N = n, each alone.

    Mirrors ``ExtendedKalmanFilter.predict``/``update`` and ``GlobalProcess.terms``; keys in the
    returned set are sub-parts of another row (not added to the sum)."""
    state = Gaussian(data.x0[:n].copy(), data.P0[:n].copy())
    z = data.z[1, :n].copy()
    h = np.full(n, DT)
    lin = ekf.process.transition.kernels.linearize
    V = ekf.process.V
    F, A, G = lin(state.x, h)
    Q = G @ V @ np.swapaxes(G, 1, 2)
    prior = ekf_core.predict(F, A, state.P, Q)
    aux0 = np.zeros((n, 0))
    zp, H, _ = sensor.kernel(prior.x, aux0)
    R = np.broadcast_to(sensor.R, (n, 2, 2))
    mask = np.ones(n, dtype=bool)
    S = ekf_core.symmetric(H @ prior.P @ np.swapaxes(H, 1, 2) + R)
    HP = H @ prior.P
    innov = z - zp

    def validate_states():
        ekf.check_state(state)
        ekf.check_state(prior)

    def other_checks():
        hh = check.steps("dt", DT, n)  # predict
        check.batch("x", state.x, 6)  # GlobalTransition.linearize, again
        check.steps("dt", hh, n)
        m = np.ones(n, dtype=bool)  # update: mask, z, sensor inputs
        z_arr = np.asarray(z, dtype=float)
        np.all(np.isfinite(z_arr[m]))
        np.where(m[:, None], z_arr, 0.0)
        sensor._inputs(prior.x, None)
        np.broadcast_to(sensor.R, (n, 2, 2))

    def generated():
        lin(state.x, h)
        sensor.kernel(prior.x, aux0)

    def predict_linalg():
        ekf_core.predict(F, A, state.P, G @ V @ np.swapaxes(G, 1, 2))

    def update_linalg():
        ekf_core.update(prior, z, zp, H, R, mask)

    def choleskys():
        np.linalg.cholesky(state.P)
        np.linalg.cholesky(prior.P)

    def solves():
        np.linalg.solve(S, HP)
        np.linalg.solve(S, innov[:, :, None])
        np.linalg.slogdet(S)

    parts = {
        "validate_states": validate_states,
        "choleskys": choleskys,
        "other_checks": other_checks,
        "generated": generated,
        "predict_linalg": predict_linalg,
        "update_linalg": update_linalg,
        "solves": solves,
    }
    return parts, {"choleskys", "solves"}


BREAKDOWN_LABELS = {
    "validate_states": "state validation (check_state ×2)",
    "choleskys": "  of which 2 linalg.cholesky",
    "other_checks": "other input checks (dt ×2, x ×2, z, mask)",
    "generated": "generated code (linearize + sensor)",
    "predict_linalg": "core.predict + G V Gᵀ",
    "update_linalg": "core.update (gain, Joseph, NIS, loglik)",
    "solves": "  of which 2 linalg.solve + slogdet",
}


# --- timing -------------------------------------------------------------------------------------


def figures(case: Case, extrapolated: bool = False) -> dict:
    per_best, per_median = case.best() / case.units, case.median() / case.units
    return {"label": case.label.strip(), "track_steps_per_call": case.units, "extrapolated": extrapolated,
            "calls_per_sample": case.number, "best_s_per_call": case.best(), "median_s_per_call": case.median(),
            "best_s_per_track_step": per_best, "median_s_per_track_step": per_median,
            "track_steps_per_s": 1.0 / per_best}


# --- the run ------------------------------------------------------------------------------------


def max_abs(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def bench(settings: Settings) -> dict:
    rng = np.random.default_rng(SEED)
    k, n_max = settings.steps, max(settings.sizes)
    n_fp, n_ss = min(n_max, settings.filterpy_tracks), min(n_max, settings.stonesoup_tracks)

    # egotrack: WNJ global EKF, position sensor
    ekf = global_ekf(WHITE_NOISE_JERK, V=Q_JERK * np.eye(2))
    x_syms, _ = WHITE_NOISE_JERK.symbols()
    sensor = compile_sensor("position", ("x", "y"), [x_syms[0], x_syms[1]], list(x_syms), [], R_POS)
    # model C
    m_c = et.relative_model("C")
    sensor_c = sensors.relative_position(m_c, SIGMA_POS)
    ekf_c = relative_ekf(m_c, V_C)

    # the optional numba backend: generated code and EKF equations compiled (same data, same sensors)
    try:
        ekf_nb = global_ekf(WHITE_NOISE_JERK, V=Q_JERK * np.eye(2), backend="numba")
        ekf_c_nb = relative_ekf(et.relative_model("C", backend="numba"), V_C)
    except et.ModelError:
        ekf_nb = ekf_c_nb = None

    data = make_wnj_data(rng, n_max, k)
    data_c = make_c_data(m_c, rng, n_max, k)

    # same matrices?
    F, _, Q = wnj_matrices(DT)
    F_mean, A_ego, Q_ego = ekf.process.terms(data.x0[:8], np.full(8, DT))
    matrices = {"F": max_abs(A_ego, F), "Q": max_abs(Q_ego, Q), "F_mean": max_abs(F_mean, data.x0[:8] @ F.T),
                "max_abs_Q": float(np.max(np.abs(Q)))}

    fp = {kind: filterpy_filters(kind, n_fp) for kind in ("kf", "ekf")}
    ss = {kind: stonesoup_setup(kind, k) for kind in ("kf", "ekf")}

    peers = {
        "filterpy_kf": Case("FilterPy KalmanFilter", lambda: run_filterpy(fp["kf"], "kf", data, k), n_fp * k),
        "filterpy_ekf": Case("FilterPy ExtendedKalmanFilter", lambda: run_filterpy(fp["ekf"], "ekf", data, k),
                             n_fp * k),
        "stonesoup_kf": Case("Stone Soup Kalman", lambda: run_stonesoup(ss["kf"], data, n_ss, k), n_ss * k),
        "stonesoup_ekf": Case("Stone Soup Extended Kalman", lambda: run_stonesoup(ss["ekf"], data, n_ss, k),
                              n_ss * k),
        "numpy_loop": Case("NumPy loop", lambda: run_numpy_loop(data, n_fp, k), n_fp * k),
    }
    ego_cases, ref_cases, c_cases, parts_cases, sub_parts = {}, {}, {}, {}, set()
    nb_cases, nb_c_cases = {}, {}
    for n in settings.sizes:
        ego_cases[n] = Case(f"egotrack batched, N = {n}", functools.partial(run_egotrack, ekf, sensor, data, n, k),
                            n * k)
        ref_cases[n] = Case(f"NumPy batched, N = {n}", functools.partial(run_numpy_batched, data, n, k), n * k)
        c_cases[n] = Case(f"egotrack model C, N = {n}",
                          functools.partial(run_egotrack_c, ekf_c, sensor_c, data_c, n, k), n * k)
        if ekf_nb is not None:
            nb_cases[n] = Case(f"egotrack numba backend, N = {n}",
                               functools.partial(run_egotrack, ekf_nb, sensor, data, n, k), n * k)
            nb_c_cases[n] = Case(f"egotrack numba backend, model C, N = {n}",
                                 functools.partial(run_egotrack_c, ekf_c_nb, sensor_c, data_c, n, k), n * k)
        try:  # private names: if they have moved, skip the breakdown rather than the benchmark
            fns, subs = breakdown_parts(ekf, sensor, data, n)
            for fn in fns.values():
                fn()
        except (AttributeError, TypeError, ValueError) as exc:
            print(f"(breakdown skipped: egotrack internals changed: {type(exc).__name__}: {exc})")
            fns, subs = {}, set()
        for key, fn in fns.items():
            parts_cases[n, key] = Case(BREAKDOWN_LABELS[key], fn, n)
        sub_parts |= subs
    # one step (predict + update) alone, for the breakdown's total
    step_cases = {n: Case("one step (predict + update)", functools.partial(run_egotrack, ekf, sensor, data, n, 1), n)
                  for n in settings.sizes}

    cases = {**peers, **{("ego", n): c for n, c in ego_cases.items()}, **{("ref", n): c for n, c in ref_cases.items()},
             **{("c", n): c for n, c in c_cases.items()}, **{("step", n): c for n, c in step_cases.items()},
             **{("nb", n): c for n, c in nb_cases.items()}, **{("nbc", n): c for n, c in nb_c_cases.items()},
             **parts_cases}
    run_cases(cases, settings.repeats, settings.min_time, collect=True)  # gc between repeats: Stone Soup's objects

    # sanity check: final estimates after K steps vs egotrack on the same tracks
    x_ego, P_ego = run_egotrack(ekf, sensor, data, n_max, k)
    if ekf_nb is not None:
        x_nb, P_nb = run_egotrack(ekf_nb, sensor, data, n_max, k)
        numba_agreement = {"x": max_abs(x_nb, x_ego), "P": max_abs(P_nb, P_ego)}
    else:
        numba_agreement = None
    finals = {
        "filterpy_kf": (run_filterpy(fp["kf"], "kf", data, k), n_fp),
        "filterpy_ekf": (run_filterpy(fp["ekf"], "ekf", data, k), n_fp),
        "stonesoup_kf": (run_stonesoup(ss["kf"], data, n_ss, k), n_ss),
        "stonesoup_ekf": (run_stonesoup(ss["ekf"], data, n_ss, k), n_ss),
        "numpy_loop": (run_numpy_loop(data, n_fp, k), n_fp),
        "numpy_batched": (run_numpy_batched(data, n_max, k), n_max),
    }
    agreement = {key: {"tracks": n, "x": max_abs(x, x_ego[:n]), "P": max_abs(P, P_ego[:n])}
                 for key, ((x, P), n) in finals.items()}
    scale = {"x": float(np.max(np.abs(x_ego))), "P": float(np.max(np.abs(P_ego)))}

    fp_rate = 1.0 / (peers["filterpy_kf"].best() / peers["filterpy_kf"].units)
    per_n = {}
    for n in settings.sizes:
        ego, ref, cc, step = ego_cases[n], ref_cases[n], c_cases[n], step_cases[n]
        parts = {key: figures(parts_cases[n, key]) for key in BREAKDOWN_LABELS if (n, key) in parts_cases}
        per_n[str(n)] = {
            "n": n,
            "egotrack": figures(ego),
            "numpy_batched": figures(ref),
            "model_c": figures(cc),
            "one_step": figures(step),
            "breakdown": parts,
            "breakdown_sub_parts": sorted(sub_parts),
            "speedup_vs_filterpy": figures(ego)["track_steps_per_s"] / fp_rate,
            "model_c_speedup_vs_filterpy": figures(cc)["track_steps_per_s"] / fp_rate,
            "numpy_batched_speedup_vs_filterpy": figures(ref)["track_steps_per_s"] / fp_rate,
        }
        if n in nb_cases:
            per_n[str(n)]["numba"] = figures(nb_cases[n])
            per_n[str(n)]["numba_model_c"] = figures(nb_c_cases[n])
            per_n[str(n)]["numba_speedup_vs_filterpy"] = figures(nb_cases[n])["track_steps_per_s"] / fp_rate
            per_n[str(n)]["numba_model_c_speedup_vs_filterpy"] = (figures(nb_c_cases[n])["track_steps_per_s"]
                                                                   / fp_rate)
    return {
        "peers": {key: figures(c, extrapolated=True) for key, c in peers.items()},
        "peer_tracks": {"filterpy": n_fp, "numpy_loop": n_fp, "stonesoup": n_ss},
        "sizes": per_n,
        "speedup_vs_filterpy": {str(n): per_n[str(n)]["speedup_vs_filterpy"] for n in settings.sizes},
        "matrices_max_abs_diff_vs_egotrack": matrices,
        "final_estimates_max_abs_diff_vs_egotrack": agreement,
        "final_estimates_max_abs_value": scale,
        "numba_final_estimates_max_abs_diff_vs_numpy": numba_agreement,
    }


# --- reporting ----------------------------------------------------------------------------------


def _row(label: str, f: dict, ref_rate: float | None, star: str = " ") -> str:
    ratio = f"{f['track_steps_per_s'] / ref_rate:11.2f}x" if ref_rate else ""
    return (f"  {label:<44}{f['track_steps_per_call']:>8}{star}{fmt_time(f['best_s_per_call']):>11}"
            f"{f['best_s_per_track_step'] * 1e6:>13.3f}{fmt_rate(f['track_steps_per_s']):>15}{ratio}")


def report(res: dict, settings: Settings) -> None:
    print("egotrack filter-step benchmark: one predict + update per track-step, dt = "
          f"{DT} s, 6-state white-noise jerk (q = {Q_JERK} m²/s⁶), 2-D position (σ = {SIGMA_POS} m)")
    print(f"K = {settings.steps} steps per timed call; timing: time.perf_counter, best of {settings.repeats} "
          f"interleaved repeats (median in --json), each sample >= {settings.min_time * 1e3:.0f} ms of calls")
    print(f"python {platform.python_version()}, numpy {np.__version__}, filterpy {filterpy.__version__}, "
          f"stonesoup {stonesoup.__version__}, {platform.machine()}, {os.cpu_count()} CPUs")
    mat = res["matrices_max_abs_diff_vs_egotrack"]
    print(f"peer matrices vs egotrack's process.terms: max |F - F_egotrack| {mat['F']:.1e}, "
          f"max |Q - Q_egotrack| {mat['Q']:.1e} (max |Q| {mat['max_abs_Q']:.1e}), "
          f"predicted mean {mat['F_mean']:.1e}")

    fp_rate = res["peers"]["filterpy_kf"]["track_steps_per_s"]
    head = (f"  {'method':<44}{'tr.-steps':>9}{'per call':>11}{'µs/tr.-step':>13}{'tr.-steps/s':>15}"
            f"{'vs FilterPy KF':>15}")
    print("\none track at a time (* = timed on the first tracks only; independent of N)")
    print(head)
    for f in res["peers"].values():
        print(_row(f["label"], f, fp_rate, "*"))

    print("\negotrack batched (whole N per call) and the hand-written batched NumPy reference")
    print(head)
    for r in res["sizes"].values():
        print(_row(r["egotrack"]["label"], r["egotrack"], fp_rate))
        print(_row("  " + r["numpy_batched"]["label"] + " (no checks, ref.)", r["numpy_batched"], fp_rate))

    print("\nmodel C (relative CTRA target, CTRA ego input + P_ego, relative position), egotrack alone;"
          " ratio vs FilterPy KF on the WNJ model (a different, linear model) for scale")
    print(head + f"{'vs WNJ same N':>15}")
    for r in res["sizes"].values():
        print(_row(r["model_c"]["label"], r["model_c"], fp_rate)
              + f"{r['model_c']['track_steps_per_s'] / r['egotrack']['track_steps_per_s']:>14.2f}x")

    print("\nagreement after K steps, max |difference| vs egotrack (same tracks):")
    sc = res["final_estimates_max_abs_value"]
    labels = {**{k: v["label"] for k, v in res["peers"].items()}, "numpy_batched": "NumPy batched (ref.)"}
    for key, a in res["final_estimates_max_abs_diff_vs_egotrack"].items():
        print(f"  {labels[key]:<32}{a['tracks']:>6} tracks   mean {a['x']:.1e}   covariance {a['P']:.1e}")
    print(f"  (largest |mean| {sc['x']:.1e}, largest |covariance entry| {sc['P']:.1e})")

    print("\nbreakdown of one egotrack step (predict + update; parts timed alone, per call):")
    print(f"  {'part':<44}" + "".join(f"{'N = ' + n:>13}" for n in res["sizes"]))
    rows = [("one step (predict + update)", lambda r: r["one_step"]["best_s_per_call"])]
    rows += [(BREAKDOWN_LABELS[key], lambda r, key=key: r["breakdown"][key]["best_s_per_call"])
             for key in BREAKDOWN_LABELS]

    def summed(r):
        return sum(v["best_s_per_call"] for key, v in r["breakdown"].items() if key not in r["breakdown_sub_parts"])

    rows += [("sum of the parts", summed),
             ("rest (glue; < 0: parts timed alone)", lambda r: r["one_step"]["best_s_per_call"] - summed(r))]
    if any(not r["breakdown"] for r in res["sizes"].values()):
        rows = rows[:1]
    for label, get in rows:
        print(f"  {label:<44}" + "".join(f"{fmt_time(get(r)):>13}" for r in res["sizes"].values()))

    print("\nspeed-up of egotrack batched per track-step over FilterPy KalmanFilter, same run (the headline):")
    print(f"  {'N':>7}{'WNJ':>11}{'model C':>11}{'NumPy batched ref.':>21}")
    for n, r in res["sizes"].items():
        print(f"  {n:>7}{r['speedup_vs_filterpy']:>10.2f}x{r['model_c_speedup_vs_filterpy']:>10.2f}x"
              f"{r['numpy_batched_speedup_vs_filterpy']:>20.2f}x")
    if any("numba" in r for r in res["sizes"].values()):
        nb = res["numba_final_estimates_max_abs_diff_vs_numpy"]
        print("optional numba backend (generated code and EKF equations compiled), same run; final estimates vs "
              f"the NumPy backend: mean {nb['x']:.1e}, covariance {nb['P']:.1e}")
        print(f"  {'N':>7}{'WNJ':>11}{'model C':>11}")
        for n, r in res["sizes"].items():
            print(f"  {n:>7}{r['numba_speedup_vs_filterpy']:>10.2f}x{r['numba_model_c_speedup_vs_filterpy']:>10.2f}x")
    one = res["sizes"].get("1")
    if one:
        pe = res["peers"]
        print(f"N = 1, µs per track-step: egotrack {one['egotrack']['best_s_per_track_step'] * 1e6:.0f}, "
              f"FilterPy KF {pe['filterpy_kf']['best_s_per_track_step'] * 1e6:.0f}, "
              f"NumPy loop {pe['numpy_loop']['best_s_per_track_step'] * 1e6:.0f}, "
              f"NumPy batched ref. {one['numpy_batched']['best_s_per_track_step'] * 1e6:.0f}, "
              f"Stone Soup {pe['stonesoup_kf']['best_s_per_track_step'] * 1e6:.0f}")
    sp = res["speedup_vs_filterpy"]
    for n, goal, text in (("1000", 100.0, "egotrack at N = 1000 >= 100x FilterPy"),
                          ("1", 1.0, "egotrack at N = 1 no slower than FilterPy")):
        if n in sp:
            print(f"aim: {text}: {'reached' if sp[n] >= goal else 'NOT reached'} ({sp[n]:.2f}x)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps, tracks and repeats (about 15 s)")
    parser.add_argument("--json", metavar="FILE", help="write all figures to FILE")
    args = parser.parse_args(argv)
    settings = QUICK if args.quick else FULL

    t0 = time.perf_counter()
    res = bench(settings)
    report(res, settings)
    print(f"\n(benchmark wall time {time.perf_counter() - t0:.0f} s)")
    if args.json:
        doc = {"model": WHITE_NOISE_JERK.name, "model_c": "C", "dt": DT, "seed": SEED, "q_jerk": Q_JERK,
               "sigma_pos": SIGMA_POS, "settings": asdict(settings),
               "statistic": "best of repeats (median also given)", "python": platform.python_version(),
               "numpy": np.__version__, "filterpy": filterpy.__version__, "stonesoup": stonesoup.__version__,
               "machine": platform.machine(), "cpus": os.cpu_count(), "argv": sys.argv[1:], **res}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
