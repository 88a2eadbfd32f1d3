"""Benchmark: one Kalman filter step (predict + update) per track, egotrack against FilterPy and Stone Soup.

What one *track-step* is: the time update over dt = 0.04 s and the measurement update with one
2-D position measurement, for one track, in the 6-state white-noise-jerk (constant acceleration)
model, state (x, y, x_dot, y_dot, x_ddot, y_ddot) — note the interleaved order — with noise
(jerk_x, jerk_y) of covariance V = q I held constant over the step (the discrete-time counterpart):
F is the exact polynomial transition, Q = G V Gᵀ with G = dF/dν, per axis (dt³/6, dt²/2, dt).

Methods, all timed in the same run on the same pre-generated data (N random tracks, K steps,
measurements drawn once and shared), all with the Joseph-form covariance update:

* ``egotrack`` (numba backend, the default): ``global_ekf(WHITE_NOISE_JERK, V)`` and a
  ``compile_sensor`` position sensor; per step one fused ``ekf.step`` call for all N tracks — one
  compiled kernel that predicts, updates, and returns innovations, S, NIS, the log-likelihood and
  a status per track. Each call checks what it is handed (shapes, finiteness of z in the kernel)
  and trusts the estimate it produced itself; the initial estimate is validated once before
  timing (``Gaussian.validated``), as a user's loop validates its start once, so that a timed
  call is its K steps alone. Timed at N = 1, 100, 1000, 10⁴.
* ``egotrack numpy backend``: the same kernel printed as NumPy structure-of-arrays code (one (N,)
  array per scalar; ``EGOTRACK_BACKEND=numpy``).
* ``FilterPy KalmanFilter`` / ``ExtendedKalmanFilter``: one filter object per track (built before
  timing, state reset inside the timed call: array copies, a little in egotrack's favour, whose
  start is made before timing), per step ``predict()`` then ``update(z)``
  (``update(z, HJacobian, Hx)`` for the EKF). Both use the Joseph form.
* ``Stone Soup Kalman`` / ``Extended Kalman``: ``KalmanPredictor``/``KalmanUpdater`` and
  ``ExtendedKalmanPredictor``/``ExtendedKalmanUpdater`` with ``use_joseph_cov=True``; the
  transition model is a small ``LinearGaussianTransitionModel`` subclass returning the same F and
  Q (cached per time interval: Stone Soup's own ``ConstantAcceleration`` has a different Q), the
  measurement model ``LinearGaussian``. Per step a ``Detection``, a prediction, a
  ``SingleHypothesis`` and an update are built, as a Stone Soup user does.
* ``NumPy loop``: the textbook equations on (6,), (6, 6) arrays, one track at a time.
* ``NumPy batched (reference)``: the same equations hand-vectorised over N as stacked (N, 6, 6)
  matrix products, with no validation, NIS or likelihood.
* ``NumPy SoA, hand-written``: the step written by hand for this model on structure-of-arrays
  blocks (x as (6, N), P as (6, 6, N), one (N,) row per entry), F's 2×2-block structure used
  row block by row block, the 2×2 S inverted in closed form, no validation or status: with the
  Joseph form, NIS and the log-likelihood (what egotrack returns but the status, innovation and
  S), and in the simple form P − K H P without NIS (the least a Kalman step can do). What a
  NumPy expert reaches without a compiler, for the NumPy backend's aim.

The one-track-at-a-time methods do not depend on N: they are timed once, on the first tracks
only (a per-method cap), and reported per track-step. Model C (``et.relative_model("C")``,
relative CTRA target with a CTRA ego input and its covariance P_ego, relative-position sensor)
runs through egotrack at the same N values, its ego estimate handed in per step as a checked
``Gaussian`` (as the ego estimator's output is; validated before timing). A breakdown splits one
call at N = 1 and N = 10⁴ into the input checks, the output allocation, the compiled kernel and
the result objects. The memory lines compare the kernel's bytes per track-step with copy
bandwidths timed among the cases: main memory (a 200 MB copy), and for N >= 1000 a copy of the
step's own bytes, the ceiling that applies where the step's working set stays in cache (it does
at N = 10⁴: 7.8 MB within a 32 MB L3; a copy of that size ran 3-4x faster than main memory, found
by review). NumPy's own limit (``numpy_limit``): at N = 1000 an ndarray subclass counts the
NumPy calls and element operations (every ufunc and ``where``; output elements) of one step of
the NumPy backend's kernel and of the hand-written steps, and ``np.add`` is timed on a (1000,)
row and on a (36, 1000) block among the cases; the block's time per element times a step's
element operations is the fastest any NumPy code making those operations could run, were a call
free (the *ceiling* column, against FilterPy). ``first_call_compile_s`` and ``cached_load_s``
are measured in fresh processes: as on a fresh install (egotrack's cache folder and numba's
cache of the package's compiled functions empty), then with both warm. A sanity check prints the
largest difference of F and Q against egotrack's, and of the final means and covariances of
every method against egotrack; where any exceeds ``AGREEMENT_RTOL`` of the largest value the
script says so and exits with status 1.

Timing: ``time.perf_counter``; each sample runs a method enough times to last a minimum time;
the methods are interleaved within each repeat and the *best* sample of the repeats is reported
(the median is in the JSON). This machine is noisy, so read the ratios, not the absolute times.

Run (from the repository root)::

    python bench/filter_step.py            # full (about 2 minutes)
    python bench/filter_step.py --quick    # fewer steps, tracks and repeats (about 30 s)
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
from dataclasses import asdict, dataclass
from typing import ClassVar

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
from egotrack.codegen.generate import entry_point
from egotrack.compiled.global_model import GlobalTransition
from egotrack.filters import Gaussian, global_ekf, relative_ekf
from egotrack.filters.core import _update_result, frozen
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
QUICK = Settings(sizes=(1, 100, 1000, 10_000), steps=10, repeats=3, min_time=0.03, filterpy_tracks=30,
                 stonesoup_tracks=4)
#: The parts of one fused step that the breakdown times alone.
PARTS = ("checks", "allocation", "kernel", "result")
#: Bytes one WNJ track-step moves through the kernel: x (6) and P (36) read and written, the
#: track's dt, z (2) and the mask read, innovation (2), S (4), NIS, log-likelihood and status
#: written; float64.
BYTES_PER_TRACK_STEP = 8 * (2 * 6 + 2 * 36 + 1 + 2 + 1 + 2 + 4 + 3)
#: Relative tolerance of the sanity check: every method's final means and covariances against
#: egotrack's, as a fraction of the largest |mean| and |covariance entry| (measured: 1e-13 and below).
AGREEMENT_RTOL = 1e-9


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


def starts(x0: np.ndarray, P0: np.ndarray, sizes) -> dict[int, Gaussian]:
    """The initial estimate of the first n tracks, validated once before timing (as a user's loop
    validates its start once): per call, the timed steps alone."""
    return {n: Gaussian(x0[:n], P0[:n]).validated() for n in sizes}


def run_egotrack(ekf, sensor, start: Gaussian, data: Data, n: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    state = start
    z = data.z[:, :n]
    for j in range(1, k + 1):
        state = ekf.step(state, DT, z[j], sensor).state
    return state.x, state.P


def c_egos(data: DataC, n: int) -> list[Gaussian]:
    """The ego estimate per step as the ego estimator hands it over: a checked Gaussian (here the
    simulated ego with the fixed P_EGO, one row broadcast to every target and validated once
    before timing; ``validated`` keeps the broadcast, so the kernel reads the one row in place)."""
    return [Gaussian(np.broadcast_to(e, (n, 6)), np.broadcast_to(P_EGO, (n, 6, 6))).validated() for e in data.ego]


def run_egotrack_c(ekf, sensor, start: Gaussian, data: DataC, egos: list, n: int, k: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    state = start
    z = data.z[:, :n]
    for j in range(1, k + 1):
        state = ekf.step(state, DT, z[j], sensor, egos[j - 1]).state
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


def run_numpy_soa(data: Data, n: int, k: int, joseph: bool = True, blocks=np.ascontiguousarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The step hand-written on structure-of-arrays blocks, x (6, n) and P (6, 6, n), with F's
    2×2-block structure (F = [[I, dt I, dt²/2 I], [0, I, dt I], [0, 0, I]]) and H = [I 0 0] used
    block by block; *joseph*: the Joseph form plus NIS and log-likelihood, else P − K H P only.
    *blocks* makes the contiguous blocks of the inputs (:func:`numpy_work` counts through it)."""
    dt, l1 = DT, DT * DT / 2
    Q = wnj_matrices(DT)[2][:, :, None]
    r00, r01, r11 = R_POS[0, 0], R_POS[0, 1], R_POS[1, 1]
    x = blocks(data.x0[:n].T)
    P = blocks(np.moveaxis(data.P0[:n], 0, -1))
    z = blocks(np.swapaxes(data.z[:, :n], 1, 2))  # (K + 1, 2, n)
    FP, Pm, xm = np.empty_like(P), np.empty_like(P), np.empty_like(x)
    for j in range(1, k + 1):
        FP[0:2] = P[0:2] + dt * P[2:4] + l1 * P[4:6]  # F P, row blocks
        FP[2:4] = P[2:4] + dt * P[4:6]
        FP[4:6] = P[4:6]
        Pm[:, 0:2] = FP[:, 0:2] + dt * FP[:, 2:4] + l1 * FP[:, 4:6]  # (F P) Fᵀ, column blocks
        Pm[:, 2:4] = FP[:, 2:4] + dt * FP[:, 4:6]
        Pm[:, 4:6] = FP[:, 4:6]
        Pm += Q
        xm[0:2] = x[0:2] + dt * x[2:4] + l1 * x[4:6]
        xm[2:4] = x[2:4] + dt * x[4:6]
        xm[4:6] = x[4:6]
        s00, s01, s11 = Pm[0, 0] + r00, Pm[0, 1] + r01, Pm[1, 1] + r11  # S = H Pm Hᵀ + R
        det = s00 * s11 - s01 * s01
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        C0, C1 = Pm[:, 0], Pm[:, 1]  # Pm Hᵀ
        K0, K1 = C0 * i00 + C1 * i01, C0 * i01 + C1 * i11
        nu0, nu1 = z[j, 0] - xm[0], z[j, 1] - xm[1]
        x = xm + K0 * nu0 + K1 * nu1
        if joseph:  # (I − K H) Pm (I − K H)ᵀ + K R Kᵀ, the products with I − K H as egotrack forms them:
            A0, A1 = -K0, -K1  # the columns 0, 1 of I − K H (the others are those of I)
            A0[0] += 1.0
            A1[1] += 1.0
            M = A0[:, None] * Pm[0][None] + A1[:, None] * Pm[1][None]  # M = (I − K H) Pm
            M[2:] += Pm[2:]
            P = M[:, 0][:, None] * A0[None] + M[:, 1][:, None] * A1[None]  # M (I − K H)ᵀ
            P[:, 2:] += M[:, 2:]
            P += (K0 * r00 + K1 * r01)[:, None] * K0[None] + (K0 * r01 + K1 * r11)[:, None] * K1[None]
            nis = nu0 * (i00 * nu0 + i01 * nu1) + nu1 * (i01 * nu0 + i11 * nu1)
            _log_likelihood = -np.log(2 * np.pi) - 0.5 * (nis + np.log(det))
        else:
            P = Pm - K0[:, None] * C0[None] - K1[:, None] * C1[None]
    return np.ascontiguousarray(x.T), np.ascontiguousarray(np.moveaxis(P, -1, 0))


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


