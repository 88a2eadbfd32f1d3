"""The batched EKF Rauch-Tung-Striebel smoother.

Independent truths: FilterPy's ``KalmanFilter.rts_smoother`` on a linear-Gaussian case (white-
noise-jerk target, ego at rest, no ego noise: the relative model is then linear), with missing
measurements; Monte Carlo NEES consistency on data simulated from a nonlinear model's own
dynamics with ego input noise (model C; the per-step M n degrees of freedom of
tests/test_filters.py); batched equals one track at a time.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

import egotrack as et
from egotrack.errors import InputError
from egotrack.filters import EgoEstimator, Gaussian, History, relative_ekf, run_filter
from egotrack.filters.smoother import (
    iterated_rts_smoother,
    linearized_pass,
    rts_smoother,
    rts_smoother_many,
    step_grid,
)
from egotrack.geometry import wrap_angle

DT = 0.04


def linear_case(name: str, K: int, N: int, seed: int):
    """Model *name* with the ego at rest (no yaw rate, speed, acceleration; no ego noise): the
    relative dynamics are linear and time invariant."""
    rng = np.random.default_rng(seed)
    model = et.relative_model(name)
    V = np.diag([40.0, 40.0, 0.0, 0.0])
    xe = np.zeros((K, N, 6))
    xe[..., 2] = rng.uniform(-3, 3, N)  # any global heading
    x = np.zeros((K, N, 6))
    x[0] = rng.normal(size=(N, 6)) * [20, 5, 8, 2, 1, 1]
    for k in range(1, K):
        noise = np.column_stack([rng.normal(size=(N, 2)) * np.sqrt(40.0), np.zeros((N, 2))])
        x[k] = model.transition(x[k - 1], xe[k - 1], DT, noise)
    sensor = et.sensors.relative_position(model, [0.5, 0.7])
    z = x[..., :2] + rng.normal(size=(K, N, 2)) * [0.5, 0.7]
    mask = rng.uniform(size=(K, N)) > 0.2
    P0 = np.diag([0.25, 0.49, 64.0, 4.0, 1.0, 1.0])
    return model, V, xe, x, sensor, z, mask, P0


def filterpy_reference(A, Q, R, P0, x0, z, mask):
    """FilterPy's Kalman filter and rts_smoother on the linear case: the independent reference
    (the tests that call it skip, naming FilterPy, where it is not installed)."""
    filterpy = pytest.importorskip("filterpy.kalman")
    kf = filterpy.KalmanFilter(dim_x=6, dim_z=2)
    kf.F, kf.Q, kf.H, kf.R, kf.P, kf.x = A, Q, np.eye(2, 6), R, P0.copy(), x0.copy()
    xs, Ps = [kf.x.copy()], [kf.P.copy()]
    for k in range(1, len(z)):
        kf.predict()
        kf.update(z[k] if mask[k] else None)
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    K = len(z)
    return kf.rts_smoother(np.array(xs), np.array(Ps), [A] * K, [Q] * K)[:2]


@pytest.mark.parametrize("name", ["A", "B"])
def test_linear_case_equals_filterpy_rts_smoother(name):
    K, N = 80, 4
    model, V, xe, x, sensor, z, mask, P0 = linear_case(name, K, N, seed=3)
    ekf = relative_ekf(model, V)
    x0 = x[0] + np.random.default_rng(4).normal(size=(N, 6)) @ np.linalg.cholesky(P0).T
    p_ego = np.zeros((K, N, 6, 6))
    hist = run_filter(ekf, Gaussian(x0, np.broadcast_to(P0, (N, 6, 6)).copy()), np.full(K, DT), z, sensor,
                      x_ego=xe, P_ego=p_ego, mask=mask)
    smooth = rts_smoother(ekf, hist, np.full(K, DT), x_ego=xe, P_ego=p_ego)
    for j in range(N):
        _, A, _, G = model.linearize(x[0, j:j + 1], xe[0, j:j + 1], DT)
        ref_x, ref_P = filterpy_reference(A[0], G[0] @ V @ G[0].T, sensor.R, P0, x0[j], z[:, j], mask[:, j])
        np.testing.assert_allclose(smooth.x[:, j], ref_x, rtol=0, atol=1e-9 * np.max(np.abs(ref_x)))
        np.testing.assert_allclose(smooth.P[:, j], ref_P, rtol=0, atol=1e-9 * np.max(np.abs(ref_P)))


def test_iterated_smoother_on_a_linear_case_is_the_rts_smoother():
    """Gauss-Newton on a linear-Gaussian problem: the RTS smoother is already the exact solution,
    so every iteration returns it again (and the linearised filter about any nominal is the
    Kalman filter itself)."""
    K, N = 60, 3
    model, V, xe, x, sensor, z, mask, P0 = linear_case("B", K, N, seed=6)
    ekf = relative_ekf(model, V)
    p_ego = np.zeros((K, N, 6, 6))
    start = Gaussian(x[0].copy(), np.broadcast_to(P0, (N, 6, 6)).copy())
    hist = run_filter(ekf, start, np.full(K, DT), z, sensor, x_ego=xe, P_ego=p_ego, mask=mask)
    plain = rts_smoother(ekf, hist, DT, x_ego=xe, P_ego=p_ego)
    lp = linearized_pass(ekf, x + 3.0, DT, sensor, start, z=z, x_ego=xe, P_ego=p_ego, mask=mask)
    np.testing.assert_allclose(lp.x, hist.x, atol=1e-9 * np.abs(hist.x).max())
    it = iterated_rts_smoother(ekf, start, DT, z, sensor, x_ego=xe, P_ego=p_ego, mask=mask, iterations=2)
    np.testing.assert_allclose(it.x, plain.x, atol=1e-9 * np.abs(plain.x).max())
    np.testing.assert_allclose(it.P, plain.P, atol=1e-9 * np.abs(plain.P).max())
    with pytest.raises(InputError, match="iterations"):
        iterated_rts_smoother(ekf, start, DT, z, sensor, x_ego=xe, P_ego=p_ego, iterations=-1)
    # z[0] is not used, as in run_filter (it had been refused when NaN; a fuzzing review); a bad
    # later measurement is named by its step and track
    unused = z.copy()
    unused[0] = np.nan
    again = iterated_rts_smoother(ekf, start, DT, unused, sensor, x_ego=xe, P_ego=p_ego, mask=mask, iterations=2)
    np.testing.assert_array_equal(again.x, it.x)
    bad = z.copy()
    bad[5, 2, 1] = np.inf
    bad[7, 0, 0] = np.nan
    with pytest.raises(InputError, match="z: non-finite measurement at step 5, track 2"):
        linearized_pass(ekf, x, DT, sensor, start, z=bad, x_ego=xe, P_ego=p_ego)


def test_batched_equals_one_track_at_a_time_and_a_scalar_step_equals_the_array():
    K, N = 40, 3
    model, V, xe, x, sensor, z, mask, P0 = linear_case("B", K, N, seed=5)
    ekf = relative_ekf(model, V)
    x0 = x[0].copy()
    P_ego = np.zeros((K, N, 6, 6))
    hist = run_filter(ekf, Gaussian(x0, np.broadcast_to(P0, (N, 6, 6)).copy()), np.full(K, DT), z, sensor,
                      x_ego=xe, P_ego=P_ego, mask=mask)
    whole = rts_smoother(ekf, hist, DT, x_ego=xe, P_ego=P_ego)
    for j in range(N):
        one = History(hist.x[:, j:j + 1], hist.P[:, j:j + 1], hist.nis[:, j:j + 1], hist.log_likelihood[:, j:j + 1],
                      hist.innovation[:, j:j + 1])
        s = rts_smoother(ekf, one, np.full(K, DT), x_ego=xe[:, j:j + 1], P_ego=P_ego[:, j:j + 1])
        np.testing.assert_allclose(s.x[:, 0], whole.x[:, j], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s.P[:, 0], whole.P[:, j], rtol=1e-12, atol=1e-14)


def test_several_models_smoothed_together_equal_each_alone():
    """rts_smoother_many puts B's and C's tracks side by side in one backward loop, with C's
    heading wrapped and B's components not: the same as smoothing each alone."""
    from test_filters import P_EGO, V_EGO, V_TARGET, run_target_filter, simulate_own_model

    K = 40
    model_b, V, xe, x, sensor, z, mask, P0 = linear_case("B", K, 3, seed=2)
    ekf_b = relative_ekf(model_b, V)
    pe_b = np.zeros((K, 3, 6, 6))
    hist_b = run_filter(ekf_b, Gaussian(x[0], np.broadcast_to(P0, (3, 6, 6)).copy()), np.full(K, DT), z, sensor,
                        x_ego=xe, P_ego=pe_b, mask=mask)
    rng = np.random.default_rng(12)
    model_c, rel, _, ego_est = simulate_own_model("C", 4, K, rng)
    _, hist_c = run_target_filter("C", rel, ego_est, rng)
    ekf_c = relative_ekf(model_c, np.diag([*np.diag(V_TARGET["C"]), *np.diag(V_EGO)]))
    pe_c = np.broadcast_to(P_EGO, (K, 4, 6, 6))
    together = rts_smoother_many([(ekf_b, hist_b, DT, xe, pe_b), (ekf_c, hist_c, DT, ego_est, pe_c)])
    for s, alone in zip(together, (rts_smoother(ekf_b, hist_b, DT, x_ego=xe, P_ego=pe_b),
                                   rts_smoother(ekf_c, hist_c, DT, x_ego=ego_est, P_ego=pe_c)), strict=True):
        np.testing.assert_allclose(s.x, alone.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s.P, alone.P, rtol=1e-12, atol=1e-14)
    assert np.all(np.abs(together[1].x[..., 2]) <= np.pi)


