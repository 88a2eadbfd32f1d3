"""The Stone Soup and FilterPy adapters (``egotrack.interop``) against egotrack's own EKF.

Data as in test_filters: model C's truth from the model itself (``simulate_own_model``), the ego
estimate = truth + N(0, P_EGO) at each step. Stone Soup's ExtendedKalmanPredictor and
ExtendedKalmanUpdater (Joseph form), and FilterPy's ExtendedKalmanFilter through the one-step
helpers, must reproduce ``relative_ekf`` + ``run_filter`` to 1e-9 in means and covariances,
also on a track whose relative heading psi_rel and radar azimuth cross ±pi. FilterPy's UKF is a
different filter: it is checked for consistency (NEES and NIS, intervals as in test_filters).
"""

import datetime
import functools
import subprocess
import sys

import numpy as np
import pytest

import egotrack as et
from egotrack import sensors
from egotrack.compiled.global_model import GlobalTransition
from egotrack.filters import Gaussian, relative_ekf, run_filter
from egotrack.geometry import wrap_angle as wrap
from test_filters import DT, P_EGO, V_EGO, V_TARGET, chi2_interval, nees, simulate_own_model

K_STEPS, N_TARGETS = 100, 2
V_C = np.diag([*np.diag(V_TARGET["C"]), *np.diag(V_EGO)])
P0 = np.diag([0.3, 0.3, 0.05, 0.05, 0.5, 0.5]) ** 2
TOL = 1e-9
T0 = datetime.datetime(2024, 1, 1)
STEP = datetime.timedelta(microseconds=round(DT * 1e6))


def test_import_egotrack_imports_neither_library():
    code = ("import sys, egotrack, egotrack.interop, egotrack.filters, egotrack.sensors; "
            "assert 'stonesoup' not in sys.modules and 'filterpy' not in sys.modules, "
            "[m for m in sys.modules if m.split('.')[0] in ('stonesoup', 'filterpy')]")
    subprocess.run([sys.executable, "-c", code], check=True)


def crossing_truth(k: int, rng):
    """One target behind the ego, coming towards it and turning: psi_rel crosses ±pi (from -pi
    to pi) within a few steps, the azimuth when y_rel changes sign after ~0.6 s."""
    model = et.relative_model("C")
    ego_tr = GlobalTransition("ctra")
    rel = np.array([[-20.0, 0.3, -np.pi + 0.05, -0.05, 10.0, 0.0]])
    ego = np.array([[0.0, 0.0, 0.4, 0.0, 15.0, 0.0]])
    rels, egos = [rel], [ego]
    for _ in range(k - 1):
        nu = np.column_stack([rng.multivariate_normal([0, 0], V_TARGET["C"], 1),
                              rng.multivariate_normal([0, 0], V_EGO, 1)])
        rels.append(model.transition(rels[-1], egos[-1], DT, nu))
        egos.append(ego_tr.transition(egos[-1], DT, nu[:, 2:]))
    egos_a = np.stack(egos)
    ego_est = egos_a + rng.normal(size=egos_a.shape) @ np.linalg.cholesky(P_EGO + 1e-15 * np.eye(6)).T
    return model, np.stack(rels), egos_a, ego_est


@functools.cache
def scenario(kind: str):
    """(model, truth (K, N, 6), ego truth, ego estimate, x0 (N, 6), z by sensor name, sensors)."""
    rng = np.random.default_rng({"ahead": 31, "crossing": 34}[kind])
    if kind == "ahead":
        model, rel, ego, ego_est = simulate_own_model("C", N_TARGETS, K_STEPS, rng)
    else:
        model, rel, ego, ego_est = crossing_truth(K_STEPS, rng)
        assert rel[:, 0, 2].min() < -np.pi and rel[:, 0, 1].min() < 0 < rel[0, 0, 1]  # it does cross
    rel[..., 2] = wrap(rel[..., 2])
    x0 = rel[0] + rng.normal(size=rel[0].shape) @ np.linalg.cholesky(P0).T
    sens = {"position": sensors.relative_position(model, [0.3, 0.3]), "radar": sensors.radar(model, 0.5, 0.01, 0.2)}
    z = {name: np.stack([s.simulate(r, e if s.n_aux else None, rng) for r, e in zip(rel, ego, strict=True)])
         for name, s in sens.items()}
    return model, rel, ego, ego_est, x0, z, sens