# --- where the time goes ---------------------------------------------------------------------


def breakdown(ekf, sensor, data: Data, n: int) -> dict[str, Case]:
    """One ``ekf.step`` at N = n split into parts, each timed alone: the input checks, the output
    allocation, the compiled kernel, and building the result (read-only estimate, Update)."""
    state = ekf.step(Gaussian(data.x0[:n].copy(), data.P0[:n].copy()), DT, data.z[1, :n], sensor).state
    z = data.z[2, :n].copy()
    fn = entry_point(ekf._pair_kernels(sensor, False)["step"])  # as ekf.step calls it, past numba's dispatch
    h = ekf._steps(DT, n)
    mask = ekf._all_tracks(n).mask
    time_args = ekf._time_inputs(state, h, None, None)
    meas_args = ekf._measurement_inputs(sensor, z, ekf._all_tracks(n).floats, None, None)

    def outputs():
        return (np.empty((n, 6)), np.empty((n, 6, 6)), np.empty((n, 2)), np.empty((n, 2, 2)), np.empty(n),
                np.empty(n), np.empty(n))

    outs = outputs()

    def checks():
        ekf._check_sensor(sensor)
        ekf.check_state(state)
        ekf._steps(DT, n)
        ekf.process.check_ego(None, None, n)
        ekf._check_measurements(z, None, sensor, n)
        ekf._time_inputs(state, h, None, None)
        ekf._measurement_inputs(sensor, z, ekf._all_tracks(n).floats, None, None)

    x_out, P_out = np.empty((n, 6)), np.empty((n, 6, 6))  # made once: their allocation is the part above

    def result():  # what _run_pair does after a kernel that reports no failed track
        return _update_result(frozen(x_out, P_out), outs[2], outs[3], outs[4], outs[5], mask,
                              ekf._all_tracks(n).codes)

    return {"one_step": Case("one fused step (ekf.step)", lambda: ekf.step(state, DT, z, sensor), n),
            "checks": Case("input checks", checks, n),
            "allocation": Case("output allocation (7 arrays)", outputs, n),
            "kernel": Case("compiled kernel", lambda: fn(*time_args, *meas_args, *outs), n),
            "result": Case("result objects (x, P read-only; Update)", result, n)}


