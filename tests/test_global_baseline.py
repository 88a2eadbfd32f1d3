"""The global-frame baseline (eq_target_dyn_global): estimated jointly with a dead-reckoned ego,
the target's global covariance grows without bound, while the relative model's stays bounded on
the same data."""

import numpy as np

import egotrack as et
from egotrack import sensors
from egotrack.filters import EgoEstimator, Gaussian, initialize_paper, relative_ekf, run_filter
from egotrack.filters.global_baseline import joint_global_ekf, joint_sensor
from test_filters import DT, V_EGO, simulate_ego


def test_global_tracking_covariance_grows_relative_stays_bounded():
    rng = np.random.default_rng(31)
    n, k, lead = 10, 1000, 40  # 40 s; the target drives the ego's road 1.6 s ahead
    est = EgoEstimator()
    path, z_ego = simulate_ego(n, k + lead, rng, est.sensor, regulated=True)
    ego_truth, target_truth, z_ego = path[:k], path[lead:lead + k], z_ego[:k]
    ego_hist = run_filter(est.ekf, Gaussian(ego_truth[0], est.initial_state(z_ego[0]).P), np.full(k, DT), z_ego,
                          est.sensor)
    model = et.relative_model("C")
    rel = np.stack([model.to_relative(t, e) for t, e in zip(target_truth, ego_truth, strict=True)])
    z = rel[:, :, :2] + rng.normal(size=(k, n, 2))
    relative = run_filter(relative_ekf(model, np.diag([*np.diag(V_EGO), *np.diag(V_EGO)])),
                          initialize_paper(model, z[0], np.eye(2)), np.full(k, DT), z,
                          sensors.relative_position(model, 1.0), x_ego=ego_hist.x, P_ego=ego_hist.P)
    # Joint global filter on the same measurements (relative position + proprioception).
    sensor = joint_sensor(1.0, est.sensor)
    x0 = np.concatenate([model.to_global(relative.x[0], ego_hist.x[0]), ego_hist.x[0]], axis=1)
    P0 = np.zeros((n, 12, 12))
    P0[:, :6, :6], P0[:, 6:, 6:] = relative.P[0], ego_hist.P[0]
    glob = run_filter(joint_global_ekf(V_EGO, V_EGO), Gaussian(x0, P0), np.full(k, DT),
                      np.concatenate([z, z_ego], axis=2), sensor)
    pos_rel = (relative.P[:, :, 0, 0] + relative.P[:, :, 1, 1]).mean(axis=1)
    pos_glob = (glob.P[:, :, 0, 0] + glob.P[:, :, 1, 1]).mean(axis=1)
    late, mid = slice(-k // 10, None), slice(k // 5, k // 5 + k // 10)
    assert pos_glob[late].mean() > 5 * pos_glob[mid].mean()  # grows with the ego's dead reckoning
    assert pos_rel[late].mean() < 1.5 * pos_rel[mid].mean()  # bounded
    assert pos_glob[late].mean() > 5 * pos_rel[late].mean()
    assert np.all(np.isfinite(glob.x))


def test_a_global_models_time_update_refuses_an_ego_and_its_sensor_takes_one():
    """A global model's time update has no ego input: an ego handed to predict, or to step with a
    sensor that does not use it, is refused by name (it had been ignored: the caller meant a
    relative model). A sensor that depends on the ego takes it in step (as x_ego, or x_ego_z)."""
    import pytest
    import sympy as sp

    from egotrack.errors import InputError
    from egotrack.filters import global_ekf
    from egotrack.sensors import compile_sensor
    from egotrack.symbolic.models import WHITE_NOISE_JERK

    x_syms, _ = WHITE_NOISE_JERK.symbols()
    ex, ey = sp.symbols("ego_x ego_y", real=True)
    R = 0.09 * np.eye(2)
    plain = compile_sensor("position", ("x", "y"), [x_syms[0], x_syms[1]], list(x_syms), [], R)
    offset = compile_sensor("offset", ("dx", "dy"), [x_syms[0] - ex, x_syms[1] - ey], list(x_syms), [ex, ey], R)
    ekf = global_ekf(WHITE_NOISE_JERK, V=np.eye(2))
    st = Gaussian(np.zeros((2, 6)), np.tile(np.eye(6), (2, 1, 1)))
    xe, pe = np.ones((2, 2)), np.zeros((2, 2, 2))
    for kwargs, name in (({"x_ego": xe}, "x_ego"), ({"P_ego": pe}, "P_ego")):
        with pytest.raises(InputError, match=f"{name}: a global model's time update"):
            ekf.predict(st, 0.1, **kwargs)
    with pytest.raises(InputError, match="x_ego: a global model's time update"):
        ekf.step(st, 0.1, np.zeros((2, 2)), plain, x_ego=xe)
    with pytest.raises(InputError, match="x_ego: a global model's time update"):  # x_ego_z is the sensor's
        ekf.step(st, 0.1, np.zeros((2, 2)), offset, x_ego=xe, x_ego_z=xe)
    from egotrack.filters import run_filter as run

    with pytest.raises(InputError, match="x_ego: a global model's time update"):  # (had been a shape message)
        run(ekf, st, np.full(3, 0.1), np.zeros((3, 2, 2)), plain, x_ego=np.zeros((3, 2, 6)))
    z = np.full((2, 2), 0.5)
    by_default = ekf.step(st, 0.1, z, offset, x_ego=xe)
    explicit = ekf.step(st, 0.1, z, offset, x_ego_z=xe)
    np.testing.assert_array_equal(by_default.innovation, explicit.innovation)
    np.testing.assert_allclose(by_default.innovation, z - (0.0 - 1.0))  # z - (x - ego)