def egotrack_run(kind: str, sensor_name: str):
    model, _, _, ego_est, x0, z, sens = scenario(kind)
    n = x0.shape[0]
    return run_filter(relative_ekf(model, V_C), Gaussian(x0, np.broadcast_to(P0, (n, 6, 6)).copy()),
                      np.full(K_STEPS, DT), z[sensor_name], sens[sensor_name], x_ego=ego_est,
                      P_ego=np.broadcast_to(P_EGO, (K_STEPS, n, 6, 6)))


def assert_agree(x, P, hist, j):
    np.testing.assert_allclose(x, hist.x[:, j], rtol=TOL, atol=TOL)
    np.testing.assert_allclose(P, hist.P[:, j], rtol=TOL, atol=TOL)


# --- Stone Soup ------------------------------------------------------------------------------

def stonesoup_run(kind: str, sensor_name: str, route: str, j: int):
    """Target j through Stone Soup's EKF; route: the ego by timestamp lookup or by keyword."""
    from stonesoup.predictor.kalman import ExtendedKalmanPredictor
    from stonesoup.types.array import StateVector
    from stonesoup.types.detection import Detection
    from stonesoup.types.hypothesis import SingleHypothesis
    from stonesoup.types.state import GaussianState
    from stonesoup.updater.kalman import ExtendedKalmanUpdater

    from egotrack.interop.stonesoup import EgoRelativeTransitionModel, EgoSensorMeasurementModel, as_linear_gaussian

    model, _, _, ego_est, x0, z, sens = scenario(kind)
    times = [T0 + k * STEP for k in range(K_STEPS)]
    egos = {t: GaussianState(ego_est[k, j], P_EGO, timestamp=t) for k, t in enumerate(times)}
    lookup = egos if route == "lookup" else None
    transition = EgoRelativeTransitionModel(model=model, noise_covar=V_C, ego=lookup)
    if sensor_name == "position_linear":
        measurement = as_linear_gaussian(sens["position"])
        vector = StateVector
    else:
        measurement = EgoSensorMeasurementModel(sensor=sens[sensor_name], ego=lookup)
        vector = measurement.measurement_vector
    zs = z["position" if sensor_name == "position_linear" else sensor_name][:, j]
    predictor = ExtendedKalmanPredictor(transition)
    updater = ExtendedKalmanUpdater(measurement_model=measurement, use_joseph_cov=True)
    state = GaussianState(x0[j], P0, timestamp=times[0])
    xs, Ps = [np.array(x0[j])], [P0]
    for k in range(1, K_STEPS):
        kw_predict = {} if lookup else {"ego": egos[times[k - 1]]}
        kw_update = {} if lookup else {"ego": egos[times[k]]}
        prediction = predictor.predict(state, timestamp=times[k], **kw_predict)
        detection = Detection(vector(zs[k]), timestamp=times[k], measurement_model=measurement)
        state = updater.update(SingleHypothesis(prediction, detection), **kw_update)
        xs.append(np.asarray(state.state_vector, dtype=float).ravel())
        Ps.append(np.asarray(state.covar, dtype=float))
    return np.array(xs), np.array(Ps)