def test_smoother_is_consistent_on_a_nonlinear_model_with_ego_input_noise():
    """Model C simulated from its own dynamics (tests/test_filters.py): the smoothed NEES lies in
    the per-step M n interval, the smoothed covariance is below the filtered one, and so is the
    position error."""
    from test_filters import run_target_filter, simulate_own_model

    rng = np.random.default_rng(3)
    n, k = 100, 150
    model, rel, _, ego_est = simulate_own_model("C", n, k, rng)
    from test_filters import P_EGO, V_EGO, V_TARGET

    _, hist = run_target_filter("C", rel, ego_est, rng)
    ekf = relative_ekf(model, np.diag([*np.diag(V_TARGET["C"]), *np.diag(V_EGO)]))
    smooth = rts_smoother(ekf, hist, np.full(k, DT), x_ego=ego_est, P_ego=np.broadcast_to(P_EGO, (k, n, 6, 6)))
    e = rel - smooth.x
    e[..., 2] = wrap_angle(e[..., 2])
    nees = np.einsum("...i,...i->...", e, np.linalg.solve(smooth.P, e[..., None])[..., 0])
    lo, hi = chi2.ppf([0.025, 0.975], n * 6) / n
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    assert np.all(np.linalg.eigvalsh(hist.P - smooth.P) > -1e-9)
    err_f = np.hypot(*(rel - hist.x)[..., :2].transpose(2, 0, 1))
    err_s = np.hypot(*e[..., :2].transpose(2, 0, 1))
    assert np.sqrt(np.mean(err_s**2)) < 0.9 * np.sqrt(np.mean(err_f**2))


