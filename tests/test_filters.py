"""The batched EKF, the ego estimator, sensors and initialisation.

Consistency follows Bar-Shalom (Estimation with Applications to Tracking and Navigation,
sec. 5.4), on data simulated from the filter's own model with M independent runs of K steps:

* NIS: the innovations of a consistent filter are white, so M*K times the Monte Carlo and time
  average of NIS is chi-square with M*K*m degrees of freedom: it must lie in that 95% interval.
* NEES: estimation errors are correlated in time, so the M*K*n interval would be too narrow.
  At each step, M times the Monte Carlo average is chi-square with M*n degrees of freedom; the
  time average of those averages must lie in that (wider, valid) 95% interval.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

import egotrack as et
from egotrack import sensors
from egotrack.analysis.metrics import canonical_heading
from egotrack.compiled.global_model import GlobalTransition
from egotrack.defaults import PAPER_CTRA_NOISE
from egotrack.filters import (
    EgoEstimator,
    ExtendedKalmanFilter,
    Gaussian,
    initialize_paper,
    initialize_two_point,
    relative_ekf,
    run_filter,
)
from egotrack.geometry import wrap_angle as wrap

DT = 0.04
P_EGO = np.diag([0.0, 0.0, 1e-4, 0.01**2, 0.1**2, 0.2**2])  # ego estimate error (truth + white noise)
V_EGO = np.diag(PAPER_CTRA_NOISE)
V_TARGET = {"A": np.diag([50.0, 50.0]), "B": np.diag([50.0, 50.0]), "C": np.diag([0.3, 4.0])}
R_POS = np.diag([0.3**2, 0.3**2])


def chi2_interval(dof: int, samples: int) -> tuple[float, float]:
    return chi2.ppf(0.025, dof) / samples, chi2.ppf(0.975, dof) / samples


def initial_truth(name: str, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    ego = np.column_stack([np.zeros(n), np.zeros(n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.2, 0.2, n),
                           rng.uniform(12, 25, n), rng.uniform(-1, 1, n)])
    if name == "C":
        rel = np.column_stack([rng.uniform(15, 50, n), rng.uniform(-8, 8, n), rng.uniform(-0.3, 0.3, n),
                               rng.uniform(-0.2, 0.2, n), rng.uniform(12, 25, n), rng.uniform(-1, 1, n)])
    elif name == "B":
        rel = np.column_stack([rng.uniform(15, 50, n), rng.uniform(-8, 8, n), ego[:, 4] + rng.normal(0, 2, n),
                               rng.normal(0, 1, n), rng.normal(0, 0.5, n), rng.normal(0, 0.5, n)])
    else:
        rel = np.column_stack([rng.uniform(15, 50, n), rng.uniform(-8, 8, n), rng.normal(0, 2, n),
                               rng.normal(0, 1, n), rng.normal(0, 0.5, n), rng.normal(0, 0.5, n)])
    return rel, ego


def simulate_own_model(name: str, n: int, k: int, rng, ego_error=P_EGO):
    """Truth from the filter's own discrete model: the ego by CTRA, the target by F_rel with the
    same ego noise; the ego estimate is truth plus N(0, ego_error), drawn anew each step."""
    model = et.relative_model(name)
    ego_model = GlobalTransition("ctra")
    rel, ego = initial_truth(name, n, rng)
    rels, egos, ego_est = [rel], [ego], []
    chol_e = np.linalg.cholesky(ego_error + 1e-15 * np.eye(6))
    for _ in range(k - 1):
        nu_t = rng.multivariate_normal(np.zeros(2), V_TARGET[name], n)
        nu_e = rng.multivariate_normal(np.zeros(2), V_EGO, n)
        rels.append(model.transition(rels[-1], egos[-1], DT, np.column_stack([nu_t, nu_e])))
        egos.append(ego_model.transition(egos[-1], DT, nu_e))
    egos_a = np.stack(egos)
    ego_est = egos_a + rng.normal(size=egos_a.shape) @ chol_e.T
    return model, np.stack(rels), egos_a, ego_est


def nees(truth: np.ndarray, est: np.ndarray, P: np.ndarray, angles=()) -> np.ndarray:
    e = truth - est
    for i in angles:
        e[..., i] = wrap(e[..., i])
    return np.einsum("...i,...i->...", e, np.linalg.solve(P, e[..., None])[..., 0])


def run_target_filter(name, rel, ego_est, rng, p_ego_told=P_EGO, second_order=None):
    model = et.relative_model(name)
    sensor = sensors.relative_position(model, [0.3, 0.3])
    k, n, _ = rel.shape
    z = rel[:, :, :2] + rng.normal(size=(k, n, 2)) * 0.3
    second = (name == "A") if second_order is None else second_order
    ekf = relative_ekf(model, np.diag([*np.diag(V_TARGET[name]), *np.diag(V_EGO)]), second_order=second)
    # Start consistent: truth at step 0 is a draw from the initial estimate.
    P0 = np.diag([0.3, 0.3, 1.0, 0.5, 0.5, 0.5]) ** 2 if name != "C" else np.diag([0.3, 0.3, 0.05, 0.05, 0.5, 0.5]) ** 2
    x0 = rel[0] + rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0).T
    hist = run_filter(ekf, Gaussian(x0, np.broadcast_to(P0, (n, 6, 6)).copy()), np.full(k, DT), z, sensor,
                      x_ego=ego_est, P_ego=np.broadcast_to(p_ego_told, (k, n, 6, 6)))
    return model, hist


M_RUNS, K_STEPS = 100, 150


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_target_filters_are_consistent_with_ego_input_noise(name):
    """A needs the second-order noise terms (see the next test); B and C are consistent as
    plain first-order EKFs."""
    rng = np.random.default_rng({"A": 1, "B": 2, "C": 3}[name])
    n, k = M_RUNS, K_STEPS
    model, rel, _, ego_est = simulate_own_model(name, n, k, rng)
    _, hist = run_target_filter(name, rel, ego_est, rng)
    e = nees(rel, hist.x, hist.P, model.angle_indices)
    lo, hi = chi2_interval(n * 6, n)
    assert lo < e.mean() < hi, (e.mean(), lo, hi)
    nis = hist.nis[1:]
    lo, hi = chi2_interval(nis.size * 2, nis.size)
    assert lo < nis.mean() < hi, (nis.mean(), lo, hi)


def test_first_order_ekf_on_pure_relative_coordinates_is_inconsistent():
    """Pure relative acceleration contains -omega^2 p, quadratic in the ego's yaw-rate change
    nu_psi_ddot dt: a first-order EKF misses the mean shift -sigma^2 dt^2 p per step. With the
    paper's ego noise (1 rad^2/s^4) NEES exceeds the bound; the second-order terms restore it."""
    rng = np.random.default_rng(1)
    n, k = M_RUNS, K_STEPS
    _model, rel, _, ego_est = simulate_own_model("A", n, k, rng)
    _, first = run_target_filter("A", rel, ego_est, np.random.default_rng(5), second_order=False)
    _, second = run_target_filter("A", rel, ego_est, np.random.default_rng(5), second_order=True)
    lo, hi = chi2_interval(n * 6, n)
    assert nees(rel, first.x, first.P).mean() > hi
    assert lo < nees(rel, second.x, second.P).mean() < hi