@pytest.mark.parametrize(("kind", "sensor_name", "route"), [
    ("ahead", "position", "lookup"), ("ahead", "position_linear", "kwargs"), ("ahead", "radar", "lookup"),
    ("ahead", "radar", "kwargs"), ("crossing", "radar", "lookup"), ("crossing", "position", "kwargs"),
])
def test_stonesoup_ekf_matches_egotrack(kind, sensor_name, route):
    pytest.importorskip("stonesoup")
    hist = egotrack_run(kind, "position" if sensor_name == "position_linear" else sensor_name)
    for j in range(scenario(kind)[4].shape[0]):
        x, P = stonesoup_run(kind, sensor_name, route, j)
        assert_agree(x, P, hist, j)


def test_stonesoup_transition_model_pieces():
    pytest.importorskip("stonesoup")
    from stonesoup.types.array import StateVectors
    from stonesoup.types.state import GaussianState, State

    from egotrack.interop.stonesoup import EgoRelativeTransitionModel

    model, _, _, ego_est, x0, _, _ = scenario("ahead")
    ego = GaussianState(ego_est[0, 0], P_EGO, timestamp=T0)
    tm = EgoRelativeTransitionModel(model=model, noise_covar=V_C, ego=lambda t: ego if t == T0 else None)
    prior = State(x0[0], timestamp=T0)
    F, A, B, G = model.linearize(x0[:1], ego_est[0, :1], DT)
    np.testing.assert_array_equal(tm.jacobian(prior, time_interval=STEP), A[0])
    Q = tm.covar(time_interval=STEP)  # at the point of the jacobian call
    np.testing.assert_allclose(Q, B[0] @ P_EGO @ B[0].T + G[0] @ V_C @ G[0].T, rtol=1e-12, atol=1e-15)
    with pytest.raises(et.InputError, match="linearisation_point"):
        tm.covar(time_interval=STEP)  # used once
    np.testing.assert_allclose(tm.covar(time_interval=STEP, linearisation_point=prior), Q, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(tm.function(prior, time_interval=STEP), dtype=float).ravel(), F[0],
                               rtol=1e-13)
    np.testing.assert_array_equal(tm.jacobian(prior, time_interval=datetime.timedelta(0)), np.eye(6))
    assert tm.ndim_state == tm.ndim == 6
    many = State(StateVectors(np.tile(x0[:1].T, 4000)), timestamp=T0)
    draws = np.asarray(tm.function(many, noise=True, time_interval=STEP), dtype=float)
    np.testing.assert_allclose(np.cov(draws), Q, atol=0.15 * np.abs(Q).max())
    assert np.isfinite(tm.logpdf(State(F[0], timestamp=T0), prior, time_interval=STEP))
    with pytest.raises(et.InputError, match="no ego estimate"):
        tm.function(State(x0[0], timestamp=T0 + STEP), time_interval=STEP)
    with pytest.raises(et.InputError, match="needs the ego"):
        EgoRelativeTransitionModel(model=model, noise_covar=V_C).function(prior, time_interval=STEP)


def test_stonesoup_measurement_model_pieces():
    pytest.importorskip("stonesoup")
    from stonesoup.types.angle import Bearing
    from stonesoup.types.state import GaussianState, State

    from egotrack.interop.stonesoup import EgoSensorMeasurementModel, as_linear_gaussian

    _, _, _, ego_est, x0, _, sens = scenario("ahead")
    radar = EgoSensorMeasurementModel(sensor=sens["radar"], ego=GaussianState(ego_est[0, 0], P_EGO))
    state = State(x0[0])
    h, H, H_aux = sens["radar"].evaluate(x0[:1], ego_est[0, :1])
    zp = radar.function(state)
    assert isinstance(zp[1], Bearing) and radar.ndim_meas == 3 and radar.ndim_state == 6
    np.testing.assert_allclose(np.asarray(zp, dtype=float).ravel(), h[0], rtol=1e-14)
    np.testing.assert_array_equal(radar.jacobian(state), H[0])
    np.testing.assert_allclose(radar.covar(), sens["radar"].R + H_aux[0] @ P_EGO @ H_aux[0].T, rtol=1e-14)
    linear = as_linear_gaussian(sens["position"])
    assert tuple(linear.mapping) == (0, 1)
    np.testing.assert_array_equal(linear.covar(), sens["position"].R)
    with pytest.raises(et.InputError, match="depends on the ego"):
        as_linear_gaussian(sens["radar"])
    with pytest.raises(et.InputError, match="depends on the ego"):
        EgoSensorMeasurementModel(sensor=sens["radar"]).function(state)