def test_smoothing_the_ego_estimator_a_global_process():
    from test_filters import simulate_ego

    rng = np.random.default_rng(8)
    est = EgoEstimator()
    n, k = 60, 100
    truth, z = simulate_ego(n, k, rng, est.sensor)
    init = est.initial_state(z[0])
    init = Gaussian(truth[0] + rng.normal(size=(n, 6)) @ np.linalg.cholesky(init.P[0]).T, init.P)
    hist = run_filter(est.ekf, init, np.full(k, DT), z, est.sensor)
    smooth = rts_smoother(est.ekf, hist, DT)
    e = truth - smooth.x
    e[..., 2] = wrap_angle(e[..., 2])
    nees = np.einsum("...i,...i->...", e, np.linalg.solve(smooth.P, e[..., None])[..., 0])
    lo, hi = chi2.ppf([0.025, 0.975], n * 6) / n
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    # the speed, which is measured, is known better with the future measurements too
    assert np.all(smooth.P[:-1, :, 4, 4] < hist.P[:-1, :, 4, 4])


def _forward_pass(K: int, N: int):
    """The linear case of model B (seed 1) run forward: (ekf, x, xe, p_ego, sensor, z, P0, history)."""
    model, V, xe, x, sensor, z, _, P0 = linear_case("B", K, N, seed=1)
    ekf = relative_ekf(model, V)
    p_ego = np.zeros((K, N, 6, 6))
    hist = run_filter(ekf, Gaussian(x[0], np.broadcast_to(P0, (N, 6, 6)).copy()), np.full(K, DT), z, sensor,
                      x_ego=xe, P_ego=p_ego)
    return ekf, x, xe, p_ego, sensor, z, P0, hist