def test_without_input_noise_the_filter_is_overconfident():
    """Ego estimate noisier than usual, and the filter told P_ego = 0: NEES far above the bound."""
    rng = np.random.default_rng(9)
    n, k = M_RUNS, K_STEPS
    noisy = np.diag([0.0, 0.0, 1e-4, 0.05**2, 1.0**2, 0.5**2])
    _model, rel, _, ego_est = simulate_own_model("B", n, k, rng, ego_error=noisy)
    _, told = run_target_filter("B", rel, ego_est, rng, p_ego_told=noisy)
    _, ignored = run_target_filter("B", rel, ego_est, rng, p_ego_told=np.zeros((6, 6)))
    lo, hi = chi2_interval(n * 6, n)
    with_input = nees(rel, told.x, told.P).mean()
    without = nees(rel, ignored.x, ignored.P).mean()
    assert lo < with_input < hi
    assert without > 1.5 * hi, without


def regulate(ego: np.ndarray) -> np.ndarray:
    """Keep a long CTRA run drivable: yaw rate and acceleration decay, speed returns to 20 m/s
    (CTRA's random walks would otherwise reach yaw rates of several rad/s within a minute)."""
    out = ego.copy()
    out[:, 3] *= 0.99
    out[:, 5] = 0.98 * out[:, 5] + DT * 0.2 * (20.0 - out[:, 4])
    return out


def simulate_ego(n, k, rng, sensor, regulated: bool = False):
    tr = GlobalTransition("ctra")
    e = np.column_stack([np.zeros(n), np.zeros(n), np.zeros(n), rng.uniform(-0.2, 0.2, n), rng.uniform(10, 25, n),
                         rng.uniform(-1, 1, n)])
    truth = [e]
    for _ in range(k - 1):
        nxt = tr.transition(truth[-1], DT, rng.multivariate_normal([0, 0], V_EGO, n))
        truth.append(regulate(nxt) if regulated else nxt)
    truth = np.stack(truth)
    z = np.stack([sensor.simulate(t, rng=rng) for t in truth])
    return truth, z


def test_ego_estimator_is_consistent_and_its_pose_is_unobservable():
    rng = np.random.default_rng(4)
    n, k = 80, 150
    est = EgoEstimator()
    truth, z = simulate_ego(n, k, rng, est.sensor)
    init = est.initial_state(z[0])
    # consistent start: truth is a draw from the initial estimate
    d0 = rng.normal(size=(n, 6)) @ np.linalg.cholesky(init.P[0]).T
    init = Gaussian(truth[0] + d0, init.P)  # consistent start: the truth is a draw from the estimate
    hist = run_filter(est.ekf, init, np.full(k, DT), z, est.sensor)
    e = nees(truth, hist.x, hist.P, (2,))
    lo, hi = chi2_interval(n * 6, n)
    assert lo < e.mean() < hi, (e.mean(), lo, hi)
    nis = hist.nis[1:]
    lo, hi = chi2_interval(nis.size * est.sensor.dim, nis.size)
    assert lo < nis.mean() < hi, (nis.mean(), lo, hi)
    var_pos = hist.P[:, :, 0, 0].mean(axis=1)
    var_heading = hist.P[:, :, 2, 2].mean(axis=1)
    assert np.all(np.diff(var_pos[10:]) > 0) and np.all(np.diff(var_heading[10:]) > 0)
    assert hist.P[-1, :, 4, 4].max() < 0.1**2  # speed is observed