def test_stonesoup_adapters_refuse_what_egotrack_refuses():
    """The Stone Soup adapters refuse, by name, what egotrack's filters refuse, where they had
    computed with it (found by review): a prediction backwards in time (an out-of-sequence
    detection) or over more than 1000 s, a NaN in the prior state, a measurement that is not
    finite or not of the sensor's size. numpy timestamps' intervals are read in seconds (one of
    0.1 s had been read as 1e8 s: float() of a timedelta64 is its count of its units, here ns);
    one without a unit, or in months or years, is refused (5 s, and a TypeError; review)."""
    pytest.importorskip("stonesoup")
    from stonesoup.types.state import GaussianState, State

    from egotrack.interop.stonesoup import EgoRelativeTransitionModel, EgoSensorMeasurementModel

    model, _, _, ego_est, x0, _, sens = scenario("ahead")
    ego = GaussianState(ego_est[0, 0], P_EGO, timestamp=T0)
    tm = EgoRelativeTransitionModel(model=model, noise_covar=V_C, ego=ego)
    prior = State(x0[0], timestamp=T0)
    want = np.asarray(tm.function(prior, time_interval=STEP), dtype=float)
    start = np.datetime64("2024-01-01T00:00:00", "ns")
    numpy_step = (start + np.timedelta64(STEP.microseconds, "us")) - start  # timedelta64 in ns
    np.testing.assert_array_equal(np.asarray(tm.function(prior, time_interval=numpy_step), dtype=float), want)
    for interval in (-STEP, datetime.timedelta(seconds=1001), float("nan")):
        with pytest.raises(et.InputError, match="time_interval: .*forward only"):
            tm.function(prior, time_interval=interval)
    for interval in (np.timedelta64(5), np.timedelta64(1, "M"), np.timedelta64(1, "Y")):  # (review)
        with pytest.raises(et.InputError, match="time_interval: .*no fixed length in seconds"):
            tm.function(prior, time_interval=interval)
    with pytest.raises(et.InputError, match="time_interval: .*cannot be read in seconds"):
        tm.function(prior, time_interval=np.timedelta64(10**17, "as"))
    bad = x0[0].copy()
    bad[3] = np.nan
    with pytest.raises(et.InputError, match="state vector: non-finite entry"):
        tm.function(State(bad, timestamp=T0), time_interval=STEP)
    radar = EgoSensorMeasurementModel(sensor=sens["radar"], ego=ego)
    with pytest.raises(et.InputError, match="z: non-finite entry"):
        radar.measurement_vector([np.nan, 0.1, 1.0])
    with pytest.raises(et.InputError, match="z: sensor 'radar' measures 3 components"):
        radar.measurement_vector([20.0, 0.1])
    # a state of another length, an ego covariance that is not PSD or not finite (a fuzzing review:
    # a raw kernel error, a silently truncated state, a negative R)
    for wrong in (np.arange(7.0) + 1, np.arange(5.0) + 1):
        with pytest.raises(et.InputError, match=r"state vector: expected 6 components \(the model's\)"):
            tm.function(State(wrong, timestamp=T0), time_interval=STEP)
    for covar, match in ((-np.eye(6), "ego covariance: .*positive semi-definite"),
                         (np.full((6, 6), np.nan), "ego covariance: .*non-finite entries")):
        with pytest.raises(et.InputError, match=match):
            radar.covar(linearisation_point=prior, ego=(ego_est[0, 0], covar))
        with pytest.raises(et.InputError, match=match):
            tm.function(prior, time_interval=STEP, ego=(ego_est[0, 0], covar))
    with pytest.raises(et.InputError, match="ego state: expected 6 components"):
        tm.function(prior, time_interval=STEP, ego=(ego_est[0, 0][:5], P_EGO))