def test_bad_arguments_are_named_and_one_step_passes_through():
    K, N = 10, 2
    ekf, _, xe, p_ego, _, _, _, hist = _forward_pass(K, N)
    with pytest.raises(InputError, match="record_covariance"):
        rts_smoother(ekf, History(hist.x, None, hist.nis, hist.log_likelihood, hist.innovation), DT, x_ego=xe,
                     P_ego=p_ego)
    with pytest.raises(InputError, match="dt"):
        rts_smoother(ekf, hist, np.full(K + 1, DT), x_ego=xe, P_ego=p_ego)
    with pytest.raises(InputError, match="dt"):
        rts_smoother(ekf, hist, np.r_[DT, -DT, np.full(K - 2, DT)], x_ego=xe, P_ego=p_ego)
    with pytest.raises(InputError, match="x_ego"):
        rts_smoother(ekf, hist, DT, x_ego=xe[1:], P_ego=p_ego)
    with pytest.raises(InputError, match="ego estimate"):
        rts_smoother(ekf, hist, DT)
    with pytest.raises(InputError, match="ExtendedKalmanFilter"):
        rts_smoother("ekf", hist, DT)
    with pytest.raises(InputError, match="dt"):
        step_grid(np.ones((K, N + 1)), K, N)
    lists = History(hist.x.tolist(), hist.P.tolist(), hist.nis, hist.log_likelihood, hist.innovation)
    np.testing.assert_array_equal(rts_smoother(ekf, lists, DT, x_ego=xe, P_ego=p_ego).x,  # (an AttributeError; review)
                                  rts_smoother(ekf, hist, DT, x_ego=xe, P_ego=p_ego).x)
    one = History(hist.x[:1], hist.P[:1], hist.nis[:1], hist.log_likelihood[:1], hist.innovation[:1])
    s = rts_smoother(ekf, one, DT, x_ego=xe[:1], P_ego=p_ego[:1])
    np.testing.assert_array_equal(s.x, hist.x[:1])


