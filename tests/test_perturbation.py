"""White perturbations of global states mapped into relative coordinates (the matched filters).

Independent truths: the perturbation done by hand on global states (NumPy rotation of the
velocity and acceleration, or psi += delta) and taken through the compiled maps m^-1 and m; the
closed form of model C; the study's own generator (its heading perturbation, nothing else), whose
relative one-step residuals must be N(0, Gamma W Gamma^T); and Monte Carlo consistency of a
matched filter on data simulated with the perturbation.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

import egotrack as et
from egotrack.compiled.global_model import GlobalTransition
from egotrack.errors import InputError, ModelError
from egotrack.filters import Gaussian, relative_ekf, run_filter
from egotrack.filters.perturbation import PerturbationNoise, heading_perturbation, rotate_motion
from egotrack.geometry import wrap_angle
from egotrack.simulation.scenarios import Scenario, cartesian, generate
from egotrack.symbolic.models import GlobalModel

DT = 0.04


def random_states(name: str, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    ego = np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), rng.uniform(-np.pi, np.pi, n),
                           rng.uniform(-0.3, 0.3, n), rng.uniform(0, 30, n), rng.uniform(-2, 2, n)])
    if name == "C":
        rel = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n),
                               rng.uniform(-0.3, 0.3, n), rng.uniform(0, 30, n), rng.uniform(-2, 2, n)])
    else:
        rel = np.column_stack([rng.uniform(-60, 60, (n, 2)), rng.normal(0, 10, (n, 2)), rng.normal(0, 2, (n, 2))])
    return rel, ego


def by_hand(model, x_rel, x_ego, d_target, d_ego) -> np.ndarray:
    """Rotate the target's motion and the ego's heading on the global states, in NumPy."""
    xt = model.to_global(x_rel, x_ego).copy()
    if model.dynamics.target.layout.kind == "heading":
        xt[:, 2] += d_target
    else:  # a Cartesian chain: rotate velocity and acceleration about the position
        c, s = np.cos(d_target), np.sin(d_target)
        for i in (2, 4):
            u, w = xt[:, i].copy(), xt[:, i + 1].copy()
            xt[:, i], xt[:, i + 1] = c * u - s * w, s * u + c * w
    xe = x_ego.copy()
    xe[:, 2] += d_ego
    return model.to_relative(xt, xe)


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_apply_and_jacobian_match_the_perturbation_done_by_hand(name):
    rng = np.random.default_rng(1)
    model = et.relative_model(name)
    pert = heading_perturbation(model, 1e-6)
    rel, ego = random_states(name, 40, rng)
    d = rng.uniform(-0.5, 0.5, (40, 2))  # large: apply is exact, not linearised
    moved = pert.apply(rel, ego, d)
    expect = by_hand(model, rel, ego, d[:, 0], d[:, 1])
    diff = moved - expect
    for i in model.angle_indices:
        diff[:, i] = wrap_angle(diff[:, i])
    assert np.max(np.abs(diff)) < 1e-9
    # Gamma against central differences of the hand-made perturbation
    G = pert.jacobian(rel, ego)
    h = 1e-6
    for col in range(2):
        e = np.zeros(2)
        e[col] = h
        plus = by_hand(model, rel, ego, *(np.full(40, v) for v in e))
        minus = by_hand(model, rel, ego, *(np.full(40, -v) for v in e))
        fd = plus - minus
        for i in model.angle_indices:
            fd[:, i] = wrap_angle(fd[:, i])
        np.testing.assert_allclose(G[:, :, col], fd / (2 * h), rtol=1e-6, atol=1e-6)


def test_model_c_closed_form():
    """Mixed CTRA: the target's heading moves psi_rel; the ego's rotates the position by -delta
    and moves psi_rel the other way; speed, yaw rate and acceleration are over ground."""
    rng = np.random.default_rng(2)
    model = et.relative_model("C")
    rel, ego = random_states("C", 10, rng)
    G = PerturbationNoise(model, target={"heading": 1.0}, ego={"heading": 1.0}).jacobian(rel, ego)
    expect = np.zeros((10, 6, 2))
    expect[:, 2, 0] = 1.0
    expect[:, 0, 1], expect[:, 1, 1], expect[:, 2, 1] = rel[:, 1], -rel[:, 0], -1.0
    np.testing.assert_allclose(G, expect, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from("ABC"))
def test_covariance_is_psd_and_independent_of_the_egos_global_pose(seed, name):
    """Relative coordinates do not know where the ego is or which way it points globally."""
    rng = np.random.default_rng(seed)
    model = et.relative_model(name)
    pert = heading_perturbation(model, 4e-6)
    rel, ego = random_states(name, 8, rng)
    moved = ego.copy()
    moved[:, :3] = rng.uniform(-1000, 1000, (8, 3))
    q1, q2 = pert.covariance(rel, ego), pert.covariance(rel, moved)
    np.testing.assert_allclose(q1, q2, rtol=1e-9, atol=1e-12)
    assert np.min(np.linalg.eigvalsh(q1)) > -1e-12 * np.max(np.abs(q1))
    np.testing.assert_allclose(q1, np.swapaxes(q1, 1, 2), atol=1e-15)


@pytest.mark.parametrize("name", ["B", "C"])
def test_residuals_of_the_studys_generator_are_gamma_w_gamma(name):
    """The study's generator with its heading perturbation only (no CTRA noise): the relative
    state after one step minus the noise-free prediction is Gamma delta; its NEES against the
    rank-2 covariance Gamma W Gamma^T (pseudo-inverse) is chi-square with 2 degrees of freedom."""
    sigma = 0.01
    scen = Scenario(ctra_noise=(0.0, 0.0), heading_perturbation_std_rad=sigma)
    n = 400
    seeds = np.random.SeedSequence(7).spawn(n)
    traj = generate(scen, 2, DT, seeds, ["followed", "oncoming", "crossing", "followed"] * (n // 4))
    model = et.relative_model(name)
    target = traj.target if name == "C" else cartesian(traj.target)
    rel = model.to_relative(target.reshape(2 * n, -1), traj.ego.reshape(2 * n, -1)).reshape(2, n, -1)
    pred = model.transition(rel[0], traj.ego[0], DT)
    resid = rel[1] - pred
    for i in model.angle_indices:
        resid[:, i] = wrap_angle(resid[:, i])
    q = heading_perturbation(model, sigma**2)(rel[0], traj.ego[0], np.full(n, DT))
    stat = np.einsum("ni,nij,nj->n", resid, np.linalg.pinv(q, rcond=1e-10, hermitian=True), resid)
    lo, hi = chi2.ppf([0.005, 0.995], 2 * n) / n
    assert lo < stat.mean() < hi, (stat.mean(), lo, hi)


def simulate(model, n, k, rng, sigma, v_target):
    """Truth from the model's own transition plus the heading perturbation after every step; the
    ego estimate is the truth plus white noise."""
    ego_tr = GlobalTransition("ctra")
    pert = heading_perturbation(model, sigma**2)
    ego = np.column_stack([np.zeros(n), np.zeros(n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.2, 0.2, n),
                           rng.uniform(12, 25, n), rng.uniform(-1, 1, n)])
    rel = np.column_stack([rng.uniform(15, 50, n), rng.uniform(-8, 8, n), rng.uniform(-0.3, 0.3, n),
                           rng.uniform(-0.2, 0.2, n), rng.uniform(12, 25, n), rng.uniform(-1, 1, n)])
    rels, egos = [rel], [ego]
    v_ego = np.diag([1.0, 25.0])
    for _ in range(k - 1):
        nu_t = rng.multivariate_normal(np.zeros(2), v_target, n)
        nu_e = rng.multivariate_normal(np.zeros(2), v_ego, n)
        r1 = model.transition(rels[-1], egos[-1], DT, np.column_stack([nu_t, nu_e]))
        e1 = ego_tr.transition(egos[-1], DT, nu_e)
        d = rng.normal(size=(n, 2)) * sigma
        rels.append(pert.apply(r1, e1, d))
        e1 = e1.copy()
        e1[:, 2] += d[:, 1]
        egos.append(e1)
    p_ego = np.diag([0.0, 0.0, 1e-4, 0.01**2, 0.1**2, 0.2**2])
    egos = np.stack(egos)
    ego_est = egos + rng.normal(size=egos.shape) * np.sqrt(np.diag(p_ego))
    return np.stack(rels), ego_est, p_ego


def test_matched_filter_is_consistent_and_the_unmatched_one_is_not():
    """Model C on data with a heading perturbation of 0.005 rad per step (truth from the model's
    own transition): the matched filter's NEES lies in its interval (per-step M n dof), the
    filter without the perturbation is overconfident. (At 0.01 rad per step, 0.25 rad/s of white
    yaw-rate noise at 25 Hz, the matched EKF's median trajectory is still consistent but 2 of 100
    diverge — a limit of the EKF, not of the noise model: docs/bounds.md.)"""
    rng = np.random.default_rng(11)
    model = et.relative_model("C")
    n, k, sigma = 100, 120, 0.005
    v_target = np.diag([0.3, 4.0])
    rel, ego_est, p_ego = simulate(model, n, k, rng, sigma, v_target)
    sensor = et.sensors.relative_position(model, [0.3, 0.3])
    z = rel[:, :, :2] + rng.normal(size=(k, n, 2)) * 0.3
    P0 = np.diag([0.3, 0.3, 0.05, 0.05, 0.5, 0.5]) ** 2
    x0 = rel[0] + rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0).T
    V = np.diag([*np.diag(v_target), 1.0, 25.0])
    lo, hi = chi2.ppf([0.025, 0.975], n * 6) / n
    out = {}
    for label, extra in (("matched", heading_perturbation(model, sigma**2)), ("unmatched", None)):
        ekf = relative_ekf(model, V, extra_noise=extra)
        hist = run_filter(ekf, Gaussian(x0, np.broadcast_to(P0, (n, 6, 6)).copy()), np.full(k, DT), z, sensor,
                          x_ego=ego_est, P_ego=np.broadcast_to(p_ego, (k, n, 6, 6)))
        e = rel - hist.x
        e[..., 2] = wrap_angle(e[..., 2])
        out[label] = np.einsum("...i,...i->...", e, np.linalg.solve(hist.P, e[..., None])[..., 0]).mean()
    assert lo < out["matched"] < hi, (out, lo, hi)
    assert out["unmatched"] > 1.5 * hi, out


def test_rotate_motion_refuses_a_custom_layout_and_bad_arguments_are_named():
    import sympy as sp

    x, y, u = sp.symbols("x y u", real=True)
    custom = GlobalModel.from_expressions("custom", [x, y], [u], [u, u])
    with pytest.raises(ModelError, match="heading perturbation"):
        rotate_motion(custom, sp.Matrix([x, y]), sp.Symbol("d"))
    model = et.relative_model("C")
    with pytest.raises(InputError, match="no component 'psi_rel'"):
        PerturbationNoise(model, target={"psi_rel": 1.0})
    with pytest.raises(InputError, match="variance of 'heading'"):
        PerturbationNoise(model, ego={"heading": -1.0})
    with pytest.raises(InputError, match=r"target\['heading'\]: expected a number, got 'abc'"):
        PerturbationNoise(model, target={"heading": "abc"})
    with pytest.raises(InputError, match="nothing is perturbed"):
        PerturbationNoise(model)
    with pytest.raises(InputError, match="mapping"):
        PerturbationNoise(model, target=[("heading", 1.0)])
    with pytest.raises(InputError, match="RelativeModel"):
        PerturbationNoise("C", target={"heading": 1.0})
    b = PerturbationNoise(et.relative_model("B"), target={"heading": 1.0, "x_dot": 0.5})
    assert b.names == ("target:heading", "target:x_dot") and b.W.shape == (2, 2)
    pert = heading_perturbation(model, 1.0)
    with pytest.raises(InputError, match="x_rel"):
        pert.jacobian(np.zeros((2, 5)), np.zeros((2, 6)))
    with pytest.raises(InputError, match="delta"):
        pert.apply(np.zeros((2, 6)), np.zeros((2, 6)), np.zeros((2, 3)))