# --- FilterPy --------------------------------------------------------------------------------

def filterpy_ekf_run(kind: str, sensor_name: str, j: int):
    from egotrack.interop.filterpy import FilterPyModel, ekf_predict, ekf_update

    model, _, _, ego_est, x0, z, sens = scenario(kind)
    fm = FilterPyModel(model, V_C, sens[sensor_name])
    kf = fm.ekf(x0[j], P0)
    xs, Ps = [kf.x.ravel().copy()], [kf.P.copy()]
    for k in range(1, K_STEPS):
        ekf_predict(kf, fm, DT, ego_est[k - 1, j], P_EGO)
        ekf_update(kf, fm, z[sensor_name][k, j], ego_est[k, j], P_EGO)
        xs.append(kf.x.ravel().copy())
        Ps.append(kf.P.copy())
    return np.array(xs), np.array(Ps)


@pytest.mark.parametrize(("kind", "sensor_name"), [("ahead", "position"), ("ahead", "radar"), ("crossing", "radar")])
def test_filterpy_ekf_matches_egotrack(kind, sensor_name):
    pytest.importorskip("filterpy")
    hist = egotrack_run(kind, sensor_name)
    for j in range(scenario(kind)[4].shape[0]):
        x, P = filterpy_ekf_run(kind, sensor_name, j)
        assert_agree(x, P, hist, j)


def test_filterpy_pieces():
    pytest.importorskip("filterpy")
    from egotrack.interop.filterpy import FilterPyModel

    model, _, _, ego_est, x0, _, sens = scenario("ahead")
    fm = FilterPyModel(model, V_C, sens["radar"])
    F, A, B, G = model.linearize(x0[:1], ego_est[0, :1], DT)
    np.testing.assert_allclose(fm.fx(x0[0], DT, ego_est[0, 0]), F[0], rtol=1e-13)
    assert fm.fx(x0[0].reshape(6, 1), DT, ego_est[0, 0]).shape == (6, 1)
    np.testing.assert_array_equal(fm.F_jacobian(x0[0], DT, ego_est[0, 0]), A[0])
    np.testing.assert_allclose(fm.Q(x0[0], DT, ego_est[0, 0], P_EGO), B[0] @ P_EGO @ B[0].T + G[0] @ V_C @ G[0].T,
                               rtol=1e-12, atol=1e-15)
    assert fm.hx(x0[0], ego_est[0, 0]).shape == (3,) and fm.hx(x0[0].reshape(6, 1), ego_est[0, 0]).shape == (3, 1)
    np.testing.assert_allclose(fm.residual_z(np.array([1.0, np.pi - 0.01, 0.0]), np.array([0.0, -np.pi + 0.01, 0.0])),
                               [1.0, -0.02, 0.0], atol=1e-12)
    mean = fm.x_mean(np.array([[0, 0, np.pi - 0.01, 0, 0, 0], [0, 0, -np.pi + 0.03, 0, 0, 0]]), np.array([0.5, 0.5]))
    np.testing.assert_allclose(mean[2], -np.pi + 0.01, atol=1e-12)
    with pytest.raises(et.InputError, match="depends on the ego"):
        fm.hx(x0[0])