def test_a_run_of_another_models_filter_is_refused():
    """Model B's run smoothed with model A's filter (both six components) had given wrong numbers
    silently (review); a run carries its filter's state space. A user's History of the same
    arrays is the user's to vouch for, as a user's Gaussian is."""
    K, N = 6, 2
    ekf, _, xe, p_ego, _, _, _, hist = _forward_pass(K, N)
    model_a = et.relative_model("A")
    other = relative_ekf(model_a, np.eye(model_a.n_noise))
    with pytest.raises(InputError, match=r"history: a run of another model's filter \(state space"):
        rts_smoother(other, hist, DT, x_ego=xe, P_ego=p_ego)
    users = History(hist.x, hist.P, hist.nis, hist.log_likelihood, hist.innovation)
    assert rts_smoother(other, users, DT, x_ego=xe, P_ego=p_ego).x.shape == hist.x.shape
    rts_smoother(ekf, hist, DT, x_ego=xe, P_ego=p_ego)


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_an_exactly_singular_prediction_is_smoothed_with_the_pseudo_inverse(backend):
    """Components known exactly (accelerations of variance 0, no noise): the predicted covariances
    are singular, and the RTS smoother, whose solve raised LinAlgError (found by review), takes
    the pseudo-inverse's gain. The reference is the same smoother from a start of variance 1e-12
    instead of 0, whose solves go through: the two agree to that size."""
    K, N = 12, 2
    _, _, xe, x, sensor, z, mask, _ = linear_case("B", K, N, seed=3)
    model = et.relative_model("B", backend=backend)
    ekf = relative_ekf(model, np.zeros((4, 4)))  # no noise: the accelerations stay known exactly
    P0 = np.diag([0.25, 0.49, 64.0, 4.0, 0.0, 0.0])
    p_ego = np.zeros((K, N, 6, 6))
    hist = run_filter(ekf, Gaussian(x[0], np.broadcast_to(P0, (N, 6, 6)).copy()), np.full(K, DT), z, sensor,
                      x_ego=xe, P_ego=p_ego, mask=mask)
    got = rts_smoother(ekf, hist, DT, x_ego=xe, P_ego=p_ego)
    assert np.all(np.isfinite(got.x)) and np.all(np.isfinite(got.P))
    near = np.diag([0.25, 0.49, 64.0, 4.0, 1e-12, 1e-12])
    ref_hist = run_filter(ekf, Gaussian(x[0], np.broadcast_to(near, (N, 6, 6)).copy()), np.full(K, DT), z, sensor,
                          x_ego=xe, P_ego=p_ego, mask=mask)
    ref = rts_smoother(ekf, ref_hist, DT, x_ego=xe, P_ego=p_ego)
    np.testing.assert_allclose(got.x, ref.x, atol=1e-5)
    np.testing.assert_allclose(got.P, ref.P, atol=1e-5)
    np.testing.assert_array_equal(got.P[:, :, 4:, 4:], 0.0)  # known exactly throughout


def test_the_smoothers_name_a_fault_by_step_and_track():
    """A bad dt or history mean is named by its step and track, not by a row of the flattened
    (K - 1) N steps (found by review: "track 4" for step 3, track 0); iterations=True is refused."""
    K, N = 6, 2
    ekf, x, xe, p_ego, sensor, z, P0, hist = _forward_pass(K, N)
    dt = np.full(K, DT)
    dt[3] = np.nan
    with pytest.raises(InputError, match=r"dt: .*step 3, track 0 has nan"):
        rts_smoother(ekf, hist, dt, x_ego=xe, P_ego=p_ego)
    bad = np.array(hist.x)
    bad[2, 1, 0] = np.nan
    with pytest.raises(InputError, match=r"history.x: non-finite entry nan at step 2, track 1"):
        rts_smoother(ekf, History(bad, hist.P, hist.nis, hist.log_likelihood, hist.innovation), DT, x_ego=xe,
                     P_ego=p_ego)
    with pytest.raises(InputError, match="iterations"):
        iterated_rts_smoother(ekf, Gaussian(x[0], np.broadcast_to(P0, (N, 6, 6))), DT, z, sensor, x_ego=xe,
                              P_ego=p_ego, iterations=True)