# --- NumPy's own limit: how many element operations a step makes, and at what cost --------------


class _Counted(np.ndarray):
    """An array that tallies the NumPy work done on it: each elementwise ufunc call (and
    ``numpy.where``, ``all``, ``any``, ``count_nonzero``) as one call, and its output's (or
    input's) elements as element operations; what it hands back counts on. Reductions, matrix
    products and other array functions raise: their work is not their output's size."""

    tally: ClassVar[dict[str, int]] = {"calls": 0, "elements": 0}

    @staticmethod
    def _plain(a):
        if isinstance(a, _Counted):
            return a.view(np.ndarray)
        if isinstance(a, (list, tuple)):
            return type(a)(_Counted._plain(b) for b in a)
        return a

    @classmethod
    def _counted(cls, result):
        if isinstance(result, np.ndarray):
            cls.tally["calls"] += 1
            cls.tally["elements"] += result.size
            return result.view(cls)
        return result

    def __array_ufunc__(self, ufunc, method, *inputs, **kwargs):
        if method != "__call__" or ufunc is np.matmul or ufunc.nout > 1:  # (work the tally would not see)
            raise NotImplementedError(f"the counter does not count {ufunc.__name__}.{method}")
        kwargs = {key: self._plain(v) for key, v in kwargs.items()}
        return self._counted(getattr(ufunc, method)(*self._plain(inputs), **kwargs))

    def __array_function__(self, func, types, args, kwargs):
        if func not in _COUNTED and func not in _PASSED:  # (a sum, an einsum: work the tally would miss)
            raise NotImplementedError(f"the counter does not count numpy.{func.__name__}")
        plain = self._plain(args)
        result = func(*plain, **{key: self._plain(v) for key, v in kwargs.items()})
        if func in _COUNTED:
            _Counted.tally["calls"] += 1
            _Counted.tally["elements"] += max(np.asarray(plain[0]).size, np.asarray(result).size)
        return result.view(_Counted) if isinstance(result, np.ndarray) else result