def test_filterpy_adapters_refuse_what_egotrack_refuses():
    """FilterPy's helpers refuse, by name, a step that is not in (0, 1000] s (one backwards was
    predicted backwards), a measurement that is not finite or not of the sensor's size (a NaN
    gave an all-NaN posterior; a short one a broadcasting error), and a missing P_ego (found by
    review); the filter is left as it was."""
    pytest.importorskip("filterpy")
    from egotrack.interop.filterpy import FilterPyModel, ekf_predict, ekf_update

    model, _, _, ego_est, x0, _, sens = scenario("ahead")
    fm = FilterPyModel(model, V_C, sens["radar"])
    kf = fm.ekf(x0[0], P0)
    before = kf.x.copy(), kf.P.copy()
    for dt in (-DT, 0.0, 1e4, np.nan):
        with pytest.raises(et.InputError, match="dt: time steps must be finite, > 0 and <= 1000 s"):
            ekf_predict(kf, fm, dt, ego_est[0, 0], P_EGO)
    with pytest.raises(et.InputError, match="P_ego: the prediction's covariance needs the ego's"):
        ekf_predict(kf, fm, DT, ego_est[0, 0], None)
    for z, message in (([np.nan, 0.1, 1.0], "z: non-finite entry"), ([20.0, 0.1], "z: expected 3 components")):
        with pytest.raises(et.InputError, match=message):
            ekf_update(kf, fm, z, ego_est[0, 0], P_EGO)
    for P_ego, match in ((-100 * np.eye(6), "P_ego: .*positive semi-definite"), (np.full((6, 6), np.nan),
                                                                                 "P_ego: .*non-finite entries")):
        with pytest.raises(et.InputError, match=match):  # (had updated the filter with a negative R; review)
            ekf_update(kf, fm, [20.0, 0.1, 1.0], ego_est[0, 0], P_ego)
        with pytest.raises(et.InputError, match=match):
            fm.R(x0[0], ego_est[0, 0], P_ego)
    np.testing.assert_array_equal(kf.x, before[0])
    np.testing.assert_array_equal(kf.P, before[1])
    with pytest.raises(et.InputError, match="x: non-finite entry"):
        fm.fx(np.full(6, np.nan), DT, ego_est[0, 0])
    for start in (fm.ekf, lambda x, P: fm.ukf(x, P, DT)):
        with pytest.raises(et.InputError, match="P0: .*positive semi-definite"):
            start(x0[0], -np.eye(6))
        with pytest.raises(et.InputError, match="P0: .*non-finite entries"):
            start(x0[0], np.full((6, 6), np.nan))
        with pytest.raises(et.InputError, match="x0: expected 6 components"):
            start(x0[0][:5], P0)


def test_filterpy_ukf_is_consistent():
    """M runs of K steps of model C (relative position sensor) through FilterPy's UKF."""
    pytest.importorskip("filterpy")
    from egotrack.interop.filterpy import FilterPyModel, ukf_predict, ukf_update

    rng = np.random.default_rng(33)
    m_runs, k = 40, 80
    model, rel, _, ego_est = simulate_own_model("C", m_runs, k, rng)
    sensor = sensors.relative_position(model, [0.3, 0.3])
    z = rel[:, :, :2] + rng.normal(size=(k, m_runs, 2)) * 0.3
    fm = FilterPyModel(model, V_C, sensor)
    xs = np.empty((k, m_runs, 6))
    Ps = np.empty((k, m_runs, 6, 6))
    nis = np.empty((k - 1, m_runs))
    for j in range(m_runs):
        kf = fm.ukf(rel[0, j] + rng.normal(size=6) @ np.linalg.cholesky(P0).T, P0, DT)
        xs[0, j], Ps[0, j] = kf.x, kf.P
        for i in range(1, k):
            ukf_predict(kf, fm, DT, ego_est[i - 1, j], P_EGO)
            ukf_update(kf, fm, z[i, j])
            xs[i, j], Ps[i, j] = kf.x, kf.P
            nis[i - 1, j] = kf.y @ np.linalg.solve(kf.S, kf.y)
    e = nees(rel, xs, Ps, model.angle_indices)
    lo, hi = chi2_interval(m_runs * 6, m_runs)
    assert lo < e.mean() < hi, (e.mean(), lo, hi)
    lo, hi = chi2_interval(nis.size * 2, nis.size)
    assert lo < nis.mean() < hi, (nis.mean(), lo, hi)