def test_the_ego_estimator_starts_an_unmeasured_channel_at_its_prior():
    """Without a speed channel the speed starts at 0 with the unmeasured prior's 30 m/s, not the
    measured channel's 1 m/s (a NEES of 400 at 20 m/s, found by review); a sensor of another model
    is refused when the estimator is made, not at its first update."""
    from egotrack.defaults import EGO_INITIAL_SIGMA, unmeasured_sigma

    est = EgoEstimator(et.sensors.proprioceptive(speed=None))
    sigma = np.sqrt(np.diag(est.initial_state(np.array([[0.1, 0.0, 2.0]])).P[0]))
    assert sigma[4] == unmeasured_sigma("v") and sigma[3] == EGO_INITIAL_SIGMA["psi_dot"]
    assert np.sqrt(EgoEstimator().initial_state(np.array([[0.1, 20.0, 0.0, 2.0]])).P[0, 4, 4]) == EGO_INITIAL_SIGMA["v"]
    with pytest.raises(InputError, match="built for another model"):
        EgoEstimator(et.sensors.relative_position(et.relative_model("C")))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 6), st.integers(0, 5), st.integers(0, 2**32 - 1), st.booleans())
def test_compiled_backward_recursion_is_the_numpy_form(K, N, seed, means):
    """The compiled recursion (filters on the numba backend) against the NumPy loop: random
    SPD covariances and transitions, per-track angle components, with and without means."""
    from egotrack.filters.smoother import rts_backward

    rng = np.random.default_rng(seed)
    n = 4

    def spd(*lead):
        L = rng.normal(size=(*lead, n, n))
        return L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(n)

    P, P_pred, A = spd(K, N), spd(K - 1, N), np.eye(n) + 0.3 * rng.normal(size=(K - 1, N, n, n))
    x, x_pred = (rng.uniform(-4, 4, size=(K, N, n)), rng.uniform(-4, 4, size=(K - 1, N, n))) if means else (None, None)
    angles = rng.random((N, n)) < 0.4
    want = rts_backward(P, P_pred, A, x, x_pred, angles)
    got = rts_backward(P, P_pred, A, x, x_pred, angles, compiled=True)
    # the covariances to 1e-10 of their largest entry (measured over 6000 random cases: at most 7.4e-12;
    # the random gains amplify the two forms' different rounding)
    assert np.allclose(got[1], want[1], rtol=1e-10, atol=1e-10 * max(1.0, np.abs(want[1]).max(initial=0)))
    assert np.array_equal(got[1], np.swapaxes(got[1], -1, -2))
    if means:
        # to rounding of the means' scale (the gains come from two solvers, LAPACK's and the compiled one),
        # times how much the recursion amplifies it: random P_pred, A and P (not P_pred = A P Aᵀ + Q) can
        # give gains C_k of norm 10³ (seed 107: Π(1 + |C_k|) = 2.7e7, difference 4.5e-10; measured over
        # 3000 seeds the difference stays below 1.2e-15 of this bound)
        gains = P[:-1] @ np.swapaxes(A, -1, -2) @ np.linalg.inv(P_pred) if K > 1 else np.zeros((0, N, n, n))
        amplification = np.prod(1 + np.linalg.norm(gains, 2, axis=(-2, -1)), axis=0).max(initial=1.0)
        scale = max(1.0, np.abs(want[0]).max(initial=0))
        assert np.allclose(wrap_angle(got[0] - want[0]), 0.0, atol=1e-13 * amplification * scale)
    else:
        assert got[0] is None and want[0] is None
    if K > 1 and N > 0:  # a prediction shared by the tracks (broadcast), as the NumPy form takes it
        shared = (P, P_pred[:, :1], A[:, :1], x, None if x_pred is None else x_pred[:, :1], angles)
        want, got = rts_backward(*shared), rts_backward(*shared, compiled=True)
        assert np.allclose(got[1], want[1], rtol=1e-11, atol=1e-11 * max(1.0, np.abs(want[1]).max()))