#: Array functions the counter tallies (one pass over their first argument or their output), and
#: those that move or view data without arithmetic; any other raises, so that a kernel using one
#: is not silently undercounted.
_COUNTED = {np.where, np.all, np.any, np.count_nonzero}
_PASSED = {np.ascontiguousarray, np.moveaxis, np.swapaxes, np.broadcast_to, np.reshape, np.transpose, np.empty_like,
           np.zeros_like, np.copy}


def counted(a):
    """*a* as a :class:`_Counted` view (anything else unchanged)."""
    return a.view(_Counted) if isinstance(a, np.ndarray) else a


def numpy_work(fn, n: int) -> dict:
    """NumPy calls and element operations per track-step of one call of *fn* (which runs one step
    of n tracks on counted inputs). Index copies and output writes are not counted: the figure is
    the arithmetic a step makes NumPy do."""
    _Counted.tally.update(calls=0, elements=0)
    fn()
    return {"calls_per_step": _Counted.tally["calls"], "element_ops_per_track_step": _Counted.tally["elements"] / n}


def numpy_work_cases(ekf_np, sensor, data: Data, n: int) -> dict[str, dict]:
    """:func:`numpy_work` of the NumPy backend's fused kernel (called as ``ekf.step`` calls it) and
    of the hand-written structure-of-arrays steps, one step of n tracks each."""
    state = ekf_np.step(Gaussian(data.x0[:n].copy(), data.P0[:n].copy()), DT, data.z[1, :n], sensor).state
    fn = ekf_np._pair_kernels(sensor, False)["step"]
    tracks = ekf_np._all_tracks(n)
    args = [*ekf_np._time_inputs(state, ekf_np._steps(DT, n), None, None),
            *ekf_np._measurement_inputs(sensor, data.z[2, :n].copy(), tracks.floats, None, None)]
    outs = (np.empty((n, 6)), np.empty((n, 6, 6)), np.empty((n, 2)), np.empty((n, 2, 2)), np.empty(n),
            np.empty(n), np.empty(n))

    def blocks(a):
        return counted(np.ascontiguousarray(a))

    return {"numpy_backend": numpy_work(lambda: fn(*map(counted, args), *outs), n),
            "numpy_soa": numpy_work(lambda: run_numpy_soa(data, n, 1, True, blocks), n),
            "numpy_soa_simple": numpy_work(lambda: run_numpy_soa(data, n, 1, False, blocks), n)}


#: Rows of the block whose elementwise throughput sets the NumPy ceiling (the hand-written
#: step's blocks are (2, 6, N) and (6, 6, N)).
BLOCK_ROWS = 36


def elementwise_cases(n: int) -> dict[str, Case]:
    """``np.add(a, b, out=c)`` on one (n,) row and on a (BLOCK_ROWS, n) block; units: elements."""
    cases = {}
    for key, shape in (("row", (n,)), ("block", (BLOCK_ROWS, n))):
        a, b = np.ones(shape), np.ones(shape)
        c = np.empty(shape)
        cases[key] = Case(f"np.add, {shape}", functools.partial(np.add, a, b, out=c), a.size)
    return cases


def numpy_limit(cases: dict, work: dict, n: int, fp_rate: float) -> dict:
    """Per step form: the rate NumPy could at best give its element operations (at the block's
    measured throughput, as if no call cost anything) and at the (n,) row's, against FilterPy."""
    per_element = {key: cases["elementwise", key].best() / cases["elementwise", key].units for key in ("row", "block")}
    out = {"n": n, "block_rows": BLOCK_ROWS, "s_per_element": per_element, "steps": {}}
    for key, w in work.items():
        best = 1.0 / (w["element_ops_per_track_step"] * per_element["block"])
        rows = 1.0 / (w["element_ops_per_track_step"] * per_element["row"])
        out["steps"][key] = {**w, "ceiling_track_steps_per_s": best, "ceiling_speedup_vs_filterpy": best / fp_rate,
                             "row_rate_track_steps_per_s": rows, "row_rate_speedup_vs_filterpy": rows / fp_rate}
    return out


#: The copy that measures main memory: 200 MB read and written, far beyond any cache.
DRAM_COPY_BYTES = 200_000_000


