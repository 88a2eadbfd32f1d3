"""The posterior Cramér-Rao bound (covariance form) and the smoother bound.

Independent truths: on a linear-Gaussian case (white-noise-jerk target, ego at rest, P_ego = 0,
no ego noise) the bound equals FilterPy's Kalman filter covariance and the smoother bound its
RTS covariance, to 1e-9, and a Monte Carlo Kalman filter attains it; on the study (small, seeded),
the matched EKF's Monte Carlo RMSE is not below the bound beyond its Monte Carlo error, nor the
RTS smoother's below the smoother bound, and the smoother bound is nowhere above the causal one.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from egotrack.analysis.bounds import pcrb
from egotrack.errors import InputError
from egotrack.experiments.config import load_config
from egotrack.experiments.setup import NoiseModel, initial_estimate, relative_filter
from egotrack.experiments.study import _relative_truth, reference_trajectories, run_study
from egotrack.filters import Gaussian, relative_ekf, run_filter
from egotrack.filters.perturbation import heading_perturbation
from shared_data import AV2_LOGS, HAS_PYARROW
from test_smoother import DT, filterpy_reference, linear_case


@pytest.mark.parametrize("name", ["A", "B"])
def test_linear_case_equals_the_kalman_and_rts_covariances(name):
    K, N = 80, 4
    model, V, xe, x, sensor, z, mask, P0 = linear_case(name, K, N, seed=3)
    ekf = relative_ekf(model, V)
    b = pcrb(ekf, x, DT, sensor, P0, x_ego=xe, P_ego=np.zeros((K, N, 6, 6)), mask=mask)
    kalman = pytest.importorskip("filterpy.kalman")  # the independent reference
    for j in range(N):
        _, A, _, G = model.linearize(x[0, j:j + 1], xe[0, j:j + 1], DT)
        Q = G[0] @ V @ G[0].T
        kf = kalman.KalmanFilter(dim_x=6, dim_z=2)
        kf.F, kf.Q, kf.H, kf.R, kf.P = A[0], Q, np.eye(2, 6), sensor.R, P0.copy()
        Ps = [kf.P.copy()]
        for k in range(1, K):
            kf.predict()
            kf.update(z[k, j] if mask[k, j] else None)
            Ps.append(kf.P.copy())
        Ps = np.array(Ps)
        np.testing.assert_allclose(b.P[:, j], Ps, rtol=0, atol=1e-9 * np.abs(Ps).max())
        _, ref_P = filterpy_reference(A[0], Q, sensor.R, P0, x[0, j], z[:, j], mask[:, j])
        np.testing.assert_allclose(b.P_smooth[:, j], ref_P, rtol=0, atol=1e-9 * np.abs(ref_P).max())


def test_a_kalman_filter_attains_the_bound_in_the_linear_case():
    """Monte Carlo: the Kalman filter's position MSE over 400 runs equals the bound (the bound is
    tight there), within a 4 sigma Monte Carlo band."""
    K, N = 60, 400
    model, V, xe, x, sensor, z, mask, P0 = linear_case("B", K, N, seed=9)
    ekf = relative_ekf(model, V)
    x0 = x[0] + np.random.default_rng(10).normal(size=(N, 6)) @ np.linalg.cholesky(P0).T
    p_ego = np.zeros((K, N, 6, 6))
    hist = run_filter(ekf, Gaussian(x0, np.broadcast_to(P0, (N, 6, 6)).copy()), np.full(K, DT), z, sensor,
                      x_ego=xe, P_ego=p_ego, mask=mask)
    b = pcrb(ekf, x, DT, sensor, P0, x_ego=xe, P_ego=p_ego, mask=mask)
    per_run = np.mean(np.sum((hist.x - x)[..., :2] ** 2, axis=-1), axis=0)  # (N,)
    bound = b.position_mse().mean(axis=0)
    d = per_run - bound
    assert abs(d.mean()) < 4 * d.std(ddof=1) / np.sqrt(N), (per_run.mean(), bound.mean())
    assert b.position_rmse() == pytest.approx(np.sqrt(b.position_mse().mean()))
    some = np.zeros((K, N), dtype=bool)
    some[K // 2:, :3] = True
    assert b.position_rmse(mask=some) == pytest.approx(np.sqrt(b.position_mse()[some].mean()))
    for bad in (some.astype(int), some[:, 0], np.zeros((K, N), dtype=bool)):  # 0/1, one per step, nothing
        with pytest.raises(InputError, match="mask"):
            b.position_rmse(mask=bad)


def test_more_noise_never_lowers_the_bound():
    """The Riccati map is monotone in Q: adding the heading perturbation or the ego's uncertainty
    (B P_ego B^T) can only raise the bound, in the PSD order, at every step."""
    cfg = load_config(trajectories=3, duration_s=2.0)
    traj = reference_trajectories(cfg, 0, 3)
    K = cfg.steps
    base = NoiseModel(heading=(1.0, 25.0), ego=(1.0, 25.0))
    bounds = {}
    for label, noise, p in (("plain", base, 0.0), ("perturbed", replace(base, heading_perturbation=1e-5), 0.0),
                            ("ego", base, 1e-2)):
        m, ekf, sensor = relative_filter("C", "exact", noise, (1.0, 1.0))
        truth = _relative_truth(m, traj)
        P0 = initial_estimate(m, truth[0, :, :2], np.eye(2)).P
        P_ego = np.broadcast_to(np.diag([0, 0, 0, p, p, p]), (K, 3, 6, 6))
        bounds[label] = pcrb(ekf, truth, cfg.dt_s, sensor, P0, x_ego=traj.ego, P_ego=P_ego)
    for label in ("perturbed", "ego"):
        for which in ("P", "P_smooth"):
            diff = getattr(bounds[label], which) - getattr(bounds["plain"], which)
            assert np.all(np.linalg.eigvalsh(diff) > -1e-9), (label, which)
        assert bounds[label].position_rmse() > bounds["plain"].position_rmse()


@pytest.mark.slow
def test_matched_filter_and_smoother_on_the_study_are_not_below_their_bounds():
    """Small seeded study, model C matched to the heading perturbation: per trajectory j, the mean
    square error e_j and the bound b_j (mean over steps); the paired mean of e_j - b_j is not
    below zero by more than 3 of its standard errors (the Monte Carlo error), for the filter and
    the causal bound and for the RTS smoother (plain and iterated) and the smoother bound; the
    smoother bound is at no step of any trajectory above the causal bound; the iterated smoother
    is better than the plain one over the first 2 s, where the filter's estimates it was
    linearised about are poor."""
    cfg = load_config(trajectories=10)
    cfg = replace(cfg, duration_s=10.0, models=("C",), variants=("exact",),
                  filters=replace(cfg.filters, matched_perturbation=True))
    r = run_study(cfg, workers=1)
    it = run_study(replace(cfg, filters=replace(cfg.filters, smoother_iterations=2)), workers=1)
    for errors, which in ((r.delta["exact/C"], "pcrb"), (r.smooth_delta["exact/C"], "smoother"),
                          (it.smooth_delta["exact/C"], "smoother")):
        d = np.mean(errors**2, axis=1) - np.mean(r.bound[which], axis=1)
        assert d.mean() > -3 * d.std(ddof=1) / np.sqrt(len(d)), (which, d)
    assert np.all(r.bound["smoother"] <= r.bound["pcrb"] * (1 + 1e-9))
    early = slice(0, 50)
    assert np.mean(it.smooth_delta["exact/C"][:, early] ** 2) < np.mean(r.smooth_delta["exact/C"][:, early] ** 2)
    s = r.summary()
    assert s["smoother_bound_rmse_m"] < s["pcrb_rmse_m"]
    assert s["models"]["C"]["efficiency"] == pytest.approx(s["models"]["C"]["rmse_m"] / s["pcrb_rmse_m"])
    assert s["smoother"]["C"]["rmse_m"] == s["models"]["C"]["smoother_rmse_m"]


def test_bad_arguments_are_named():
    K, N = 10, 2
    model, V, xe, x, sensor, _, _, P0 = linear_case("B", K, N, seed=1)
    ekf = relative_ekf(model, V)
    p_ego = np.zeros((K, N, 6, 6))
    ok = {"x_ego": xe, "P_ego": p_ego}
    with pytest.raises(InputError, match="truth"):
        pcrb(ekf, x[..., :5], DT, sensor, P0, **ok)
    bad = x.copy()
    bad[3, 1, 2] = np.nan
    with pytest.raises(InputError, match="truth: non-finite"):
        pcrb(ekf, bad, DT, sensor, P0, **ok)
    with pytest.raises(InputError, match="dt"):
        pcrb(ekf, x, np.full(K - 1, DT), sensor, P0, **ok)
    with pytest.raises(InputError, match="mask"):
        pcrb(ekf, x, DT, sensor, P0, mask=np.ones((K, N)), **ok)
    with pytest.raises(InputError, match="P0"):
        pcrb(ekf, x, DT, sensor, -P0, **ok)
    with pytest.raises(InputError, match="x_ego"):
        pcrb(ekf, x, DT, sensor, P0, x_ego=xe[:, :1], P_ego=p_ego)
    with pytest.raises(InputError, match="ego estimate"):
        pcrb(ekf, x, DT, sensor, P0)
    indefinite = p_ego.copy()
    indefinite[2, 1, 3, 3] = -1.0  # named by step and track, not by the flattened row (5)
    with pytest.raises(InputError, match="P_ego.*step 2, track 1"):
        pcrb(ekf, x, DT, sensor, P0, x_ego=xe, P_ego=indefinite)
    far = xe.copy()
    far[4, 0, 1] = np.inf
    with pytest.raises(InputError, match="x_ego.*step 4, track 0"):
        pcrb(ekf, x, DT, sensor, P0, x_ego=far, P_ego=p_ego)
    with pytest.raises(InputError, match="ExtendedKalmanFilter"):
        pcrb(None, x, DT, sensor, P0, **ok)
    with pytest.raises(InputError, match="state_names"):
        pcrb(ekf, x, DT, sensor, P0, state_names=("x", "y"), **ok)
    b = pcrb(ekf, x, DT, sensor, P0, smoother=False, **ok)
    with pytest.raises(InputError, match="smoother=False"):
        b.position_mse(smoothed=True)
    # a truth through a radar's own position: its range rate and azimuth have no derivative there;
    # named by step and track (the bound had gone NaN from that step on; a fuzzing review), or masked
    from egotrack.sensors import radar

    radar_b = radar(model, 0.5, 0.01, 0.3)
    through = x.copy()
    through[6, 1, :2] = 0.0
    with pytest.raises(InputError, match=r"truth: the measurement and its Jacobian are not finite at step 6, track 1"):
        pcrb(ekf, through, DT, radar_b, P0, **ok)
    skip = np.ones((K, N), dtype=bool)
    skip[6, 1] = False
    assert np.isfinite(pcrb(ekf, through, DT, radar_b, P0, mask=skip, smoother=False, **ok).P).all()
    # the extra noise (here the heading perturbation) must give PSD matrices: it does
    ekf_p = relative_ekf(model, V, extra_noise=heading_perturbation(model, 1e-6))
    assert pcrb(ekf_p, x, DT, sensor, P0, **ok).position_rmse() >= b.position_rmse()


def test_reports_carry_the_bound_the_smoother_and_anees_interval():
    """results.json keys and Table I rows of issue 15 on a tiny study; ANEES's interval is
    chi2_interval(J n) / J (per-step J n degrees of freedom)."""
    from scipy.stats import chi2

    from egotrack.experiments.study_report import table

    cfg = replace(load_config(trajectories=4), duration_s=2.0)
    r = run_study(cfg, workers=1)
    s = r.summary()
    assert s["smoother_bound_rmse_m"] < s["pcrb_rmse_m"]
    for m in "ABC":
        d = s["models"][m]
        assert d["pcrb_rmse_m"] == s["pcrb_rmse_m"]
        assert d["efficiency"] == pytest.approx(d["rmse_m"] / s["pcrb_rmse_m"])
        np.testing.assert_allclose(d["anees_95_interval"], chi2.ppf([0.025, 0.975], 4 * 6) / 4)
        assert s["smoother"][m]["rmse_m"] == d["smoother_rmse_m"]
        assert s["smoother"][m]["efficiency"] == pytest.approx(d["smoother_rmse_m"] / s["smoother_bound_rmse_m"])
    text = table(r)
    for row in ("ANEES 95% interval", "bound RMSE [m]", "RMSE / bound", "RTS smoother RMSE [m]", "RTS RMSE / bound"):
        assert row in text
    assert "not modelled (paper)" in text and "RTS smoother plain" in text


def test_filter_options_are_validated_by_name():
    from egotrack.errors import ConfigError

    with pytest.raises(ConfigError, match="matched_perturbation"):
        load_config(filters={"matched_perturbation": "yes"})
    with pytest.raises(ConfigError, match="smoother_iterations"):
        load_config(filters={"smoother_iterations": -1})
    assert load_config().filters.matched_perturbation is False  # the paper's filters by default


AV2_7FAB = AV2_LOGS / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


@pytest.mark.skipif(not AV2_7FAB.exists() or not HAS_PYARROW,
                    reason="AV2 recording or pyarrow not available")
def test_evaluate_bounds_c_along_the_labels():
    """The labels' derived CTRA states reproduce the labelled ego-frame positions through model C's
    map; evaluate reports the bound and the smoother of every model, the smoother bound below the
    causal one."""
    import egotrack as et
    from egotrack.experiments.config import EvaluationConfig
    from egotrack.experiments.evaluation import evaluate_recording
    from egotrack.experiments.evaluation.truth import ego_ctra_states, target_ctra_states
    from egotrack.recordings import load

    rec = load(AV2_7FAB).in_frame("ego")
    model = et.relative_model("C")
    track = max((t for t in rec.targets.values() if len(t) > 30), key=len)
    t, states = target_ctra_states(track, rec.ego)
    ok = np.all(np.isfinite(states), axis=1)
    rel = model.to_relative(states[ok], ego_ctra_states(rec.ego, t[ok]))
    np.testing.assert_allclose(rel[:, 0], track.x[ok], atol=1e-6)
    np.testing.assert_allclose(rel[:, 1], track.y[ok], atol=1e-6)
    cfg = EvaluationConfig(models=("B", "C"))
    s = evaluate_recording(load(AV2_7FAB), replace(cfg, imm=replace(cfg.imm, enabled=False))).summary()
    assert 0 < s["smoother_bound_rmse_m"] < s["pcrb_rmse_m"] < 0.45
    for m in ("B", "C"):
        assert s["smoother"][m]["rmse_m"] < s["models"][m]["rmse_m"]
        assert s["models"][m]["efficiency"] > 0 and s["smoother"][m]["efficiency"] > 0
        lo, hi = s["models"][m]["anees_95_interval"]
        assert lo < 2 < hi


def test_for_a_nonlinear_sensor_the_bound_along_the_truth_is_not_a_lower_bound():
    """What docs/bounds.md says the number is not: with Jacobians at the true states and the
    covariances averaged over trajectories it lies above the Bayesian bound (matrix inversion is
    convex), and an estimator can beat it. A static position x ~ N(0, 1) seen through z = x³ + v
    (r = 0.01): per trajectory the bound is 1 / (1 + 9 x⁴ / r), its average about 0.16; the exact
    posterior mean (on a grid) has a mean square error about 0.04, and the Van Trees bound
    (expectation inside) is 1 / (1 + 27 / r) = 3.7e-4."""
    from egotrack.filters import global_ekf
    from egotrack.sensors import compile_sensor
    from egotrack.symbolic.models import WHITE_NOISE_JERK

    r, n = 0.01, 4000
    xs, _ = WHITE_NOISE_JERK.symbols()
    sensor = compile_sensor("cubic", ("c", "y"), [xs[0] ** 3, xs[1]], list(xs), [], np.diag([r, 1.0]))
    ekf = global_ekf(WHITE_NOISE_JERK, V=np.zeros((2, 2)))  # no process noise: the position stays
    rng = np.random.default_rng(0)
    x0 = np.zeros((n, 6))
    x0[:, :2] = rng.normal(size=(n, 2))
    b = pcrb(ekf, np.stack([x0, x0]), 0.04, sensor, np.diag([1.0, 1.0, 1e-12, 1e-12, 1e-12, 1e-12]),
             smoother=False)
    per_trajectory = b.P[1, :, 0, 0]
    np.testing.assert_allclose(per_trajectory, 1 / (1 + 9 * x0[:, 0] ** 4 / r), rtol=1e-9)
    z = x0[:, 0] ** 3 + rng.normal(size=n) * np.sqrt(r)
    grid = np.linspace(-6, 6, 6001)
    log_w = -0.5 * grid[None] ** 2 - 0.5 * (z[:, None] - grid[None] ** 3) ** 2 / r
    w = np.exp(log_w - log_w.max(axis=1, keepdims=True))
    mmse = np.mean((w @ grid / w.sum(axis=1) - x0[:, 0]) ** 2)
    assert 0.03 < mmse < 0.05 and 0.14 < per_trajectory.mean() < 0.18
    assert mmse < 0.4 * per_trajectory.mean()  # beaten by a factor of four
    assert 1 / (1 + 27 / r) < mmse  # the Bayesian bound holds
    with pytest.raises(InputError, match="no ego"):  # a global model's filter has no use for one
        pcrb(ekf, np.stack([x0, x0]), 0.04, sensor, np.eye(6), x_ego=np.zeros((2, n, 6)))
    empty = pcrb(ekf, np.stack([x0, x0]), 0.04, sensor, np.diag([1.0, 1.0, 1e-12, 1e-12, 1e-12, 1e-12]),
                 x_ego=np.zeros((2, n, 0)), P_ego=np.zeros((2, n, 0, 0)), smoother=False)  # an empty one, as run_filter
    np.testing.assert_array_equal(empty.P, b.P)