def test_target_covariance_stays_bounded_while_the_ego_pose_covariance_grows():
    """The real ego estimator feeds model C for 60 s: P_ego's position and heading grow without
    bound, the target's covariance settles."""
    rng = np.random.default_rng(6)
    n, k = 20, 1500
    est = EgoEstimator()
    model = et.relative_model("C")
    ego_truth, z_ego = simulate_ego(n, k, rng, est.sensor, regulated=True)
    ego_hist = run_filter(est.ekf, Gaussian(ego_truth[0], est.initial_state(z_ego[0]).P), np.full(k, DT), z_ego,
                          est.sensor)
    # A car ahead, driven like the ego (both regulated), mapped to mixed CTRA coordinates.
    tr = GlobalTransition("ctra")
    target = ego_truth[0] + np.column_stack([rng.uniform(20, 40, n), rng.uniform(-4, 4, n), np.zeros((n, 4))])
    rel = []
    for j in range(k):
        e = ego_truth[j]
        c, s = np.cos(e[:, 2]), np.sin(e[:, 2])
        dx, dy = target[:, 0] - e[:, 0], target[:, 1] - e[:, 1]
        rel.append(np.column_stack([c * dx + s * dy, -s * dx + c * dy, wrap(target[:, 2] - e[:, 2]), target[:, 3:]]))
        target = regulate(tr.transition(target, DT, rng.multivariate_normal([0, 0], V_TARGET["C"], n)))
    rel = np.stack(rel)
    sensor = sensors.relative_position(model, [0.3, 0.3])
    z = rel[:, :, :2] + rng.normal(size=(k, n, 2)) * 0.3
    ekf = relative_ekf(model, np.diag([*np.diag(V_TARGET["C"]), *np.diag(V_EGO)]))
    hist = run_filter(ekf, initialize_paper(model, z[0], sensor.R), np.full(k, DT), z, sensor,
                      x_ego=ego_hist.x, P_ego=ego_hist.P)
    p_pos_ego = (ego_hist.P[:, :, 0, 0] + ego_hist.P[:, :, 1, 1]).mean(axis=1)
    p_heading_ego = ego_hist.P[:, :, 2, 2].mean(axis=1)
    assert np.all(np.diff(p_heading_ego[k // 10:]) > 0)
    assert p_pos_ego[-k // 10:].mean() > 10 * p_pos_ego[k // 10:k // 5].mean()
    tr = np.trace(hist.P, axis1=2, axis2=3).mean(axis=1)
    assert np.all(np.isfinite(tr)) and tr[k // 2:].max() < 2 * tr[k // 10:k // 2].max()


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["A", "B", "C"]), st.floats(0.0, 0.6))
def test_covariances_stay_symmetric_positive_definite(seed, name, dropout):
    rng = np.random.default_rng(seed)
    n, k = 8, 400
    model, rel, _, ego_est = simulate_own_model(name, n, k, rng)
    sensor = sensors.radar(model, 0.5, 0.01, 0.3)
    z = np.stack([sensor.simulate(r, e, rng) for r, e in zip(rel, ego_est, strict=True)])
    mask = rng.uniform(size=(k, n)) > dropout
    z[~mask] = np.nan
    ekf = relative_ekf(model, np.diag([*np.diag(V_TARGET[name]), *np.diag(V_EGO)]))
    p = rel[0, :, :2]
    init = initialize_paper(model, p, R_POS)
    dts = rng.uniform(0.02, 0.1, size=(k, n))
    hist = run_filter(ekf, init, dts, z, sensor, x_ego=ego_est, P_ego=np.broadcast_to(P_EGO, (k, n, 6, 6)),
                      mask=mask)
    assert np.all(np.isfinite(hist.x))
    np.testing.assert_array_equal(hist.P, np.swapaxes(hist.P, 2, 3))
    assert np.all(np.linalg.eigvalsh(hist.P) > 0)


def test_masked_tracks_keep_their_state_and_nan_is_allowed_there():
    model = et.relative_model("B")
    sensor = sensors.relative_position(model)
    ekf = relative_ekf(model, np.eye(4))
    prior = initialize_paper(model, np.array([[10.0, 1.0], [20.0, -2.0]]), R_POS)
    z = np.array([[10.5, 1.2], [np.nan, np.nan]])
    up = ekf.update(prior, z, sensor, mask=np.array([True, False]))
    np.testing.assert_array_equal(up.state.x[1], prior.x[1])
    np.testing.assert_array_equal(up.state.P[1], prior.P[1])
    assert np.isnan(up.nis[1]) and np.isfinite(up.nis[0])
    assert not np.array_equal(up.state.x[0], prior.x[0])


class TestBadInputMore:
    """Validation the reviewer asked for: mismatched sensors, initialisation, run_filter."""

    def test_sensor_of_another_model_is_refused(self):
        a, c = et.relative_model("A"), et.relative_model("C")
        ekf = relative_ekf(a, np.eye(4))
        prior = initialize_paper(a, np.array([[10.0, 1.0]]), R_POS)
        with pytest.raises(et.InputError, match="sensor: 'relative_position' was built for another model"):
            ekf.update(prior, np.array([[10.0, 1.0]]), sensors.relative_position(c))
        with pytest.raises(et.InputError, match="sensor: 'proprioceptive' was built for another model"):
            ekf.update(prior, np.array([[0.1, 10.0, 0.0, 1.0]]), sensors.proprioceptive())
        cv = et.relative_model(target="wna", coordinates="pure_relative")
        cv_ekf = relative_ekf(cv, np.eye(4))
        cv_prior = initialize_paper(cv, np.array([[10.0, 1.0]]), R_POS)
        with pytest.raises(et.InputError, match="sensor: expected a Sensor on this filter's 4-component state"):
            cv_ekf.update(cv_prior, np.array([[10.0, 1.0]]), sensors.relative_position(a))

    def test_initialisation_checks_its_arguments(self):
        m = et.relative_model("B")
        z = np.array([[10.0, 1.0], [20.0, 2.0]])
        ego = np.array([[0, 0, 0.0, 0.1, 10, 0]] * 2, dtype=float)
        with pytest.raises(et.InputError, match="dt"):
            initialize_two_point(m, z, z, np.inf, ego, R_POS)
        with pytest.raises(et.InputError, match="dt"):
            initialize_two_point(m, z, z, [0.1, 0.1], ego, R_POS)
        bad = ego.copy()
        bad[1, 4] = np.nan
        with pytest.raises(et.InputError, match="x_ego"):
            initialize_two_point(m, z, z, 0.1, bad, R_POS)
        with pytest.raises(et.InputError, match="z0, z1"):
            initialize_two_point(m, z[:1], z, 0.1, ego, R_POS)
        with pytest.raises(et.InputError, match="R"):
            initialize_paper(m, z, np.full((2, 2), np.nan))
        with pytest.raises(et.InputError, match="R"):
            initialize_paper(m, z, -np.eye(2))

    def test_run_filter_checks_mask_and_ego_lengths(self):
        m = et.relative_model("B")
        ekf = relative_ekf(m, np.eye(4))
        k, n = 5, 2
        z = np.zeros((k, n, 2))
        init = initialize_paper(m, z[0] + [10.0, 1.0], R_POS)
        ego = np.zeros((k, n, 6))
        p_ego = np.zeros((k, n, 6, 6))
        with pytest.raises(et.InputError, match="mask"):
            run_filter(ekf, init, np.full(k, DT), z, sensors.relative_position(m), x_ego=ego, P_ego=p_ego,
                       mask=np.full((k, n), 0.5))
        with pytest.raises(et.InputError, match="x_ego"):
            run_filter(ekf, init, np.full(k, DT), z, sensors.relative_position(m), x_ego=ego[:3], P_ego=p_ego)
        with pytest.raises(et.InputError, match="initial"):
            run_filter(ekf, initialize_paper(m, np.zeros((3, 2)), R_POS), np.full(k, DT), z,
                       sensors.relative_position(m), x_ego=ego, P_ego=p_ego)


    def test_run_filter_names_the_step_and_track_of_a_bad_dt_or_z_before_any_step(self, monkeypatch):
        """A bad time step or measurement in a sequence is named by its step and track, for the EKF
        and the IMM alike, before anything runs. The EKF named a flat index as the track ("track 4"
        of 3), the IMM the track without the step, after running the steps before it (found by
        review)."""
        from egotrack.filters.imm import InteractingMultipleModel

        m = et.relative_model("B")
        ekf = relative_ekf(m, np.eye(4))
        imm = InteractingMultipleModel([ekf, relative_ekf(m, 10 * np.eye(4))], [[0.9, 0.1], [0.1, 0.9]])
        k, n = 4, 3
        rng = np.random.default_rng(4)
        z = np.array([10.0, 1.0]) + rng.normal(size=(k, n, 2))
        init = initialize_paper(m, z[0], R_POS)
        ego = np.tile([0.0, 0, 0, 0.05, 15, 0], (k, n, 1))
        p_ego = np.tile(np.diag([0, 0, 1e-4, 1e-4, 1e-2, 1e-2]), (k, n, 1, 1))
        sensor = sensors.relative_position(m)
        bad_dt = np.full((k, n), DT)
        bad_dt[2, 1] = -1.0
        flat = np.full(k, DT)
        flat[3] = np.nan
        bad_z = z.copy()
        bad_z[3, 2, 0] = np.inf
        calls = []
        for name in ("_run_pair", "_run_predict"):  # every kernel call of a step (EKF or IMM mode): none may run
            real = getattr(ExtendedKalmanFilter, name)
            monkeypatch.setattr(ExtendedKalmanFilter, name,
                                lambda *a, real=real, **kw: calls.append(1) or real(*a, **kw))
        ragged = [DT, [DT, DT], DT, DT]
        for f in (ekf, imm):
            for dt, zz, message in ((bad_dt, z, r"dt: .*step 2, track 1 has -1.0"),
                                    (flat, z, r"dt: .*step 3, track 0 has nan"),
                                    (np.full(k, DT), bad_z, r"z: non-finite measurement at step 3, track 2"),
                                    (np.full((k, n), True), z, r"dt: expected seconds"),
                                    ([DT, True, DT, DT], z, r"dt: expected seconds"),
                                    (ragged, z, r"dt: expected seconds"),
                                    (np.full(0, DT), z[:0], r"z: expected at least one step")):
                with pytest.raises(et.InputError, match=message):
                    run_filter(f, init, dt, zz, sensor, x_ego=ego[:len(zz)], P_ego=p_ego[:len(zz)])
        assert not calls
        run_filter(ekf, init, np.full(k, DT), z, sensor, x_ego=ego, P_ego=p_ego)
        assert calls  # (the patch sees the kernels' calls)
        with pytest.raises(et.InputError, match="dt: expected a number of seconds"):
            ekf.predict(init, [DT, [DT]], ego[0], p_ego[0])  # a ragged dt was a bare ValueError (review)

    def test_an_imm_runs_no_tracks_with_one_step_for_all(self):
        """N = 0 with a (K,) dt: an empty history, as the EKF gives (the IMM raised IndexError)."""
        from egotrack.filters.imm import InteractingMultipleModel

        m = et.relative_model("B")
        imm = InteractingMultipleModel([relative_ekf(m, np.eye(4)), relative_ekf(m, 10 * np.eye(4))],
                                       [[0.9, 0.1], [0.1, 0.9]])
        empty = Gaussian(np.zeros((0, 6)), np.zeros((0, 6, 6)))
        for f in (imm, imm.filters[0]):
            hist = run_filter(f, empty, np.full(3, DT), np.zeros((3, 0, 2)), sensors.relative_position(m),
                              x_ego=np.zeros((3, 0, 6)), P_ego=np.zeros((3, 0, 6, 6)))
            assert hist.x.shape == (3, 0, 6)


class TestBadInput:
    model = et.relative_model("C")
    sensor = sensors.relative_position(model)
    ekf = relative_ekf(model, np.eye(4))
    prior = initialize_paper(model, np.array([[10.0, 1.0], [20.0, -2.0]]), R_POS)
    ego = np.array([[0, 0, 0.3, 0.1, 10, 0.0]] * 2)

    def test_nan_measurement_without_mask(self):
        x_before, p_before = self.prior.x.copy(), self.prior.P.copy()
        with pytest.raises(et.InputError, match="z: non-finite measurement for track 1"):
            self.ekf.update(self.prior, np.array([[10.5, 1.2], [np.nan, 0.0]]), self.sensor)
        np.testing.assert_array_equal(self.prior.x, x_before)
        np.testing.assert_array_equal(self.prior.P, p_before)

    def test_shapes_and_values(self):
        with pytest.raises(et.InputError, match="z: expected shape"):
            self.ekf.update(self.prior, np.zeros((2, 3)), self.sensor)
        with pytest.raises(et.InputError, match="mask"):
            self.ekf.update(self.prior, np.zeros((2, 2)), self.sensor, mask=np.array([1, 0]))
        with pytest.raises(et.InputError, match="dt"):
            self.ekf.predict(self.prior, -0.04, self.ego, P_EGO)
        with pytest.raises(et.InputError, match="x_ego"):
            self.ekf.predict(self.prior, 0.04, self.ego[:1], P_EGO)
        with pytest.raises(et.InputError, match="P_ego"):
            self.ekf.predict(self.prior, 0.04, self.ego, -P_EGO - np.eye(6))
        with pytest.raises(et.InputError, match="ego estimate"):
            self.ekf.predict(self.prior, 0.04)
        bad = Gaussian(self.prior.x, -self.prior.P)
        with pytest.raises(et.InputError, match="state.P"):
            self.ekf.predict(bad, 0.04, self.ego, P_EGO)
        with pytest.raises(et.InputError, match="V"):
            relative_ekf(self.model, np.eye(3))
        with pytest.raises(et.InputError, match="sigma"):
            sensors.radar(self.model, -1.0)


def test_radar_range_rate_includes_the_ego_motion_correctly():
    """Range rate from the sensor equals d|p_rel|/dt along the exact transition."""
    rng = np.random.default_rng(12)
    for name in "ABC":
        model = et.relative_model(name)
        radar = sensors.radar(model)
        rel, ego = initial_truth(name, 5, rng)
        h = 1e-5
        fwd = model.transition(rel, ego, h)
        rate = (np.hypot(fwd[:, 0], fwd[:, 1]) - np.hypot(rel[:, 0], rel[:, 1])) / h
        got = radar.h(rel, ego)[:, 2]
        np.testing.assert_allclose(got, rate, atol=1e-3)


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_two_point_initialisation_recovers_the_velocity(name):
    rng = np.random.default_rng(21)
    model = et.relative_model(name)
    rel, ego = initial_truth(name, 50, rng)
    nxt = model.transition(rel, ego, 0.1)
    ego1 = GlobalTransition("ctra").transition(ego, 0.1)
    init = initialize_two_point(model, rel[:, :2], nxt[:, :2], 0.1, ego1, np.eye(2) * 1e-12)
    idx = [model.index(s) for s in (("psi_rel", "v") if name == "C" else ("x_dot", "y_dot"))]
    err = np.abs(init.x[:, idx] - nxt[:, idx])
    # differencing gives the mean velocity over the interval, i.e. at its middle: error ~ dt/2 *
    # acceleration (|a| <= 1 m/s^2 here) plus rotation terms; measured medians <= 0.11 per component,
    # a sign error in the yaw-rate term gives ~0.5
    assert np.all(np.median(err, axis=0) < 0.2), np.median(err, axis=0)
    assert np.all(np.isfinite(init.P))
    paper = initialize_paper(model, nxt[:, :2], np.eye(2))
    assert np.all(paper.x[:, 2:] == 0)
    assert np.all(np.linalg.eigvalsh(init.P + 1e-9 * np.eye(6)) > 0)


@pytest.mark.slow
def test_an_hour_at_25_hz_with_dropouts_stays_finite_and_consistent():
    """90,000 steps of model C for 10 tracks (30% dropouts). The target drives the ego's own
    road 1.6 s ahead (its state at step k is the ego's at step k + 40), so both are CTRA with
    the filter's noise and stay a car length apart for the whole hour; `regulate` keeps the
    CTRA random walks drivable. The ego estimate is truth plus N(0, P_ego)."""
    rng = np.random.default_rng(90)
    n, k, lead = 10, 90_000, 40
    model = et.relative_model("C")
    sensor = sensors.relative_position(model, [0.3, 0.3])
    ekf = relative_ekf(model, np.diag([*np.diag(V_EGO), *np.diag(V_EGO)]))
    ctra = GlobalTransition("ctra")
    path = np.empty((k + lead, n, 6))
    path[0] = np.column_stack([np.zeros((n, 4)), rng.uniform(15, 25, n), np.zeros(n)])
    for j in range(k + lead - 1):
        path[j + 1] = regulate(ctra.transition(path[j], DT, rng.multivariate_normal([0, 0], V_EGO, n)))
    P0 = np.diag([0.3, 0.3, 0.05, 0.05, 0.5, 0.5]) ** 2
    rel = model.to_relative(path[lead], path[0])
    state = Gaussian(rel + rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0).T, np.broadcast_to(P0, (n, 6, 6)).copy())
    total, count = 0.0, 0
    sd_ego = np.sqrt(np.diag(P_EGO))
    for j in range(1, k):
        ego_est = path[j - 1] + rng.normal(size=(n, 6)) * sd_ego
        prior = ekf.predict(state, DT, ego_est, P_EGO)
        rel = model.to_relative(path[j + lead], path[j])
        mask = rng.uniform(size=n) > 0.3
        z = rel[:, :2] + rng.normal(size=(n, 2)) * 0.3
        state = ekf.update(prior, np.where(mask[:, None], z, np.nan), sensor, mask=mask).state
        x_c, p_c = canonical_heading(state.x, state.P, model.state_names)
        total += nees(canonical_heading(rel, None, model.state_names)[0], x_c, p_c, model.angle_indices).sum()
        count += n
    assert np.all(np.isfinite(state.x)) and np.all(np.isfinite(state.P))
    # regulate() is not the filter's model (relaxation): allow a 25% margin over n = 6
    assert 5.0 < total / count < 7.5, total / count


def test_predicted_measurement_is_what_the_update_uses_and_tracks_can_be_taken_and_joined():
    """predict_measurement gives the S of the update (radar with the ego's uncertainty added to R);
    take / concatenate select and join tracks without losing the filter's checked state."""
    model = et.relative_model("C")
    ekf = relative_ekf(model, np.diag([*np.diag(V_TARGET["C"]), *np.diag(V_EGO)]))
    prior = initialize_paper(model, np.array([[10.0, 1.0], [20.0, -2.0], [35.0, 4.0]]), R_POS)
    ego = np.tile([0.0, 0.0, 0.0, 0.05, 10.0, 0.2], (3, 1))
    pred = ekf.predict(prior, DT, ego, P_EGO)
    radar = sensors.radar(model)
    mp = ekf.predict_measurement(pred, radar, ego, P_EGO)
    z = mp.z + np.array([0.3, 0.01, -0.1])
    up = ekf.update(pred, z, radar, ego, P_EGO)
    np.testing.assert_allclose(mp.S, up.S, rtol=1e-12)
    np.testing.assert_allclose(up.innovation, z - mp.z, atol=1e-12)
    assert mp.H.shape == (3, 3, 6) and np.all(np.linalg.eigvalsh(mp.S) > 0)
    # and the stacked-matrix form, from the sensor's own h and Jacobians
    h, H, H_ego = radar.kernel(pred.x, ego)
    S = H @ pred.P @ np.swapaxes(H, 1, 2) + radar.R + H_ego @ P_EGO @ np.swapaxes(H_ego, 1, 2)
    np.testing.assert_allclose(mp.z, h, rtol=1e-13)
    np.testing.assert_allclose(mp.H, H, rtol=1e-13)
    np.testing.assert_allclose(mp.S, S, rtol=1e-11)
    sub = up.state.take([2, 0])
    assert sub.checked and sub.n_tracks == 2
    np.testing.assert_array_equal(sub.x, up.state.x[[2, 0]])
    back = Gaussian.concatenate([up.state.take([0]), up.state.take(np.array([False, True, True]))])
    np.testing.assert_array_equal(back.x, up.state.x)
    np.testing.assert_array_equal(back.P, up.state.P)
    with pytest.raises(et.InputError, match="another model"):
        ekf.predict_measurement(pred, sensors.radar(et.relative_model("B")), ego, P_EGO)


def test_the_consistency_statistics_refuse_what_they_cannot_mean():
    """NEES of a covariance that is not positive definite, of mismatched shapes, chi-square
    intervals of no degrees of freedom or a coverage outside (0, 1): each an InputError, where a
    fuzzing review had found -2, (nan, nan) and raw errors."""
    from egotrack.analysis.metrics import anees_interval, chi2_interval, chi2_quantile
    from egotrack.analysis.metrics import nees as metric_nees

    t, e = np.array([[1.0, 2.0]]), np.zeros((1, 2))
    assert metric_nees(t, e, np.eye(2)[None])[0] == pytest.approx(5.0)
    for P, match in ((-np.eye(2)[None], r"P: not positive definite at index \(0,\)"),
                     (np.zeros((1, 2, 2)), "P: a singular covariance")):
        with pytest.raises(et.InputError, match=match):
            metric_nees(t, e, P)
    with pytest.raises(et.InputError, match="truth, estimate, P: expected"):
        metric_nees(t, np.zeros((1, 3)), np.eye(2)[None])
    np.testing.assert_array_equal(metric_nees(np.zeros(2), np.ones((3, 2)), np.eye(2)), [2.0, 2.0, 2.0])  # broadcast
    np.testing.assert_array_equal(metric_nees(np.ones((3, 2)), np.zeros((3, 2)), np.eye(2)[None].repeat(3, 0)),
                                  [2.0, 2.0, 2.0])
    assert np.isnan(metric_nees(np.full((1, 2), np.nan), e, np.eye(2)[None])[0])  # (unknown truth: NaN, as before)
    for call, match in ((lambda: chi2_interval(0), "dim: expected degrees of freedom > 0"),
                        (lambda: chi2_interval(2, 1.5), r"level: expected a coverage in \(0, 1\)"),
                        (lambda: anees_interval([10], 2, 5.0), "level"),
                        (lambda: anees_interval([10, -1], 2), "samples_per_sequence: expected counts >= 0"),
                        (lambda: chi2_quantile(2.0, 3), "probability")):
        with pytest.raises(et.InputError, match=match):
            call()


@settings(max_examples=200, deadline=None)
@given(st.floats(1e-9, 1 - 1e-9), st.floats(0.5, 1e5))
def test_chi2_quantile_is_scipy_stats_chi2_ppf_to_the_bit(probability, dim):
    from egotrack.analysis.metrics import chi2_quantile

    assert chi2_quantile(probability, dim) == float(chi2.ppf(probability, dim))


def test_anees_interval_covers_pooled_correlated_sequences_of_unequal_length():
    """The ANEES interval (Welch-Satterthwaite over sequences of unequal length) against
    simulation: fully time-correlated sequences (one chi-square value repeated L_i times, the
    case it is built for) are covered about 95 % of the time, while the naive interval with M
    equal sequences misses far more often; independent values (the other end) are covered at
    least 95 % of the time (the interval is conservative)."""
    from egotrack.analysis.metrics import anees_interval

    rng = np.random.default_rng(3)
    L, dim, trials = np.array([400, 250, 60, 30, 20, 10, 5, 5]), 2, 20000
    lo, hi = anees_interval(L, dim)
    w = L / L.sum()
    correlated = chi2.rvs(dim, size=(trials, L.size), random_state=rng) @ w
    cover = np.mean((correlated >= lo) & (correlated <= hi))
    assert 0.93 <= cover <= 0.97, cover
    naive_lo, naive_hi = chi2_interval(dim * L.size, L.size)
    assert np.mean((correlated >= naive_lo) & (correlated <= naive_hi)) < cover - 0.03
    independent = chi2.rvs(dim * L.sum(), size=trials, random_state=rng) / L.sum()
    assert np.mean((independent >= lo) & (independent <= hi)) >= 0.95
    # equal lengths: exactly the per-step interval chi2(M n) / M of the study
    np.testing.assert_allclose(anees_interval([50] * 6, 4), chi2_interval(4 * 6, 6), rtol=1e-12)
    assert all(np.isnan(anees_interval([0, 0], 2)))


def test_one_ego_for_every_track_is_the_same_as_the_ego_tiled_per_track():
    """The ego estimate is one for all targets. The step takes x_ego (n_ego,) and P_ego
    (n_ego, n_ego) for every track; run_filter, the RTS smoother and the IMM's run take one per
    step, (K, n_ego) and (K, n_ego, n_ego) or one (n_ego, n_ego), as a per-track (K, N, ...)
    tiling had to be spelled out before (144 MB of P_ego for 1000 tracks over 500 steps;
    walkthrough review). Each gives the numbers of the tiled arrays to the bit; a fault is named
    by its step."""
    from egotrack.filters.imm import InteractingMultipleModel
    from egotrack.filters.imm_smoother import smooth_imm
    from egotrack.filters.smoother import rts_smoother

    rng = np.random.default_rng(5)
    model = et.relative_model("C")
    ekf = relative_ekf(model, np.diag([0.3, 4.0, 1.0, 25.0]))
    sensor = sensors.radar(model)
    n, k = 4, 12
    rel, _ = initial_truth("C", n, rng)
    ego = np.array([0.0, 0.0, 0.1, 0.02, 15.0, 0.3]) + np.arange(k)[:, None] * np.array([0.6, 0, 0, 0, 0.01, 0])
    z = np.stack([sensor.h(rel, np.repeat(ego[j][None], n, axis=0)) for j in range(k)])
    z = z + rng.normal(size=z.shape) * np.sqrt(np.diag(sensor.R))
    init = initialize_paper(model, rel[:, :2] + 0.1, R_POS)
    xe_tiled, pe_tiled = np.repeat(ego[:, None], n, axis=1), np.broadcast_to(P_EGO, (k, n, 6, 6)).copy()
    # one step
    one = ekf.step(init, DT, z[1], sensor, ego[0], P_EGO, x_ego_z=ego[1])
    tiled = ekf.step(init, DT, z[1], sensor, xe_tiled[0], pe_tiled[0], x_ego_z=xe_tiled[1])
    np.testing.assert_array_equal(one.state.x, tiled.state.x)
    np.testing.assert_array_equal(one.state.P, tiled.state.P)
    np.testing.assert_array_equal(one.log_likelihood, tiled.log_likelihood)
    # a run, and its smoother
    ref = run_filter(ekf, init, np.full(k, DT), z, sensor, x_ego=xe_tiled, P_ego=pe_tiled)
    for pe in (P_EGO, np.broadcast_to(P_EGO, (k, 6, 6))):
        hist = run_filter(ekf, init, np.full(k, DT), z, sensor, x_ego=ego, P_ego=pe)
        for name in ("x", "P", "nis", "log_likelihood"):
            np.testing.assert_array_equal(getattr(hist, name), getattr(ref, name), err_msg=name)
        smooth, smooth_ref = (rts_smoother(ekf, h, np.full(k, DT), x_ego=xe, P_ego=p)
                              for h, xe, p in ((hist, ego, pe), (ref, xe_tiled, pe_tiled)))
        np.testing.assert_array_equal(smooth.x, smooth_ref.x)
        np.testing.assert_array_equal(smooth.P, smooth_ref.P)
    imm = InteractingMultipleModel([ekf, relative_ekf(model, np.diag([3.0, 40.0, 1.0, 25.0]))],
                                   [[0.95, 0.05], [0.05, 0.95]])
    start = imm.initial_state(init)
    a = imm.run(start, np.full(k, DT), z, sensor, x_ego=ego, P_ego=P_EGO)
    b = imm.run(start, np.full(k, DT), z, sensor, x_ego=xe_tiled, P_ego=pe_tiled)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)
    sa = smooth_imm(imm, a, np.full(k, DT), x_ego=ego, P_ego=P_EGO)  # (its shape check had refused these; review)
    sb = smooth_imm(imm, b, np.full(k, DT), x_ego=xe_tiled, P_ego=pe_tiled)
    np.testing.assert_array_equal(sa.x, sb.x)
    np.testing.assert_array_equal(sa.P, sb.P)
    with pytest.raises(et.InputError, match="P_ego: given without x_ego"):
        imm.run(start, np.full(k, DT), z, sensor, P_ego=P_EGO)
    # faults named by their step
    bad = ego.copy()
    bad[7, 4] = np.nan
    with pytest.raises(et.InputError, match=r"x_ego: non-finite entry nan at step 7 \(for every track\)"):
        run_filter(ekf, init, np.full(k, DT), z, sensor, x_ego=bad, P_ego=P_EGO)
    bad_p = np.broadcast_to(P_EGO, (k, 6, 6)).copy()
    bad_p[3] = -np.eye(6)
    with pytest.raises(et.InputError, match=r"P_ego: .*at step 3 \(for every track\)"):
        run_filter(ekf, init, np.full(k, DT), z, sensor, x_ego=ego, P_ego=bad_p)
    with pytest.raises(et.InputError, match=r"x_ego: expected 4 rows"):  # (1, 6): a per-track array short of rows
        ekf.step(init, DT, z[1], sensor, ego[:1], P_EGO)


def test_an_estimate_of_another_models_state_space_is_refused():
    """Models A and B both have six components, in different coordinates: an estimate of one
    handed to the other's filter (or to the other's IMM mode) was taken silently. Estimates now
    carry their state space where it is known (the filters', the initialisations', the
    conversions'); one of another space is refused by name, and a user's own arrays (space
    unknown) are taken as before. take, validated, pickling and concatenate keep the space, and
    estimates of two spaces are not concatenated."""
    import pickle

    from egotrack.filters.conversion import state_conversion
    from egotrack.filters.imm import InteractingMultipleModel

    A, B, C = (et.relative_model(m) for m in "ABC")
    xe, pe = np.zeros((2, 6)), np.zeros((2, 6, 6))
    xe[:, 4] = 10.0
    fa, fb = relative_ekf(A, np.diag([1.0, 1.0, 0.1, 0.1])), relative_ekf(B, np.diag([1.0, 1.0, 0.1, 0.1]))
    z = np.array([[20.0, 1.0], [30.0, -2.0]])
    start_a = initialize_paper(A, z, np.eye(2))
    assert start_a.state_space == A.state_space != B.state_space
    sensor_b = sensors.relative_position(B, 0.5)
    for call in (lambda: fb.predict(start_a, 0.1, xe, pe), lambda: fb.update(start_a, z, sensor_b),
                 lambda: fb.step(start_a, 0.1, z, sensor_b, xe, pe),
                 lambda: run_filter(fb, start_a, np.full(3, 0.1), np.repeat(z[None], 3, axis=0), sensor_b,
                                    x_ego=np.repeat(xe[None], 3, axis=0), P_ego=np.repeat(pe[None], 3, axis=0))):
        with pytest.raises(et.InputError, match=r"state: an estimate in another model's state space.*model is 'B'"):
            call()
    own = fa.predict(start_a, 0.1, xe, pe)
    assert own.state_space == A.state_space
    with pytest.raises(et.InputError, match="another model's state space"):
        fb.predict(own, 0.1, xe, pe)
    anonymous = Gaussian(np.array(start_a.x), np.array(start_a.P))  # a user's arrays: the space is unknown
    assert fb.predict(anonymous, 0.1, xe, pe).state_space == B.state_space
    for kept in (own.take([1]), start_a.take([0]), start_a.validated(), pickle.loads(pickle.dumps(own)),
                 Gaussian.concatenate([own, start_a]), Gaussian.concatenate([anonymous, own])):
        assert kept.state_space == A.state_space
    with pytest.raises(et.InputError, match="different state spaces"):
        Gaussian.concatenate([start_a, initialize_paper(B, z, np.eye(2))])
    converted = state_conversion(B, C).gaussian(initialize_paper(B, z, np.eye(2)), xe)
    assert converted.state_space == C.state_space
    # an IMM's modes: each mode's own estimate, in its own space (B's and A's swapped: refused)
    imm = InteractingMultipleModel([fa, fb], [[0.9, 0.1], [0.1, 0.9]])
    starts = [initialize_paper(A, z, np.eye(2)), initialize_paper(B, z, np.eye(2))]
    state = imm.initial_state(starts, x_ego=xe, P_ego=pe)
    assert [g.state_space for g in state.modes] == [A.state_space, B.state_space]
    assert state.state_space == A.state_space  # the output mode's
    with pytest.raises(et.InputError, match="another model's state space"):
        imm.initial_state(starts[::-1], x_ego=xe, P_ego=pe)
    # another IMM's state, its modes in the other order: the checked state's fast path had taken
    # it (review), and it came out tagged as this IMM's
    swapped = InteractingMultipleModel([fb, fa], [[0.9, 0.1], [0.1, 0.9]], output=1)
    with pytest.raises(et.InputError, match="state space"):
        swapped.predict(state, 0.1, xe, pe)
    # a target's estimate handed as the ego (six components too); the ego estimator's is the ego
    with pytest.raises(et.InputError, match="x_ego: an estimate in state space .* not the ego model's"):
        fa.predict(own, 0.1, x_ego=own)
    from egotrack.filters import EgoEstimator

    ego = EgoEstimator()
    ego_state = ego.ekf.predict(Gaussian(xe[:1], np.eye(6)[None] * 0.01), 0.1)
    assert fa.predict(start_a.take([0]), 0.1, x_ego=ego_state).state_space == A.state_space