def copy_sizes(sizes) -> dict[str, int]:
    """The array copies timed beside the filters (bytes of the array copied): one of
    :data:`DRAM_COPY_BYTES` for main memory, and for each N >= 1000 one whose source and
    destination together are the bytes one step at that N moves (N x BYTES_PER_TRACK_STEP),
    repeated as the steps repeat theirs. A step's inputs are the previous step's outputs, so its
    working set stays in cache where it fits (7.8 MB at N = 10⁴, within this machine's L3), and the
    copy of the same size is the bandwidth that bounds it there."""
    return {"dram": DRAM_COPY_BYTES, **{str(n): n * BYTES_PER_TRACK_STEP // 2 for n in sizes if n >= 1000}}


def copy_case(key: str, n_bytes: int) -> Case:
    """``np.copyto`` of an array of *n_bytes* bytes; its units are the bytes moved (read + write)."""
    a = np.ones(n_bytes // 8)
    b = np.empty_like(a)
    return Case(f"copy of {n_bytes / 1e6:.1f} MB", functools.partial(np.copyto, b, a), 2 * a.nbytes)


def memory_figures(cases: dict, per_n: dict, sizes) -> dict:
    """Bandwidths of the copies (bytes/s, best sample) and egotrack's fraction of the ceiling
    each sets: main memory at the largest N, and the copy of the step's own working set at each N
    >= 1000 (the one that applies)."""
    bandwidth = {key: cases["copy", key].units / cases["copy", key].best() for key in copy_sizes(sizes)}
    big = str(max(sizes))
    rate = {n: per_n[n]["egotrack"]["track_steps_per_s"] for n in per_n}
    return {"bytes_per_track_step": BYTES_PER_TRACK_STEP,
            "copy_bandwidth_bytes_per_s": bandwidth["dram"],
            "ceiling_track_steps_per_s": bandwidth["dram"] / BYTES_PER_TRACK_STEP,
            "fraction_of_ceiling_at_largest_n": rate[big] * BYTES_PER_TRACK_STEP / bandwidth["dram"],
            "working_set_copy_bandwidth_bytes_per_s": {n: bandwidth[n] for n in bandwidth if n != "dram"},
            "fraction_of_working_set_ceiling": {n: rate[n] * BYTES_PER_TRACK_STEP / bandwidth[n]
                                                for n in bandwidth if n != "dram"}}


def agrees(matrices: dict, agreement: dict, scale: dict) -> list[str]:
    """What disagrees beyond :data:`AGREEMENT_RTOL` (empty: everything agrees): the peers' F and Q
    against egotrack's, and every method's final means and covariances."""
    refs = (("F", 1.0), ("Q", matrices["max_abs_Q"]), ("F_mean", scale["x"]))
    bad = [f"{key}: max |{key} - {key}_egotrack| = {matrices[key]:.2e}" for key, ref in refs
           if not matrices[key] <= AGREEMENT_RTOL * ref]  # (written so: a NaN is not <= anything)
    for method, a in agreement.items():
        bad += [f"{method}: final {what} differ by {a[key]:.2e}" for key, what in (("x", "means"), ("P", "covariances"))
                if not a[key] <= AGREEMENT_RTOL * scale[key]]
    return bad


_COMPILE_PROBE = r"""
import time, numpy as np
t0 = time.perf_counter()
from egotrack.filters import Gaussian, global_ekf
from egotrack.sensors import compile_sensor
from egotrack.symbolic.models import WHITE_NOISE_JERK
ekf = global_ekf(WHITE_NOISE_JERK, V=50.0 * np.eye(2))
x, _ = WHITE_NOISE_JERK.symbols()
sensor = compile_sensor("position", ("x", "y"), [x[0], x[1]], list(x), [], 0.09 * np.eye(2))
t1 = time.perf_counter()
ekf.step(Gaussian(np.zeros((1, 6)), np.eye(6)[None]), 0.04, np.zeros((1, 2)), sensor)
print(t1 - t0, time.perf_counter() - t1)
"""


def compile_times() -> dict:
    """The first call of a fused WNJ step in fresh processes: as on a fresh install (egotrack's
    cache folder and numba's cache of the package's own compiled functions both empty: IR, code
    generation and every numba compilation the step needs), then with both warm (numba's caches
    loaded from disk), then with egotrack's folder empty but the package's functions cached (the
    kernels alone compiled: a new model, or the first run after a change of the generator)."""
    import subprocess
    import tempfile

    def probe(**folders) -> tuple[float, float]:
        env = dict(os.environ, **folders)
        env.pop("EGOTRACK_BACKEND", None)
        out = subprocess.run([sys.executable, "-c", _COMPILE_PROBE], env=env, capture_output=True, text=True,
                             check=True).stdout.split()
        return float(out[0]), float(out[1])

    with tempfile.TemporaryDirectory(prefix="egotrack-bench-cache-") as folder:
        fresh = {"EGOTRACK_CACHE_DIR": f"{folder}/egotrack", "NUMBA_CACHE_DIR": f"{folder}/numba"}
        cold, warm = probe(**fresh), probe(**fresh)
        kernels = probe(EGOTRACK_CACHE_DIR=f"{folder}/kernels-only")  # numba's own cache folder as set here
    return {"first_call_compile_s": cold[1], "cached_load_s": warm[1], "setup_cold_s": cold[0],
            "setup_warm_s": warm[0], "first_call_compile_kernels_only_s": kernels[1],
            # numba compiles some of the package's functions while the filter is built (checking V):
            # a fresh install's compile time is the first call's and the setup's excess over warm
            "fresh_install_compile_s": cold[1] + cold[0] - warm[0]}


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

    # egotrack: WNJ global EKF, position sensor, both backends
    x_syms, _ = WHITE_NOISE_JERK.symbols()
    sensor = compile_sensor("position", ("x", "y"), [x_syms[0], x_syms[1]], list(x_syms), [], R_POS)
    ekf = global_ekf(WHITE_NOISE_JERK, V=Q_JERK * np.eye(2), backend="numba")
    ekf_np = global_ekf(WHITE_NOISE_JERK, V=Q_JERK * np.eye(2), backend="numpy")
    # model C (numba)
    m_c = et.relative_model("C", backend="numba")
    sensor_c = sensors.relative_position(m_c, SIGMA_POS)
    ekf_c = relative_ekf(m_c, V_C)

    data = make_wnj_data(rng, n_max, k)
    data_c = make_c_data(et.relative_model("C", backend="numpy"), rng, n_max, k)
    egos = {n: c_egos(data_c, n) for n in settings.sizes}
    start, start_c = starts(data.x0, data.P0, settings.sizes), starts(data_c.x0, data_c.P0, settings.sizes)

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
    cases: dict = dict(peers)
    for n in settings.sizes:
        cases["ego", n] = Case(f"egotrack (numba), N = {n}",
                               functools.partial(run_egotrack, ekf, sensor, start[n], data, n, k), n * k)
        cases["np", n] = Case(f"egotrack numpy backend, N = {n}",
                              functools.partial(run_egotrack, ekf_np, sensor, start[n], data, n, k), n * k)
        cases["ref", n] = Case(f"NumPy batched, N = {n}", functools.partial(run_numpy_batched, data, n, k), n * k)
        cases["soa", n] = Case(f"NumPy SoA hand-written, N = {n}", functools.partial(run_numpy_soa, data, n, k),
                               n * k)
        cases["soa_simple", n] = Case(f"NumPy SoA simple form, N = {n}",
                                      functools.partial(run_numpy_soa, data, n, k, False), n * k)
        cases["c", n] = Case(f"egotrack model C, N = {n}", functools.partial(
            run_egotrack_c, ekf_c, sensor_c, start_c[n], data_c, egos[n], n, k), n * k)
    parts_at = [n for n in (1, 10_000) if n in settings.sizes]
    for key, n_bytes in copy_sizes(settings.sizes).items():
        cases["copy", key] = copy_case(key, n_bytes)
    n_work = 1000 if 1000 in settings.sizes else n_max  # the NumPy backend's aim is at N = 1000
    work = numpy_work_cases(ekf_np, sensor, data, n_work)
    for key, case in elementwise_cases(n_work).items():
        cases["elementwise", key] = case
    for n in parts_at:
        for key, case in breakdown(ekf, sensor, data, n).items():
            cases["part", n, key] = case
    run_cases(cases, settings.repeats, settings.min_time, collect=True)  # gc between repeats: Stone Soup's objects

    # sanity check: final estimates after K steps vs egotrack on the same tracks
    x_ego, P_ego = run_egotrack(ekf, sensor, start[n_max], data, n_max, k)
    x_np, P_np = run_egotrack(ekf_np, sensor, start[n_max], data, n_max, k)
    finals = {
        "filterpy_kf": (run_filterpy(fp["kf"], "kf", data, k), n_fp),
        "filterpy_ekf": (run_filterpy(fp["ekf"], "ekf", data, k), n_fp),
        "stonesoup_kf": (run_stonesoup(ss["kf"], data, n_ss, k), n_ss),
        "stonesoup_ekf": (run_stonesoup(ss["ekf"], data, n_ss, k), n_ss),
        "numpy_loop": (run_numpy_loop(data, n_fp, k), n_fp),
        "numpy_batched": (run_numpy_batched(data, n_max, k), n_max),
        "numpy_soa": (run_numpy_soa(data, n_max, k), n_max),
        "numpy_soa_simple": (run_numpy_soa(data, n_max, k, False), n_max),
        "numpy_backend": ((x_np, P_np), n_max),
    }
    agreement = {key: {"tracks": n, "x": max_abs(x, x_ego[:n]), "P": max_abs(P, P_ego[:n])}
                 for key, ((x, P), n) in finals.items()}
    scale = {"x": float(np.max(np.abs(x_ego))), "P": float(np.max(np.abs(P_ego)))}

    fp_rate = figures(peers["filterpy_kf"])["track_steps_per_s"]
    per_n = {}
    for n in settings.sizes:
        ego, npb, ref, soa, simple, cc = (figures(cases[key, n]) for key in ("ego", "np", "ref", "soa", "soa_simple",
                                                                               "c"))
        per_n[str(n)] = {"n": n, "egotrack": ego, "numpy_backend": npb, "numpy_batched": ref, "numpy_soa": soa,
                         "numpy_soa_simple": simple, "model_c": cc,
                         "speedup_vs_filterpy": ego["track_steps_per_s"] / fp_rate,
                         "numpy_backend_speedup_vs_filterpy": npb["track_steps_per_s"] / fp_rate,
                         "model_c_speedup_vs_filterpy": cc["track_steps_per_s"] / fp_rate,
                         "numpy_batched_speedup_vs_filterpy": ref["track_steps_per_s"] / fp_rate,
                         "numpy_soa_speedup_vs_filterpy": soa["track_steps_per_s"] / fp_rate,
                         "numpy_soa_simple_speedup_vs_filterpy": simple["track_steps_per_s"] / fp_rate}
    parts = {str(n): {key: figures(cases["part", n, key]) for key in ("one_step", "checks", "allocation", "kernel",
                                                                       "result")} for n in parts_at}
    memory = memory_figures(cases, per_n, settings.sizes)
    disagreements = agrees(matrices, agreement, scale)
    return {
        "peers": {key: figures(c, extrapolated=True) for key, c in peers.items()},
        "peer_tracks": {"filterpy": n_fp, "numpy_loop": n_fp, "stonesoup": n_ss},
        "sizes": per_n,
        "speedup_vs_filterpy": {str(n): per_n[str(n)]["speedup_vs_filterpy"] for n in settings.sizes},
        "numpy_backend_speedup_vs_filterpy": {str(n): per_n[str(n)]["numpy_backend_speedup_vs_filterpy"]
                                              for n in settings.sizes},
        "model_c_track_steps_per_s": {str(n): per_n[str(n)]["model_c"]["track_steps_per_s"] for n in settings.sizes},
        "model_c_speedup_vs_filterpy": {str(n): per_n[str(n)]["model_c_speedup_vs_filterpy"]
                                        for n in settings.sizes},
        "breakdown": parts,
        "memory": memory,
        "numpy_limit": numpy_limit(cases, work, n_work, fp_rate),
        **compile_times(),
        "matrices_max_abs_diff_vs_egotrack": matrices,
        "final_estimates_max_abs_diff_vs_egotrack": agreement,
        "final_estimates_max_abs_value": scale,
        "agreement_rtol": AGREEMENT_RTOL,
        "all_agree": not disagreements,
        "disagreements": disagreements,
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
          f"interleaved repeats (median in --json), each sample calibrated to about "
          f"{settings.min_time * 1e3:.0f} ms of calls")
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
    print("\negotrack (one fused ekf.step per time step for all N tracks), its NumPy backend, and the hand-written "
          "NumPy references (stacked matrices; structure-of-arrays)")
    print(head)
    for r in res["sizes"].values():
        print(_row(r["egotrack"]["label"], r["egotrack"], fp_rate))
        print(_row("  " + r["numpy_backend"]["label"], r["numpy_backend"], fp_rate))
        print(_row("  " + r["numpy_batched"]["label"] + " (no checks, ref.)", r["numpy_batched"], fp_rate))
        print(_row("  " + r["numpy_soa"]["label"] + " (Joseph, NIS)", r["numpy_soa"], fp_rate))
        print(_row("  " + r["numpy_soa_simple"]["label"], r["numpy_soa_simple"], fp_rate))
    print("\nmodel C (relative CTRA target, CTRA ego input + P_ego, relative position), egotrack (numba); ratio vs "
          "FilterPy KF on the WNJ model (a different, linear model) for scale")
    print(head)
    for r in res["sizes"].values():
        print(_row(r["model_c"]["label"], r["model_c"], fp_rate))

    print("\nagreement after K steps, max |difference| vs egotrack (same tracks):")
    sc = res["final_estimates_max_abs_value"]
    labels = {**{k: v["label"] for k, v in res["peers"].items()}, "numpy_batched": "NumPy batched (ref.)",
              "numpy_backend": "egotrack numpy backend", "numpy_soa": "NumPy SoA hand-written",
              "numpy_soa_simple": "NumPy SoA simple form"}
    for key, a in res["final_estimates_max_abs_diff_vs_egotrack"].items():
        print(f"  {labels[key]:<32}{a['tracks']:>6} tracks   mean {a['x']:.1e}   covariance {a['P']:.1e}")
    print(f"  (largest |mean| {sc['x']:.1e}, largest |covariance entry| {sc['P']:.1e})")
    if res["disagreements"]:
        print(f"  DISAGREE beyond {res['agreement_rtol']:.0e} of the largest value:")
        for line in res["disagreements"]:
            print("    " + line)
    else:
        print(f"  all agree to {res['agreement_rtol']:.0e} of the largest value (F, Q and every final estimate)")

    if res["breakdown"]:
        print("\nwhere the time of one fused step goes (parts timed alone, per call):")
        print(f"  {'part':<44}" + "".join(f"{'N = ' + n:>13}" for n in res["breakdown"]))
        for key in ("one_step", "checks", "allocation", "kernel", "result"):
            label = next(iter(res["breakdown"].values()))[key]["label"]
            print(f"  {label:<44}" + "".join(f"{fmt_time(p[key]['best_s_per_call']):>13}"
                                              for p in res["breakdown"].values()))
        rest = [p["one_step"]["best_s_per_call"] - sum(p[k]["best_s_per_call"] for k in PARTS)
                for p in res["breakdown"].values()]
        print(f"  {'the rest (calls between the parts; < 0: noise)':<44}" + "".join(f"{fmt_time(r):>13}" for r in rest))
    mem = res["memory"]
    print(f"\nmemory: {mem['bytes_per_track_step']} B per track-step through the kernel; main memory (a "
          f"{DRAM_COPY_BYTES / 1e6:.0f} MB copy) {mem['copy_bandwidth_bytes_per_s'] / 1e9:.1f} GB/s -> ceiling "
          f"{fmt_rate(mem['ceiling_track_steps_per_s'])}, egotrack's step at the largest N reaches "
          f"{mem['fraction_of_ceiling_at_largest_n']:.0%} of it; but a step's working set stays in cache, so the "
          "ceiling that applies is a copy of the same bytes:")
    for n, bw in mem["working_set_copy_bandwidth_bytes_per_s"].items():
        print(f"  N = {n:>6}: {int(n) * mem['bytes_per_track_step'] / 1e6:5.2f} MB per step, copied at {bw / 1e9:5.1f} "
              f"GB/s -> ceiling {fmt_rate(bw / mem['bytes_per_track_step'])}, egotrack's step reaches "
              f"{mem['fraction_of_working_set_ceiling'][n]:.0%} of it")
    lim = res["numpy_limit"]
    per = lim["s_per_element"]
    print(f"\nNumPy's own limit at N = {lim['n']}: element operations per track-step counted in one step (an "
          f"ndarray subclass tallies every ufunc and where), np.add timed in this run at {per['row'] * 1e9:.2f} ns "
          f"per element on ({lim['n']},) rows and {per['block'] * 1e9:.2f} ns on a ({lim['block_rows']}, {lim['n']}) "
          "block; "
          "the ceiling is the block rate with no cost per call:")
    print(f"  {'step':<34}{'NumPy calls':>12}{'element ops':>13}{'at row rate':>13}{'ceiling':>11}{'measured':>10}")
    measured = {"numpy_backend": res["numpy_backend_speedup_vs_filterpy"].get(str(lim["n"])),
                "numpy_soa": res["sizes"][str(lim["n"])]["numpy_soa_speedup_vs_filterpy"],
                "numpy_soa_simple": res["sizes"][str(lim["n"])]["numpy_soa_simple_speedup_vs_filterpy"]}
    names = {"numpy_backend": "egotrack numpy backend", "numpy_soa": "hand-written SoA (Joseph, NIS)",
             "numpy_soa_simple": "hand-written SoA simple form"}
    for key, w in lim["steps"].items():
        print(f"  {names[key]:<34}{w['calls_per_step']:>12}{w['element_ops_per_track_step']:>13.0f}"
              f"{w['row_rate_speedup_vs_filterpy']:>12.1f}x{w['ceiling_speedup_vs_filterpy']:>10.1f}x"
              f"{measured[key]:>9.1f}x")
    print(f"compilation: first call in a fresh process as on a fresh install (egotrack's and numba's caches empty) "
          f"{res['first_call_compile_s']:.2f} s (IR, code, numba), with both warm {res['cached_load_s']:.3f} s, with "
          f"only egotrack's folder empty (the kernels alone) {res['first_call_compile_kernels_only_s']:.2f} s; the "
          f"setup before it (imports, model, sensor, filter: numba is imported, and compiles the package's checks, "
          f"when the filter checks V) {res['setup_cold_s']:.2f} s cold, {res['setup_warm_s']:.2f} s warm; so a fresh "
          f"install compiles for about {res['fresh_install_compile_s']:.2f} s before its first step returns")

    print("\nspeed-up per track-step over FilterPy KalmanFilter, same run (the headline):")
    print(f"  {'N':>7}{'WNJ':>11}{'WNJ numpy':>12}{'model C':>11}{'NumPy batched ref.':>21}"
          f"{'NumPy SoA (Joseph)':>21}{'SoA simple':>13}")
    for n, r in res["sizes"].items():
        print(f"  {n:>7}{r['speedup_vs_filterpy']:>10.2f}x{r['numpy_backend_speedup_vs_filterpy']:>11.2f}x"
              f"{r['model_c_speedup_vs_filterpy']:>10.2f}x{r['numpy_batched_speedup_vs_filterpy']:>20.2f}x"
              f"{r['numpy_soa_speedup_vs_filterpy']:>20.2f}x{r['numpy_soa_simple_speedup_vs_filterpy']:>12.2f}x")
    sp, npb, mc = res["speedup_vs_filterpy"], res["numpy_backend_speedup_vs_filterpy"], res["model_c_track_steps_per_s"]
    aims = [(sp, "1000", 200.0, "WNJ at N = 1000 >= 200x FilterPy"), (sp, "1", 3.0, "WNJ at N = 1 >= 3x FilterPy"),
            (npb, "1000", 100.0, "NumPy backend at N = 1000 >= 100x FilterPy"),
            (res["model_c_speedup_vs_filterpy"], "1", 1.0, "model C at N = 1 >= 1x FilterPy's linear KF")]
    for table, n, goal, text in aims:
        if n in table:
            print(f"aim: {text}: {'reached' if table[n] >= goal else 'NOT reached'} ({table[n]:.2f}x)")
    if "1000" in mc:
        print(f"aim: model C at N = 1000 >= 2e6 track-steps/s: {'reached' if mc['1000'] >= 2e6 else 'NOT reached'} "
              f"({mc['1000']:.3g}/s)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps, tracks and repeats (about 30 s)")
    parser.add_argument("--json", metavar="FILE", help="write all figures to FILE")
    args = parser.parse_args(argv)
    settings = QUICK if args.quick else FULL

    t0 = time.perf_counter()
    res = bench(settings)
    report(res, settings)
    print(f"\n(benchmark wall time {time.perf_counter() - t0:.0f} s)")
    status = 0 if res["all_agree"] else 1  # a peer that computes something else voids the ratios
    if args.json:
        doc = {"model": WHITE_NOISE_JERK.name, "model_c": "C", "dt": DT, "seed": SEED, "q_jerk": Q_JERK,
               "sigma_pos": SIGMA_POS, "settings": asdict(settings),
               "statistic": "best of repeats (median also given)", "python": platform.python_version(),
               "numpy": np.__version__, "filterpy": filterpy.__version__, "stonesoup": stonesoup.__version__,
               "machine": platform.machine(), "cpus": os.cpu_count(), "argv": sys.argv[1:], **res}
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=2)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