def test_a_global_models_smoother_refuses_an_ego_and_names_ego_faults_by_step_and_track():
    """rts_smoother and the linearised pass check the ego per step and track (a fault names
    both), and a global model's filter, which has no use for an ego, refuses one (an empty one,
    as run_filter takes, goes through)."""
    from egotrack.filters import global_ekf
    from egotrack.sensors import compile_sensor
    from egotrack.symbolic.models import WHITE_NOISE_JERK

    xs, _ = WHITE_NOISE_JERK.symbols()
    sensor = compile_sensor("position", ("x", "y"), [xs[0], xs[1]], list(xs), [], 0.09 * np.eye(2))
    ekf = global_ekf(WHITE_NOISE_JERK, V=np.eye(2))
    k, n = 4, 3
    rng = np.random.default_rng(3)
    z = rng.normal(size=(k, n, 2))
    dt = np.full(k, DT)
    hist = run_filter(ekf, Gaussian(np.zeros((n, 6)), np.broadcast_to(np.eye(6), (n, 6, 6)).copy()), dt, z, sensor)
    with pytest.raises(InputError, match="no ego"):
        rts_smoother(ekf, hist, DT, x_ego=np.zeros((k, n, 6)))
    plain = rts_smoother(ekf, hist, DT)
    empty = rts_smoother(ekf, hist, DT, x_ego=np.zeros((k, n, 0)), P_ego=np.zeros((k, n, 0, 0)))
    np.testing.assert_array_equal(empty.x, plain.x)
    model, V, xe, _, rel_sensor, zr, mask, P0 = linear_case("B", k, n, seed=2)
    rel = relative_ekf(model, V)
    start = Gaussian(np.zeros((n, 6)), np.broadcast_to(P0, (n, 6, 6)).copy())
    p_ego = np.zeros((k, n, 6, 6))
    h = run_filter(rel, start, dt, zr, rel_sensor, x_ego=xe, P_ego=p_ego, mask=mask)
    bad = p_ego.copy()
    bad[1, 2, 0, 0] = -1.0
    with pytest.raises(InputError, match="P_ego.*step 1, track 2"):
        rts_smoother(rel, h, DT, x_ego=xe, P_ego=bad)


def test_a_users_history_is_checked_in_full_and_a_runs_own_is_taken_as_it_is(monkeypatch):
    """A History that did not come from a run (built by hand, or a dataclasses.replace of a run's)
    is checked like any estimate a user hands in: a non-finite mean or a covariance that is not
    symmetric positive semi-definite is an InputError naming the array, step and track, and the
    history is left as it was; the same arrays in a run's own history smooth as they are."""
    import copy as copying
    import dataclasses
    import pickle

    from egotrack import validation
    from egotrack.filters.core import is_produced

    K, N = 8, 3
    ekf, _, xe, p_ego, _, _, _, hist = _forward_pass(K, N)
    assert is_produced(hist) and is_produced(copying.copy(hist))  # (the same read-only arrays)
    with pytest.raises(ValueError, match="read-only"):  # a run's own cannot be changed in place (review)
        hist.P[3, 1, 0, 0] = -1.0
    for other in (copying.deepcopy(hist), pickle.loads(pickle.dumps(hist))):  # writable arrays: checked
        assert not is_produced(other)
    checked = []
    real = validation.covariance_per_step

    def recording(name, *args, **kwargs):
        checked.append(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(validation, "covariance_per_step", recording)
    want = rts_smoother(ekf, hist, DT, x_ego=xe, P_ego=p_ego)
    assert "history.P" not in checked  # a run's own history is taken as it is
    copy = dataclasses.replace(hist)
    assert not is_produced(copy)
    same = rts_smoother(ekf, copy, DT, x_ego=xe, P_ego=p_ego)  # checked, and smoothed alike
    assert "history.P" in checked
    np.testing.assert_array_equal(same.x, want.x)
    np.testing.assert_array_equal(same.P, want.P)
    bad_P = hist.P.copy()
    bad_P[3, 1, 0, 0] = -1.0  # not positive semi-definite
    bad_x = hist.x.copy()
    bad_x[K - 1, 2, 4] = np.nan  # the last step: the predictions never read it
    for field, value, where in (("P", bad_P, "step 3, track 1"), ("x", bad_x, f"step {K - 1}, track 2")):
        before = value.copy()
        user = dataclasses.replace(hist, **{field: value})
        with pytest.raises(InputError, match=rf"history\.{field}.*{where}"):
            rts_smoother(ekf, user, DT, x_ego=xe, P_ego=p_ego)
        np.testing.assert_array_equal(value, before)
