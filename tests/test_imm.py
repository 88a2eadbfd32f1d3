"""The IMM filter, the state conversion between relative models, moment matching, the IMM smoother.

Independent truth:

* one mode (or identical modes): the IMM is its EKF, and its smoother the EKF's RTS smoother;
* a linear-Gaussian case (model B with the ego at rest, no ego noise: the white-noise-jerk
  chain in the ego's axes), where a plain NumPy Kalman filter and RTS smoother per mode, and an
  enumeration of every mode sequence, give the exact posterior;
* the conversion against the hand-written maps of ``tests/oracle.py`` and finite differences;
* moment matching and the conversion's first-order moments against Monte Carlo;
* NEES of the IMM on a manoeuvring (mode-switching) target simulated from its own modes.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

import egotrack as et
import oracle
from egotrack import sensors
from egotrack.compiled.global_model import GlobalTransition
from egotrack.defaults import PAPER_CTRA_NOISE, unmeasured_sigma
from egotrack.errors import InputError, ModelError
from egotrack.filters import Gaussian, initialize_paper, relative_ekf, run_filter
from egotrack.filters.conversion import state_conversion, state_from_kinematics
from egotrack.filters.core import reset_to_prior
from egotrack.filters.imm import IMMState, InteractingMultipleModel, ModeSensors
from egotrack.filters.imm_smoother import smooth_imm
from egotrack.filters.mixture import moment_match
from egotrack.filters.smoother import rts_smoother
from egotrack.geometry import wrap_angle
from egotrack.symbolic.models import GlobalModel, Layout

DT = 0.04
V_EGO = np.diag(PAPER_CTRA_NOISE)
P_EGO = np.diag([0.0, 0.0, 1e-4, 0.01**2, 0.1**2, 0.2**2])


def c_filter(scale: float = 1.0, V_t=(1.0, 25.0)):
    C = et.relative_model("C")
    return relative_ekf(C, np.diag([V_t[0] * scale, V_t[1] * scale, *np.diag(V_EGO)]))


def ego_track(k: int, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """A CTRA ego (K, N, 6) and its estimate's covariance (K, N, 6, 6)."""
    tr = GlobalTransition("ctra")
    e = [np.column_stack([np.zeros(n), np.zeros(n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.2, 0.2, n),
                          rng.uniform(12, 25, n), rng.uniform(-1, 1, n)])]
    for _ in range(k - 1):
        e.append(tr.transition(e[-1], DT, rng.multivariate_normal([0, 0], V_EGO, n)))
    return np.stack(e), np.broadcast_to(P_EGO, (k, n, 6, 6)).copy()


# -- one mode, identical modes ------------------------------------------------------------------


@pytest.fixture(scope="module")
def radar_run():
    """Model C with radar (an angle component and an ego Jacobian), dropouts, 6 tracks."""
    rng = np.random.default_rng(11)
    k, n = 60, 6
    C = et.relative_model("C")
    xe, pe = ego_track(k, n, rng)
    rad = sensors.radar(C, 0.5, 0.01, 0.3)
    rel = np.column_stack([rng.uniform(15, 40, n), rng.uniform(-5, 5, n), rng.uniform(-0.2, 0.2, n),
                           np.zeros(n), rng.uniform(10, 20, n), np.zeros(n)])
    z = np.stack([rad.simulate(rel, xe[j], rng=rng) for j in range(k)])  # a slowly drifting scene
    z[..., 0] += np.linspace(0, 8, k)[:, None]
    mask = rng.uniform(size=(k, n)) > 0.2
    z[~mask] = np.nan
    start = Gaussian(rel + rng.normal(size=rel.shape) * [0.5, 0.5, 0.05, 0.05, 1, 0.5],
                     np.broadcast_to(np.diag([0.5, 0.5, 0.05, 0.05, 1, 0.5]) ** 2, (n, 6, 6)).copy())
    return {"z": z, "mask": mask, "xe": xe, "pe": pe, "sensor": rad, "start": start, "dt": np.full(k, DT)}


def run_imm(imm, run, **kw):
    return imm.run(imm.initial_state(run["start"]), run["dt"], run["z"], run["sensor"], x_ego=run["xe"],
                   P_ego=run["pe"], mask=run["mask"], **kw)


@pytest.mark.parametrize("modes", [1, 3])
def test_imm_of_one_or_identical_modes_is_the_ekf(radar_run, modes):
    ekf = c_filter()
    ref = run_filter(ekf, radar_run["start"], radar_run["dt"], radar_run["z"], radar_run["sensor"],
                     x_ego=radar_run["xe"], P_ego=radar_run["pe"], mask=radar_run["mask"])
    markov = np.full((modes, modes), 0.1 / max(modes - 1, 1)) + np.eye(modes) * (0.9 - 0.1 / max(modes - 1, 1)) \
        if modes > 1 else [[1.0]]
    mu0 = np.arange(1, modes + 1) / np.sum(np.arange(1, modes + 1))
    imm = InteractingMultipleModel([ekf] * modes, markov, mu0)
    h = run_imm(imm, radar_run)
    scale = np.abs(ref.x).max()
    assert np.max(np.abs(wrap_angle(h.x - ref.x))) < 1e-12 * scale
    assert np.max(np.abs(h.P - ref.P)) < 1e-12 * np.abs(ref.P).max()
    ok = radar_run["mask"][1:]
    for got, want in ((h.nis, ref.nis), (h.log_likelihood, ref.log_likelihood)):
        assert np.array_equal(np.isnan(got), np.isnan(want))
        assert np.nanmax(np.abs(got - want)) < 1e-9 * np.nanmax(np.abs(want))
    assert np.isnan(h.nis[1:][~ok]).all()
    # identical likelihoods: the mode probabilities only follow the Markov chain, mu_k = mu_0 Pi^k
    expected = mu0 @ np.linalg.matrix_power(np.asarray(markov, dtype=float), radar_run["z"].shape[0] - 1)
    assert np.allclose(h.mode_probabilities[-1], expected, atol=1e-12)


def test_imm_smoother_of_one_or_identical_modes_is_the_rts_smoother(radar_run):
    ekf = c_filter()
    ref = run_filter(ekf, radar_run["start"], radar_run["dt"], radar_run["z"], radar_run["sensor"],
                     x_ego=radar_run["xe"], P_ego=radar_run["pe"], mask=radar_run["mask"])
    rts = rts_smoother(ekf, ref, radar_run["dt"], x_ego=radar_run["xe"], P_ego=radar_run["pe"])
    for imm in (InteractingMultipleModel([ekf], [[1.0]]),
                InteractingMultipleModel([ekf, ekf], [[0.8, 0.2], [0.3, 0.7]], [0.4, 0.6])):
        h = run_imm(imm, radar_run)
        s = smooth_imm(imm, h, radar_run["dt"], x_ego=radar_run["xe"], P_ego=radar_run["pe"])
        assert np.max(np.abs(wrap_angle(s.x - rts.x))) < 1e-10 * np.abs(rts.x).max()
        assert np.max(np.abs(s.P - rts.P)) < 1e-10 * np.abs(rts.P).max()


# -- the linear-Gaussian case: exact posteriors --------------------------------------------------

EGO_AT_REST = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
DT_LIN = 0.1
R_LIN = np.diag([0.2**2, 0.2**2])
P0_LIN = np.diag([0.2, 0.2, 2.0, 2.0, 1.0, 1.0]) ** 2
Q_LEVELS = (0.5, 200.0)  # jerk variances of the two modes, m^2/s^6


def linear_mode(q: float):
    """Model B with the ego at rest and no ego noise: the jerk chain in the ego's axes."""
    return relative_ekf(et.relative_model("B"), np.diag([q, q, 0.0, 0.0]))


def wnj_matrices(q: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of the white-noise-jerk chain with the jerk held over the step, states (x, y,
    x_dot, y_dot, x_ddot, y_ddot), written out independently of egotrack."""
    f1 = np.array([[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]])
    g = np.array([dt**3 / 6, dt**2 / 2, dt])
    return np.kron(f1, np.eye(2)), q * np.kron(np.outer(g, g), np.eye(2))


H_LIN = np.kron(np.array([[1.0, 0, 0]]), np.eye(2))


def kalman(x0, P0, z, Fs, Qs):
    """Plain NumPy Kalman filter over rows; Fs, Qs: (K, rows, 6, 6) per step (row-specific).
    Returns filtered, predicted moments and each step's log-likelihood."""
    k = z.shape[0]
    x, P = x0.copy(), P0.copy()
    xs, Ps, xp, Pp, ll = [x], [P], [], [], [np.zeros(len(x))]
    for j in range(1, k):
        x = np.einsum("rij,rj->ri", Fs[j], x)
        P = Fs[j] @ P @ np.swapaxes(Fs[j], 1, 2) + Qs[j]
        xp.append(x)
        Pp.append(P)
        S = H_LIN @ P @ H_LIN.T + R_LIN
        nu = z[j] - x @ H_LIN.T
        Sinv = np.linalg.inv(S)
        K = P @ H_LIN.T @ Sinv
        x = x + np.einsum("rij,rj->ri", K, nu)
        P = (np.eye(6) - K @ H_LIN) @ P
        ll.append(-0.5 * (np.einsum("ri,rij,rj->r", nu, Sinv, nu) + np.linalg.slogdet(S)[1] + 2 * np.log(2 * np.pi)))
        xs.append(x)
        Ps.append(P)
    return np.stack(xs), np.stack(Ps), np.stack(xp), np.stack(Pp), np.stack(ll)


def rts(xs, Ps, xp, Pp, Fs):
    x_s, P_s = xs.copy(), Ps.copy()
    for j in range(xs.shape[0] - 2, -1, -1):
        G = Ps[j] @ np.swapaxes(Fs[j + 1], 1, 2) @ np.linalg.inv(Pp[j])
        x_s[j] = xs[j] + np.einsum("rij,rj->ri", G, x_s[j + 1] - xp[j])
        P_s[j] = Ps[j] + G @ (P_s[j + 1] - Pp[j]) @ np.swapaxes(G, 1, 2)
    return x_s, P_s


@pytest.fixture(scope="module")
def linear_case():
    """A jump-Markov white-noise-jerk target (modes of Q_LEVELS) seen by relative position."""
    rng = np.random.default_rng(5)
    k, n = 9, 4
    markov = np.array([[0.85, 0.15], [0.2, 0.8]])
    mats = [wnj_matrices(q, DT_LIN) for q in Q_LEVELS]
    x0 = np.array([20.0, -2.0, 5.0, 1.0, 0.5, -0.5])
    truth = [x0 + rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0_LIN).T]
    mode = rng.integers(0, 2, n)
    for _ in range(k - 1):
        mode = np.array([rng.choice(2, p=markov[r]) for r in mode])
        F = np.stack([mats[r][0] for r in mode])
        Q = np.stack([mats[r][1] for r in mode])
        w = np.einsum("rij,rj->ri", np.linalg.cholesky(Q + 1e-15 * np.eye(6)), rng.normal(size=(n, 6)))
        truth.append(np.einsum("rij,rj->ri", F, truth[-1]) + w)
    truth = np.stack(truth)
    z = truth[..., :2] + rng.normal(size=(k, n, 2)) * 0.2
    start = Gaussian(np.tile(x0, (n, 1)), np.broadcast_to(P0_LIN, (n, 6, 6)).copy())
    xe = np.broadcast_to(EGO_AT_REST, (k, n, 6)).copy()
    pe = np.zeros((k, n, 6, 6))
    return {"z": z, "start": start, "xe": xe, "pe": pe, "markov": markov, "mats": mats, "k": k, "n": n}


def test_linear_mode_is_the_numpy_kalman_filter(linear_case):
    """The premise of the exact tests: with the ego at rest, B is the jerk chain."""
    c = linear_case
    B = et.relative_model("B")
    sensor = sensors.relative_position(B, 0.2)
    for q, (F, Q) in zip(Q_LEVELS, c["mats"], strict=True):
        h = run_filter(linear_mode(q), c["start"], np.full(c["k"], DT_LIN), c["z"], sensor, x_ego=c["xe"],
                       P_ego=c["pe"])
        Fs, Qs = (np.broadcast_to(a, (c["k"], c["n"], 6, 6)) for a in (F, Q))
        xs, Ps, _, _, ll = kalman(c["start"].x, c["start"].P, c["z"], Fs, Qs)
        assert np.allclose(h.x, xs, rtol=0, atol=1e-9)
        assert np.allclose(h.P, Ps, rtol=0, atol=1e-9)
        assert np.allclose(h.log_likelihood[1:], ll[1:], rtol=0, atol=1e-9)


def linear_imm(markov, mu0=(0.5, 0.5)):
    return InteractingMultipleModel([linear_mode(q) for q in Q_LEVELS], markov, mu0)


def test_static_modes_give_the_bayes_posterior_of_the_mode(linear_case):
    """Markov matrix I: no mixing, each mode is its own Kalman filter, and the mode probabilities
    are the exact posterior P(mode | Z_k) ∝ mu_0 prod_k N(nu_k; 0, S_k); the smoother keeps the
    final probabilities at every step and smooths each mode by its own RTS."""
    c = linear_case
    mu0 = np.array([0.3, 0.7])
    imm = linear_imm(np.eye(2), mu0)
    B = et.relative_model("B")
    h = imm.run(imm.initial_state(c["start"]), np.full(c["k"], DT_LIN), c["z"], sensors.relative_position(B, 0.2),
                x_ego=c["xe"], P_ego=c["pe"])
    logs, per_mode = [], []
    for F, Q in c["mats"]:
        Fs, Qs = (np.broadcast_to(a, (c["k"], c["n"], 6, 6)) for a in (F, Q))
        xs, Ps, xp, Pp, ll = kalman(c["start"].x, c["start"].P, c["z"], Fs, Qs)
        logs.append(np.cumsum(ll, axis=0))
        per_mode.append(rts(xs, Ps, xp, Pp, Fs))
    log_post = np.log(mu0) + np.stack(logs, axis=-1)  # (K, N, 2)
    post = np.exp(log_post - log_post.max(axis=-1, keepdims=True))
    post /= post.sum(axis=-1, keepdims=True)
    assert np.allclose(h.mode_probabilities, post, rtol=0, atol=1e-10)
    s = smooth_imm(imm, h, np.full(c["k"], DT_LIN), x_ego=c["xe"], P_ego=c["pe"])
    assert np.allclose(s.mode_probabilities, post[-1][None], rtol=0, atol=1e-10)
    for j in range(2):
        assert np.allclose(s.mode_x[j], per_mode[j][0], rtol=0, atol=1e-8)
        assert np.allclose(s.mode_cov[j], per_mode[j][1], rtol=0, atol=1e-8)
    w = post[-1]
    mean = w[None, :, 0, None] * per_mode[0][0] + w[None, :, 1, None] * per_mode[1][0]
    assert np.allclose(s.x, mean, rtol=0, atol=1e-8)


def exact_posterior(c):
    """Every mode sequence r_1 .. r_{K-1} enumerated (r_0 only enters through Pi): the exact
    filtered and smoothed mode probabilities and means of the jump-Markov linear system."""
    k, n = c["k"], c["n"]
    seqs = np.array(list(itertools.product((0, 1), repeat=k - 1)))  # (S, K-1)
    s = len(seqs)
    c1 = np.array([0.5, 0.5]) @ c["markov"]
    log_prior = np.log(c1[seqs[:, 0]]) + np.sum(np.log(c["markov"][seqs[:, :-1], seqs[:, 1:]]), axis=1)
    Fs = np.zeros((k, s * n, 6, 6))
    Qs = np.zeros((k, s * n, 6, 6))
    for j in range(1, k):
        Fs[j] = np.repeat(np.stack([c["mats"][r][0] for r in seqs[:, j - 1]]), n, axis=0)
        Qs[j] = np.repeat(np.stack([c["mats"][r][1] for r in seqs[:, j - 1]]), n, axis=0)
    z = np.tile(c["z"], (1, s, 1))
    x0, P0 = np.tile(c["start"].x, (s, 1)), np.tile(c["start"].P, (s, 1, 1))
    xs, Ps, xp, Pp, ll = kalman(x0, P0, z, Fs, Qs)
    x_s, _ = rts(xs, Ps, xp, Pp, Fs)
    logw = log_prior[None, :, None] + np.cumsum(ll, axis=0).reshape(k, s, n)  # (K, S, N)
    w = np.exp(logw - logw.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    mode_at = np.concatenate([np.full((s, 1), -1), seqs], axis=1)  # mode of the step into k
    filt_mu = np.stack([np.einsum("sn,s->n", w[j], mode_at[:, j] == 1) for j in range(1, k)])
    filt_x = np.einsum("ksn,ksni->kni", w, xs.reshape(k, s, n, 6))
    wK = w[-1]
    smooth_mu = np.stack([np.einsum("sn,s->n", wK, mode_at[:, j] == 1) for j in range(1, k)])
    smooth_x = np.einsum("sn,ksni->kni", wK, x_s.reshape(k, s, n, 6))
    return filt_mu, filt_x, smooth_mu, smooth_x


def test_imm_and_its_smoother_approximate_the_exact_switching_posterior(linear_case):
    """Against the enumeration of all 2^8 mode sequences. The IMM is an approximation (it merges
    the mixture every step), so the checks are bounds: filtered mode probabilities within 0.05 and
    means within a quarter of the posterior standard deviation; smoothed means so in RMS over
    steps, tracks and components, and much nearer the exact smoothed means than the filtered ones
    are. Kim's smoothed mode probabilities do not see the states' evidence about the mode
    (imm_smoother's docstring): they are only checked to be probabilities that end at the
    filtered ones."""
    c = linear_case
    imm = linear_imm(c["markov"])
    B = et.relative_model("B")
    dt = np.full(c["k"], DT_LIN)
    h = imm.run(imm.initial_state(c["start"]), dt, c["z"], sensors.relative_position(B, 0.2), x_ego=c["xe"],
                P_ego=c["pe"])
    s = smooth_imm(imm, h, dt, x_ego=c["xe"], P_ego=c["pe"])
    filt_mu, filt_x, _, smooth_x = exact_posterior(c)
    sd = np.sqrt(np.diagonal(h.P, axis1=2, axis2=3))
    assert np.max(np.abs(h.mode_probabilities[1:, :, 1] - filt_mu)) < 0.05
    assert np.max(np.abs(h.x - filt_x) / sd) < 0.25
    sd_s = np.sqrt(np.diagonal(s.P, axis1=2, axis2=3))
    rms = np.sqrt(np.mean(((s.x - smooth_x) / sd_s) ** 2))
    assert rms < 0.25
    assert rms < 0.2 * np.sqrt(np.mean(((h.x - smooth_x) / sd_s) ** 2))
    assert np.allclose(s.mode_probabilities.sum(axis=-1), 1.0) and np.all(s.mode_probabilities >= 0)
    assert np.array_equal(s.mode_probabilities[-1], h.mode_probabilities[-1])


# -- moment matching ------------------------------------------------------------------------------


@pytest.mark.parametrize("compiled", [False, True])
def test_moment_matching_equals_a_monte_carlo_of_the_mixture(compiled):
    """Three Gaussians, one component an angle near +-pi: the matched mean and covariance are
    the mixture's (sample moments of 400 000 draws, angles unwrapped about the reference), in
    the NumPy form and the compiled one."""
    rng = np.random.default_rng(2)
    w = np.array([0.5, 0.3, 0.2])
    means = np.array([[1.0, 3.1], [2.0, -3.05], [-1.0, 2.9]])
    covs = np.array([np.diag([0.3, 0.01]), [[0.5, 0.02], [0.02, 0.02]], np.diag([0.1, 0.005])])
    mean, cov = moment_match(w[None], means[None], covs[None], angle_indices=(1,), compiled=compiled)
    n = 400_000
    comp = rng.choice(3, size=n, p=w)
    draws = means[comp] + np.einsum("nij,nj->ni", np.linalg.cholesky(covs)[comp], rng.normal(size=(n, 2)))
    draws[:, 1] = 3.1 + wrap_angle(draws[:, 1] - 3.1)  # one branch of the angle, about the reference
    mc_mean, mc_cov = draws.mean(axis=0), np.cov(draws.T)
    se = np.sqrt(np.diag(mc_cov) / n)
    assert np.all(np.abs(wrap_angle(mean[0] - mc_mean)) < 4 * se)
    assert np.allclose(cov[0], mc_cov, rtol=0.02, atol=1e-4)


@pytest.mark.parametrize("compiled", [False, True])
def test_moment_matching_aligns_the_heading_branch(compiled):
    """(psi, v, a) and (psi + pi, -v, -a) are the same motion: a C state on the other branch
    averages like the same state."""
    names = et.relative_model("C").state_names
    from egotrack.filters.mixture import heading_symmetry

    x = np.array([10.0, 2.0, 0.4, 0.1, 12.0, 1.0])
    other = x * [1, 1, 1, 1, -1, -1]
    other[2] = wrap_angle(x[2] + np.pi)
    P = np.diag([1.0, 1.0, 0.01, 0.01, 0.5, 0.2])
    mean, cov = moment_match(np.array([[0.6, 0.4]]), np.stack([x, other])[None], np.stack([P, P])[None],
                             angle_indices=(2,), symmetry=heading_symmetry(names), compiled=compiled)
    assert np.allclose(mean[0], x, atol=1e-12)
    assert np.allclose(cov[0], P, atol=1e-12)


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 6), st.integers(1, 4), st.integers(0, 2**32 - 1), st.booleans(), st.booleans(), st.booleans())
def test_compiled_moment_matching_is_the_numpy_form(n, k, seed, with_covs, with_reference, zero_weight):
    """The compiled form (the numba backend's IMM) against the NumPy reference: C's states with
    headings and means scattered across ±π and both branches, any reference, weights with zeros."""
    from egotrack.filters.mixture import heading_symmetry

    rng = np.random.default_rng(seed)
    means = rng.normal(size=(n, k, 6)) * [5, 5, 3, 0.3, 8, 1]
    means[..., 2] = rng.uniform(-np.pi, np.pi, size=(n, k))
    L = rng.normal(size=(n, k, 6, 6)) * 0.2
    covs = L @ np.swapaxes(L, -1, -2) if with_covs else None
    w = rng.uniform(size=(n, k))
    if zero_weight and k > 1:
        w[:, 0] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    ref = rng.integers(0, k, size=n) if with_reference else None
    kw = {"angle_indices": (2,), "symmetry": heading_symmetry(et.relative_model("C").state_names), "reference": ref}
    mean, cov = moment_match(w, means, covs, **kw)
    got_mean, got_cov = moment_match(w, means, covs, compiled=True, **kw)
    assert got_mean.shape == (n, 6) and got_cov.shape == (n, 6, 6)
    assert np.allclose(wrap_angle(got_mean - mean), 0.0, atol=1e-12)
    assert np.allclose(got_cov, cov, rtol=1e-12, atol=1e-12)
    assert np.array_equal(got_cov, np.swapaxes(got_cov, 1, 2))


def test_compiled_moment_matching_takes_what_the_numpy_form_takes():
    """Broadcast weights, covariances and references, non-symmetric covariances (their symmetric
    part) and integer means give the NumPy form's result; a reference out of range is refused by
    both (the compiled loop itself checks nothing)."""
    from egotrack.filters.mixture import heading_symmetry

    rng = np.random.default_rng(9)
    means = rng.normal(size=(5, 3, 6)) * 3
    L = rng.normal(size=(1, 3, 6, 6))
    lopsided = L @ np.swapaxes(L, -1, -2) + 0.01 * rng.normal(size=(1, 3, 6, 6))  # (1, K, n, n), not symmetric
    kw = {"angle_indices": (2,), "symmetry": heading_symmetry(et.relative_model("C").state_names)}
    for w, covs, ref in ((np.array([[0.2, 0.5, 0.3]]), lopsided, 1), (np.full((5, 3), 1 / 3), None, -1),
                         (np.full((5, 3), 1 / 3), lopsided[0], np.array([0, 2, 1, 0, -3]))):
        want = moment_match(w, means, covs, reference=ref, **kw)
        got = moment_match(w, means, covs, reference=ref, compiled=True, **kw)
        assert np.allclose(wrap_angle(got[0] - want[0]), 0.0, atol=1e-12) and np.allclose(got[1], want[1], atol=1e-12)
    ints = np.rint(means).astype(int)
    assert np.allclose(moment_match(np.full((5, 3), 1 / 3), ints, compiled=True, **kw)[1],
                       moment_match(np.full((5, 3), 1 / 3), ints, **kw)[1], atol=1e-12)
    for compiled in (False, True):
        with pytest.raises(IndexError):
            moment_match(np.full((5, 3), 1 / 3), means, reference=np.full(5, 3), compiled=compiled, **kw)


# -- state conversion ------------------------------------------------------------------------------


def random_states(rng, n):
    xe = np.column_stack([rng.normal(0, 50, n), rng.normal(0, 50, n), rng.uniform(-np.pi, np.pi, n),
                          rng.normal(0, 0.2, n), rng.uniform(5, 25, n), rng.normal(0, 1, n)])
    xb = np.column_stack([rng.uniform(10, 50, n), rng.uniform(-10, 10, n), rng.normal(0, 10, n),
                          rng.normal(0, 10, n), rng.normal(0, 2, n), rng.normal(0, 2, n)])
    return xb, xe


def ctra_from_cartesian(xt):
    """Global WNJ state -> CTRA state, by hand (heading of the velocity, speed, yaw rate, tangential
    acceleration)."""
    px, py, vx, vy, ax, ay = xt
    v = np.hypot(vx, vy)
    return np.array([px, py, np.arctan2(vy, vx), (vx * ay - vy * ax) / v**2, v, (vx * ax + vy * ay) / v])


def test_b_to_c_conversion_matches_the_hand_written_maps():
    rng = np.random.default_rng(3)
    xb, xe = random_states(rng, 20)
    B, C, A = (et.relative_model(m) for m in "BCA")
    got = state_conversion(B, C).convert(xb, xe)
    want = np.stack([oracle.m_mixed_ctra(ctra_from_cartesian(oracle.m_mixed_inv(x, e)), e) for x, e in zip(xb, xe,
                                                                                                            strict=True)])
    want[:, 2] = wrap_angle(want[:, 2])
    assert np.allclose(wrap_angle(got - want), 0, atol=1e-9)
    back = state_conversion(C, B).convert(got, xe)
    assert np.allclose(back, xb, atol=1e-9)
    # A (pure relative) depends on the ego's motion: through the maps at the actual ego pose
    got_a = state_conversion(A, C).convert(xb, xe)
    want_a = np.stack([oracle.m_mixed_ctra(ctra_from_cartesian(oracle.m_pure_inv(x, e)), e) for x, e in zip(xb, xe,
                                                                                                             strict=True)])
    assert np.allclose(wrap_angle(got_a - want_a), 0, atol=1e-8)
    assert state_conversion(A, C).needs_ego and not state_conversion(B, C).needs_ego
    assert np.allclose(state_conversion(C, A).convert(got_a, xe), xb, atol=1e-8)


@pytest.mark.parametrize("pair", ["BC", "CB", "AC", "AB"])
def test_conversion_jacobians_match_finite_differences(pair):
    rng = np.random.default_rng(4)
    xb, xe = random_states(rng, 8)
    src, dst = (et.relative_model(m) for m in pair)
    conv = state_conversion(src, dst)
    x = xb if pair[0] != "C" else state_conversion(et.relative_model("B"), src).convert(xb, xe)
    J, Je = conv.jacobians(x, xe)
    h = 1e-6
    for arg, jac in ((0, J), (1, Je)):
        for i in range(6):
            step = np.zeros(6)
            step[i] = h
            args_p, args_m = [x, xe], [x, xe]
            args_p[arg] = args_p[arg] + step
            args_m[arg] = args_m[arg] - step
            fd = wrap_angle(conv.convert(*args_p) - conv.convert(*args_m)) / (2 * h)
            assert np.allclose(jac[:, :, i], fd, rtol=1e-6, atol=1e-6), (pair, arg, i)


def _fd_hessians(conv, x, xe, h=1e-5):
    """d²(x_T)_k/dz², z = (x_S, x_ego), per track (N, n_target, q, q): central differences of the
    conversion's Jacobians (themselves held to finite differences of the map above)."""
    n_s = x.shape[1]
    q = n_s + xe.shape[1]
    H = np.empty((x.shape[0], conv.n_target, q, q))
    for i in range(q):
        step = np.zeros(q)
        step[i] = h
        plus = conv.jacobians(x + step[:n_s], xe + step[n_s:])
        minus = conv.jacobians(x - step[:n_s], xe - step[n_s:])
        H[:, :, :, i] = (np.concatenate(plus, axis=2) - np.concatenate(minus, axis=2)) / (2 * h)
    return (H + np.swapaxes(H, 2, 3)) / 2


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("pair", ["BC", "CB", "AC", "CA"])
def test_conversion_moments_kernel_is_the_formula_of_its_order(pair, order):
    """The one-kernel moments (the IMM's hot path) against J P Jᵀ + J_ego P_ego J_egoᵀ and P Jᵀ
    from the conversion's Jacobians (checked against finite differences above), per track, and
    to second order ½ tr(H_k P_z) and ½ tr(H_k P_z H_l P_z) with the Hessians over z = (x, x_ego)
    taken by finite differences of those Jacobians."""
    rng = np.random.default_rng(5)
    xb, xe = random_states(rng, 7)
    src, dst = (et.relative_model(m) for m in pair)
    conv = state_conversion(src, dst, order)
    x = xb if pair[0] != "C" else state_conversion(et.relative_model("B"), src).convert(xb, xe)
    L = rng.standard_normal((7, 6, 6)) * 0.03  # (components reset to their prior: compared as reset)
    P = L @ np.swapaxes(L, 1, 2) + 1e-3 * np.eye(6)
    Pe = np.diag([0.1, 0.01, 0.3, 0.2, 0.01, 0.02])
    J, Je = conv.jacobians(x, xe)
    y, Py, C = conv.moments(x, P, xe, Pe, cross=True)
    want = J @ P @ np.swapaxes(J, 1, 2) + (Je @ Pe @ np.swapaxes(Je, 1, 2) if conv.needs_ego else 0.0)
    want_mean, tol = conv.convert(x, xe), 1e-12
    if order == 2:
        Pz = np.zeros((7, 12, 12))
        Pz[:, :6, :6] = P
        if conv.needs_ego:
            Pz[:, 6:, 6:] = Pe
        HP = _fd_hessians(conv, x, xe) @ Pz[:, None]
        shift = 0.5 * np.trace(HP, axis1=2, axis2=3)
        # a component keeps its second-order terms where its shift is within its first-order spread
        keep = np.isfinite(shift) & (shift**2 <= np.diagonal(want, axis1=1, axis2=2))
        assert keep.mean() > 0.5  # (most do here)
        want_mean = want_mean + np.where(keep, shift, 0.0)
        shift = np.where(keep & np.isfinite(shift), shift, 0.0)
        want = want + 0.5 * np.einsum("nkac,nlca->nkl", HP, HP) * (keep[:, :, None] & keep[:, None, :])
        tol = 1e-7  # the differences' error
        for i in dst.angle_indices:
            want_mean[:, i] = wrap_angle(want_mean[:, i])
    # the components the conversion cannot determine here are reset to their prior, as the formula's would be
    want_y, want, reset = reset_to_prior(want_mean, (want + np.swapaxes(want, 1, 2)) / 2, conv._cap, conv._prior)
    # (the differences' error grows with the shift: scaled by it, review)
    scale = 1.0 + (np.abs(shift) if order == 2 else 0.0)
    assert np.all(np.abs(y - want_y) <= max(10 * tol, 1e-13) * (scale + np.abs(want_y)))
    assert np.array_equal(Py, np.swapaxes(Py, 1, 2))  # symmetric by construction
    assert np.allclose(Py, want, rtol=tol, atol=tol * np.abs(want).max())
    assert np.allclose(C, np.where(reset[:, None, :], 0.0, P @ np.swapaxes(J, 1, 2)), rtol=1e-12, atol=1e-12)
    assert conv.needs_ego == (pair[0] == "A" or pair[1] == "A")
    if conv.needs_ego:  # the ego's covariance enters; without one the kernel gets zeros
        assert not np.allclose(conv.moments(x, P, xe, None)[1], Py)
    if order == 2 and not reset.all():  # the second-order terms are there (not a first-order kernel)
        first = state_conversion(src, dst, 1).moments(x, P, xe, Pe)
        assert not np.allclose(first[1], Py, rtol=1e-9, atol=0)


def _monte_carlo(conv, x, xe, P, n, rng):
    """Sample mean and covariance of *n* exactly converted draws of N(x, P), with their standard
    errors."""
    draws = conv.convert(x + rng.normal(size=(n, x.shape[1])) @ np.linalg.cholesky(P).T, np.repeat(xe, n, axis=0))
    mc_mean, mc_cov = draws.mean(axis=0), np.cov(draws.T)
    sd = np.sqrt(np.diag(mc_cov))
    return mc_mean, mc_cov, sd / np.sqrt(n), np.sqrt((np.outer(sd, sd) ** 2 + mc_cov**2) / n)


@pytest.mark.parametrize("order", [1, 2])
def test_conversion_against_a_monte_carlo_of_the_map(order):
    """B -> C at 15 m/s with a velocity known to 0.3 m/s: the moments of either order agree with
    the sample moments of 200 000 exactly converted draws (the first-order error, O(sigma^2 /
    v^2), is far below the tolerances here); docs/imm.md shows where they stop agreeing."""
    rng = np.random.default_rng(8)
    conv = state_conversion(et.relative_model("B"), et.relative_model("C"), order)
    x = np.array([[25.0, 3.0, 12.0, 9.0, 0.5, -0.3]])
    xe = np.array([[0.0, 0.0, 0.4, 0.05, 14.0, 0.2]])
    P = np.diag([0.5, 0.5, 0.3, 0.3, 0.2, 0.2]) ** 2
    g = conv.gaussian(Gaussian(x, P[None]), xe)
    mc_mean, mc_cov, se_mean, se_cov = _monte_carlo(conv, x, xe, P, 200_000, rng)
    sd = np.sqrt(np.diag(mc_cov))
    # the first-order map misses O(sigma^2 / v^2) of the moments: 1 % of each standard deviation here
    assert np.all(np.abs(g.x[0] - mc_mean) < 5 * se_mean + 0.01 * sd)
    assert np.all(np.abs(g.P[0] - mc_cov) < 5 * se_cov + 0.01 * np.outer(sd, sd))


def test_second_order_conversion_is_closer_to_the_monte_carlo_where_the_speed_is_low():
    """B -> C at 1 m/s with the velocity known to 0.3 m/s (sigma_v / v = 0.3, where docs/imm.md
    finds the first order 25 % short on the yaw rate's spread): the second-order mean of the
    speed and the spreads of heading and yaw rate are nearer the Monte Carlo's than the first
    order's, and the speed's mean within the sampling error."""
    rng = np.random.default_rng(9)
    B, C = et.relative_model("B"), et.relative_model("C")
    x = np.array([[25.0, 3.0, 0.8, 0.6, 0.5, -0.3]])
    xe = np.array([[0.0, 0.0, 0.4, 0.05, 14.0, 0.2]])
    P = np.diag([0.5, 0.5, 0.3, 0.3, 0.2, 0.2]) ** 2
    first, second = (state_conversion(B, C, k).gaussian(Gaussian(x, P[None]), xe) for k in (1, 2))
    mc_mean, mc_cov, se_mean, _ = _monte_carlo(state_conversion(B, C), x, xe, P, 200_000, rng)
    v, psi, psi_dot = 4, 2, 3
    assert abs(second.x[0, v] - mc_mean[v]) < 5 * se_mean[v] < abs(first.x[0, v] - mc_mean[v])
    for i in (psi, psi_dot):
        mc_sd = np.sqrt(mc_cov[i, i])
        assert abs(np.sqrt(second.P[0, i, i]) - mc_sd) < abs(np.sqrt(first.P[0, i, i]) - mc_sd)


def test_second_order_conversion_gives_a_still_target_a_velocity_across_its_heading():
    """C -> B at zero speed: the velocity over ground v (cos psi, sin psi) is flat in psi there,
    so the first-order covariance of the B velocity has rank one; the second order adds the
    product's variance P_vv P_psipsi across the heading (closed form for independent v and psi),
    and the Monte Carlo of the map, sigma_v^2 (1 - exp(-2 sigma_psi^2)) / 2, is near it."""
    rng = np.random.default_rng(10)
    B, C = et.relative_model("B"), et.relative_model("C")
    psi = 0.3
    x = np.array([[20.0, 1.0, psi, 0.02, 0.0, 0.1]])
    xe = np.array([[0.0, 0.0, 0.0, 0.0, 8.0, 0.0]])
    sd = np.array([0.3, 0.3, 0.3, 0.05, 0.5, 0.5])
    P = np.diag(sd**2)[None]
    across = np.array([-np.sin(psi), np.cos(psi)])
    first, second = (state_conversion(C, B, k).gaussian(Gaussian(x, P), xe) for k in (1, 2))
    assert across @ first.P[0, 2:4, 2:4] @ across == pytest.approx(0.0, abs=1e-15)
    assert across @ second.P[0, 2:4, 2:4] @ across == pytest.approx(sd[4] ** 2 * sd[2] ** 2, rel=1e-12)
    _, mc_cov, _, _ = _monte_carlo(state_conversion(C, B), x, xe, P[0], 200_000, rng)
    exact = sd[4] ** 2 * (1 - np.exp(-2 * sd[2] ** 2)) / 2
    assert across @ mc_cov[2:4, 2:4] @ across == pytest.approx(exact, rel=0.03)
    assert np.all(np.linalg.eigvalsh(second.P[0]) > 0)


def test_conversion_order_is_checked():
    B, C = et.relative_model("B"), et.relative_model("C")
    for bad in (0, 3, 1.5, True, "2"):
        with pytest.raises(InputError, match="order"):
            state_conversion(B, C, bad)
    assert state_conversion(B, C, np.int64(1)).order == 1
    assert state_conversion(B, C) is state_conversion(B, C, 2)
    modes = [relative_ekf(C, np.diag([0.3, 4.0, 1.0, 25.0])), relative_ekf(B, np.diag([2.0, 2.0, 1.0, 25.0]))]
    for bad in (0, 3, None):
        with pytest.raises(InputError, match="conversion_order"):
            InteractingMultipleModel(modes, [[0.9, 0.1], [0.1, 0.9]], conversion_order=bad)
    # a new track from one C estimate at rest: its B mode's velocity has variance across the
    # heading to second order (none to first)
    x = np.array([[20.0, 1.0, 0.3, 0.02, 0.0, 0.1]])
    P = np.diag([0.3, 0.3, 0.3, 0.05, 0.5, 0.5])[None] ** 2
    xe = np.array([[0.0, 0.0, 0.0, 0.0, 8.0, 0.0]])
    smallest = {}
    for k in (1, 2):
        imm = InteractingMultipleModel(modes, [[0.9, 0.1], [0.1, 0.9]], conversion_order=k)
        assert imm.conversion(0, 1).order == k
        smallest[k] = np.linalg.eigvalsh(imm.initial_state(Gaussian(x, P), x_ego=xe).modes[1].P[0, 2:4, 2:4])[0]
    assert smallest[1] == pytest.approx(0.0, abs=1e-15)
    assert smallest[2] == pytest.approx(0.5**2 * 0.3**2, rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(0, 6), st.integers(1, 7))
def test_compiled_reset_to_prior_is_the_numpy_form(seed, N, n):
    """The compiled reset (the conversions on the numba backend) against the NumPy reference, bit
    for bit: variances above their cap, non-finite variances and means, components never capped;
    where nothing is reset the caller keeps its arrays."""
    from egotrack.filters import _reset

    rng = np.random.default_rng(seed)
    M = rng.normal(size=(N, n, n))
    P = M @ np.swapaxes(M, 1, 2)
    x = rng.normal(size=(N, n))
    x[rng.random((N, n)) < 0.1] = np.nan
    if N and rng.random() < 0.4:
        i = rng.integers(n)
        P[rng.integers(N), i, i] = np.inf
    cap = np.where(rng.random(n) < 0.4, np.inf, rng.uniform(0.1, 3.0, n))
    prior = rng.uniform(1.0, 5.0, n)
    x.setflags(write=False)
    P.setflags(write=False)
    want_x, want_P, want_reset = reset_to_prior(x, P, cap, prior)
    reset, got_x, got_P = _reset.reset_to_prior(x, P, cap, prior)
    np.testing.assert_array_equal(reset, want_reset)
    if reset.any():
        np.testing.assert_array_equal(got_x, want_x)
        np.testing.assert_array_equal(got_P, want_P)
    else:
        assert got_x.size == 0 and want_x is x and want_P is P
    via_x, via_P, via_reset = _reset.reset(x, P, cap, prior)  # the conversions' call, core's convention
    np.testing.assert_array_equal(via_reset, want_reset)
    np.testing.assert_array_equal(via_x, want_x)
    np.testing.assert_array_equal(via_P, want_P)
    assert (via_x is x and via_P is P) == (not reset.any())


def test_conversion_at_zero_speed_resets_the_undefined_heading_to_its_prior():
    B, C = et.relative_model("B"), et.relative_model("C")
    g = state_conversion(B, C).gaussian(Gaussian(np.array([[20.0, 1.0, 0, 0, 0, 0]]), np.eye(6)[None]),
                                        np.array([[0, 0, 0, 0, 10.0, 0]]))
    assert np.all(np.isfinite(g.x)) and np.all(np.isfinite(g.P))
    assert g.P[0, 2, 2] == unmeasured_sigma("psi_rel") ** 2 and g.P[0, 3, 3] == unmeasured_sigma("psi_dot") ** 2
    assert np.allclose(g.P[0, 2, [0, 1, 3, 4, 5]], 0) and np.allclose(g.P[0, :2, :2], np.eye(2))
    # mixed with an estimate (the IMM's use), an undetermined component takes that estimate's value:
    # it adds variance, not a jump; the heading of a velocity known worse than ANGLE_STD_LIMIT too
    ref = np.array([[20.0, 1.0, 0.7, 0.1, 9.0, 0.3]])
    slow = np.array([[20.0, 1.0, 0.3, 0.2, 0.0, 0.0]])  # 0.36 m/s, known to 1 m/s
    y, Py = state_conversion(B, C).moments(slow, np.eye(6)[None], np.array([[0, 0, 0, 0, 10.0, 0]]), None,
                                           reference=ref)
    assert y[0, 2] == ref[0, 2] and Py[0, 2, 2] == unmeasured_sigma("psi_rel") ** 2
    # the speed is determined, |v|; known worse than it is large, its second-order shift (½ σ²/|v|,
    # 1.4 m/s here) exceeds its first-order spread, the series does not converge, and it stays
    # first order (it had come out at 1.75 m/s, and at 10 m/s for 0.05 m/s known to 1: review)
    y1, P1 = state_conversion(B, C, 1).moments(slow, np.eye(6)[None], np.array([[0, 0, 0, 0, 10.0, 0]]), None,
                                               reference=ref)
    assert np.isclose(y1[0, 4], np.hypot(0.3, 0.2))
    assert y[0, 4] == pytest.approx(y1[0, 4], rel=1e-12) and Py[0, 4, 4] == pytest.approx(P1[0, 4, 4], rel=1e-12)
    for sigma, speed in ((1.0, 0.05), (0.5, 0.02), (0.3, 0.1), (1.0, 1e-100)):  # sigma / |v| > 2: first order
        # (at 1e-100 the dropped terms are not finite: they had turned the speed into its prior, review)
        x = np.array([[20.0, 1.0, 0.8 * speed, 0.6 * speed, 0.0, 0.0]])
        P = np.diag([0.5, 0.5, sigma, sigma, 0.2, 0.2])[None] ** 2
        xe = np.array([[0, 0, 0, 0, 10.0, 0]])
        second, first = (state_conversion(B, C, k).moments(x, P, xe, None) for k in (2, 1))
        assert second[0][0, 4] == pytest.approx(first[0][0, 4], rel=1e-12) == speed
        assert second[1][0, 4, 4] == pytest.approx(first[1][0, 4, 4], rel=1e-12)
    x = np.array([[20.0, 1.0, 0.8, 0.6, 0.0, 0.0]])  # sigma / |v| = 0.3: second order, ½ σ²/|v| above |v|
    y2 = state_conversion(B, C).moments(x, np.diag([0.5, 0.5, 0.3, 0.3, 0.2, 0.2])[None] ** 2,
                                        np.array([[0, 0, 0, 0, 10.0, 0]]), None)[0]
    assert y2[0, 4] == pytest.approx(1.0 + 0.5 * 0.3**2 / 1.0, rel=1e-9)


def test_conversion_refuses_what_it_cannot_convert():
    custom = GlobalModel("blob", ("x", "y", "q"), ("n",), Layout("custom"), lambda x, nu: x * 0)
    kin = et.get_model("ctra").kinematics(et.get_model("ctra").symbols()[0])
    with pytest.raises(ModelError, match="blob"):
        state_from_kinematics(custom, kin)
    with pytest.raises(InputError, match="source"):
        state_conversion("B", et.relative_model("C"))
    with pytest.raises(InputError, match="x_ego"):
        state_conversion(et.relative_model("B"), et.relative_model("C")).convert(np.zeros((2, 6)), np.zeros((3, 6)))


# -- consistency on a manoeuvring target -------------------------------------------------------------

QUIET, AGILE = (0.05, 1.0), (2.0, 40.0)  # target (psi_ddot, a_dot) variances of the two regimes


def test_imm_is_consistent_on_a_switching_target():
    """A CTRA target that switches between calm driving and manoeuvres (a Markov chain with the
    IMM's own matrix), simulated with C's own discrete model and a CTRA ego whose estimate is
    the truth plus N(0, P_EGO). NEES: at each step M times the Monte Carlo average is chi-square
    with M n degrees of freedom for a consistent filter (tests/test_filters.py); the time
    average must lie in that 95 % interval."""
    rng = np.random.default_rng(21)
    m_runs, k = 100, 150
    markov = np.array([[0.97, 0.03], [0.05, 0.95]])
    C = et.relative_model("C")
    ego_tr = GlobalTransition("ctra")
    rel = np.column_stack([rng.uniform(15, 50, m_runs), rng.uniform(-8, 8, m_runs), rng.uniform(-0.3, 0.3, m_runs),
                           rng.uniform(-0.1, 0.1, m_runs), rng.uniform(12, 25, m_runs), rng.uniform(-1, 1, m_runs)])
    ego = np.column_stack([np.zeros(m_runs), np.zeros(m_runs), rng.uniform(-np.pi, np.pi, m_runs),
                           rng.uniform(-0.1, 0.1, m_runs), rng.uniform(12, 25, m_runs), rng.uniform(-1, 1, m_runs)])
    mode = rng.integers(0, 2, m_runs)
    rels, egos = [rel], [ego]
    for _ in range(k - 1):
        mode = np.array([rng.choice(2, p=markov[r]) for r in mode])
        var = np.where(mode[:, None] == 0, QUIET, AGILE)
        nu_t = rng.normal(size=(m_runs, 2)) * np.sqrt(var)
        nu_e = rng.multivariate_normal([0, 0], V_EGO, m_runs)
        rels.append(C.transition(rels[-1], egos[-1], DT, np.column_stack([nu_t, nu_e])))
        egos.append(ego_tr.transition(egos[-1], DT, nu_e))
    rels, egos = np.stack(rels), np.stack(egos)
    ego_est = egos + rng.normal(size=egos.shape) @ np.linalg.cholesky(P_EGO + 1e-15 * np.eye(6)).T
    sensor = sensors.relative_position(C, 0.3)
    z = rels[..., :2] + rng.normal(size=(k, m_runs, 2)) * 0.3
    imm = InteractingMultipleModel([c_filter(V_t=QUIET), c_filter(V_t=AGILE)], markov, [0.5, 0.5])
    P0 = np.diag([0.3, 0.3, 0.05, 0.05, 0.5, 0.5]) ** 2
    start = Gaussian(rels[0] + rng.normal(size=(m_runs, 6)) @ np.linalg.cholesky(P0).T,
                     np.broadcast_to(P0, (m_runs, 6, 6)).copy())
    h = imm.run(imm.initial_state(start), np.full(k, DT), z, sensor, x_ego=ego_est,
                P_ego=np.broadcast_to(P_EGO, (k, m_runs, 6, 6)))
    e = rels - h.x
    e[..., 2] = wrap_angle(e[..., 2])
    nees = np.einsum("kni,kni->kn", e, np.linalg.solve(h.P, e[..., None])[..., 0])
    lo, hi = chi2.ppf(0.025, m_runs * 6) / m_runs, chi2.ppf(0.975, m_runs * 6) / m_runs
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    # and the IMM beats both of its modes run alone on this target
    rmse = {}
    for label, f in (("quiet", c_filter(V_t=QUIET)), ("agile", c_filter(V_t=AGILE))):
        hf = run_filter(f, start, np.full(k, DT), z, sensor, x_ego=ego_est,
                        P_ego=np.broadcast_to(P_EGO, (k, m_runs, 6, 6)))
        rmse[label] = np.sqrt(np.mean(np.sum((hf.x[..., :2] - rels[..., :2]) ** 2, axis=-1)))
    rmse_imm = np.sqrt(np.mean(np.sum((h.x[..., :2] - rels[..., :2]) ** 2, axis=-1)))
    assert rmse_imm < min(rmse.values()), (rmse_imm, rmse)


# -- the interface ------------------------------------------------------------------------------------


def mixed_imm():
    B = et.relative_model("B")
    return InteractingMultipleModel([relative_ekf(B, np.diag([30.0, 30.0, *np.diag(V_EGO)])), c_filter()],
                                    [[0.95, 0.05], [0.05, 0.95]], output=1)


def test_b_and_c_modes_run_with_one_sensor_per_mode_and_track_subsets():
    rng = np.random.default_rng(6)
    k, n = 30, 5
    xe, pe = ego_track(k, n, rng)
    imm = mixed_imm()
    sens = imm.sensor(lambda m: sensors.relative_position(m, 0.3))
    assert isinstance(sens, ModeSensors) and sens.dim == 2
    z = np.cumsum(rng.normal(0, 0.3, size=(k, n, 2)), axis=0) + np.array([25.0, 1.0])
    start = [initialize_paper(m, z[0], sens.R) for m in imm.models]
    state = imm.initial_state(start, x_ego=xe[0], P_ego=pe[0])
    for j in range(1, k):
        state = imm.update(imm.predict(state, DT, xe[j - 1], pe[j - 1]), z[j], sens, xe[j], pe[j]).state
    assert isinstance(state, IMMState) and state.x.shape == (n, 6) and state.mode_probabilities.shape == (n, 2)
    assert np.allclose(state.mode_probabilities.sum(axis=1), 1.0)
    sub = state.take(np.array([3, 1]))
    assert np.array_equal(sub.x, state.x[[3, 1]]) and np.array_equal(sub.modes[0].P, state.modes[0].P[[3, 1]])
    back = IMMState.concatenate([state.take(np.arange(2)), state.take(np.arange(2, n))])
    for a, b in ((back.x, state.x), (back.mode_probabilities, state.mode_probabilities), (back.modes[1].x,
                                                                                          state.modes[1].x)):
        assert np.array_equal(a, b)
    mp = imm.predict_measurement(state, sens)
    assert mp.z.shape == (n, 2) and mp.S.shape == (n, 2, 2) and mp.H.shape == (n, 2, 6)
    # the mixture's S: the modes' S plus the spread of their predicted measurements
    zs = np.stack([g.x[:, :2] for g in state.modes], axis=1)
    Ss = np.stack([g.P[:, :2, :2] + sens.R for g in state.modes], axis=1)
    want_z, want_S = moment_match(state.mode_probabilities, zs, Ss)
    assert np.allclose(mp.z, want_z) and np.allclose(mp.S, want_S)
    # a plain Gaussian in the output space is taken as new tracks
    lifted = imm.predict(initialize_paper(imm.model, z[0], sens.R), DT, xe[0], pe[0])
    assert np.allclose(lifted.mode_probabilities, imm.initial_probabilities)


@pytest.mark.parametrize("kind", ["position", "radar"])
def test_predict_measurement_takes_the_ego_as_the_update_does(kind):
    """The mixture's predicted measurement (the tracker's gate), with a sensor that reads the ego
    (radar: its range rate) or not: the ego as a Gaussian, as the tracker hands it on, gives what
    the arrays give. It raised for the radar (found by review: a tracker of an IMM and a radar
    failed at its second scan)."""
    rng = np.random.default_rng(12)
    n = 4
    xe, pe = ego_track(1, n, rng)
    imm = mixed_imm()
    sens = imm.sensor(lambda m: sensors.radar(m) if kind == "radar" else sensors.relative_position(m, 0.3))
    z0 = np.column_stack([rng.uniform(15, 40, n), rng.uniform(-5, 5, n)])
    start = [initialize_paper(m, z0, 0.09 * np.eye(2)) for m in imm.models]
    state = imm.predict(imm.initial_state(start, x_ego=xe[0], P_ego=pe[0]), DT, xe[0], pe[0])
    want = imm.predict_measurement(state, sens, xe[0], pe[0])
    got = imm.predict_measurement(state, sens, Gaussian(xe[0], pe[0]).validated())
    for f in ("z", "S", "H"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f))


def test_the_mixture_step_runs_as_plain_python():
    """The compiled mixture step's Python function (what NUMBA_DISABLE_JIT=1 runs) gives the NumPy
    form's numbers without an error or a warning where NumPy's log and quotients give -inf and
    NaN: a mode of zero predicted probability, a track that only such a mode explains, a singular
    mixture S."""
    import warnings

    from egotrack.filters import _imm_update, imm

    c = np.array([[0.0, 1.0], [1.0, 0.0], [0.5, 0.5]])
    ll = np.array([[-1.0, -2.0], [np.nan, -3.0], [-1.0, -1.5]])  # track 1: only the mode of c = 0 updated
    mask = np.ones(3, dtype=bool)
    z = np.array([[1.0, 0.5], [0.2, -0.1], [0.3, 0.3]])
    innov = np.array([[[0.1, 0.2], [0.3, -0.1]], [[0.2, 0.1], [0.2, 0.1]], [[0.0, 0.1], [0.0, 0.1]]])
    S = np.stack([np.eye(2) * 0.5] * 2, axis=1).repeat(3, axis=0).reshape(3, 2, 2, 2).copy()
    S[2] = 0.0  # track 2: the mixture S is zero (the same prediction in both modes)
    status = np.zeros((3, 2), dtype=np.int8)
    args = (c, ll, mask, z, innov, S, status, np.array([False, True]), True)
    with np.errstate(divide="ignore", invalid="ignore"):
        want = imm._mixture_update(*args)
    outputs = (np.empty((3, 2)), np.empty(3), np.empty((3, 2)), np.empty((3, 2, 2)), np.empty(3),
               np.empty(3, dtype=bool), np.empty(3, dtype=np.int8))
    deferred = np.empty(3, dtype=bool)  # the systems its LU leaves to NumPy
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _imm_update._mixture_update(*args, *outputs, deferred) is True  # the Python function itself
    assert deferred.tolist() == [False, False, True]  # the singular mixture S, its NIS NaN there
    assert np.isnan(want[1][1]).all() and want[2][1] == -np.inf and np.isnan(want[5][2])  # the cases are reached
    for g, w in zip(outputs, want[1:], strict=True):
        assert np.allclose(g, w, rtol=1e-12, atol=0.0, equal_nan=True)


@pytest.mark.parametrize("compiled", [True, False])
def test_step_is_predict_then_update(compiled):
    """IMM.step, which forms no combined prediction and checks each ego once, gives the numbers of
    predict then update bit for bit: B and C modes (conversions that need the ego), radar with
    range rate (a sensor that reads the ego at the measurement, given apart or by default the
    prediction's), dropouts; a malformed ego at the measurement is named as such."""
    rng = np.random.default_rng(11)
    k, n = 12, 4
    xe, pe = ego_track(k + 1, n, rng)
    imm = mixed_imm()
    imm.compiled = compiled
    sens = imm.sensor(lambda m: sensors.radar(m, 0.3, 0.01, 0.2))
    truth = np.array([20.0, 2.0]) + np.cumsum(rng.normal(0, 0.3, size=(k, n, 2)), axis=0)
    z = np.concatenate([np.hypot(truth[..., :1], truth[..., 1:]), np.arctan2(truth[..., 1:], truth[..., :1]),
                        rng.normal(0, 0.5, size=(k, n, 1))], axis=2)
    start = [initialize_paper(m, truth[0], 0.1 * np.eye(2)) for m in imm.models]
    fused = split = imm.initial_state(start, x_ego=xe[0], P_ego=pe[0])
    for j in range(1, k):
        mask = rng.uniform(size=n) < 0.8
        at = j + 1 if j % 2 else j - 1  # the ego at the measurement: given apart, or (default) the prediction's
        apart = {"x_ego_z": xe[at], "P_ego_z": pe[at]} if j % 2 else {}
        a = imm.step(fused, DT, z[j], sens, xe[j - 1], pe[j - 1], mask=mask, **apart)
        b = imm.update(imm.predict(split, DT, xe[j - 1], pe[j - 1]), z[j], sens, xe[at], pe[at], mask=mask)
        for name in ("innovation", "S", "nis", "log_likelihood", "mask", "status"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=name != "mask"), name
        for g, h in ((a.state, b.state), *zip(a.state.modes, b.state.modes, strict=True)):
            assert np.array_equal(g.x, h.x) and np.array_equal(g.P, h.P)
        assert np.array_equal(a.state.mode_probabilities, b.state.mode_probabilities)
        fused, split = a.state, b.state
    assert not np.any(np.isnan(fused.x))
    with pytest.raises(InputError, match="x_ego_z"):
        imm.step(fused, DT, z[1], sens, xe[0], pe[0], x_ego_z=xe[1][:2], P_ego_z=pe[1][:2])


def test_bad_arguments_are_refused_by_name_and_change_nothing():
    ekf = c_filter()
    for markov, what in (([[0.9, 0.2], [0.1, 0.9]], "sum to 1"), ([[1.1, -0.1], [0.0, 1.0]], r"\[0, 1\]"),
                         ([[1.0]], r"\(2, 2\)"), ([[np.nan, 1], [0, 1]], "finite"),
                         ([["a", "b"], ["c", "d"]], "array of numbers"), ([[1.0], [0.0, 1.0]], "array of numbers"),
                         ("0.9 0.1", "expected numbers")):
        with pytest.raises(InputError, match=f"markov.*{what}"):
            InteractingMultipleModel([ekf, ekf], markov)
    with pytest.raises(InputError, match="initial_probabilities"):
        InteractingMultipleModel([ekf, ekf], np.eye(2), [0.7, 0.7])
    with pytest.raises(InputError, match="initial_probabilities: expected numbers"):
        InteractingMultipleModel([ekf, ekf], np.eye(2), "ab")
    with pytest.raises(InputError, match="output"):
        InteractingMultipleModel([ekf, ekf], np.eye(2), output=2)
    with pytest.raises(InputError, match="filters"):
        InteractingMultipleModel([ekf, "C"], np.eye(2))
    with pytest.raises(InputError, match="filters"):
        InteractingMultipleModel([], np.eye(0))
    imm = mixed_imm()
    B = et.relative_model("B")
    z0 = np.array([[20.0, 1.0]])
    state = imm.initial_state([initialize_paper(m, z0, np.eye(2)) for m in imm.models])
    xe = np.array([[0, 0, 0.1, 0, 15.0, 0]])
    before = state.x.copy()
    with pytest.raises(InputError, match="one sensor per mode"):
        imm.update(state, z0, sensors.relative_position(B, 0.3), xe, P_EGO)
    with pytest.raises(InputError, match="same noise"):
        ModeSensors((sensors.relative_position(B, 0.3), sensors.relative_position(et.relative_model("C"), 0.4)))
    with pytest.raises(InputError, match="IMMStates"):
        IMMState.concatenate([])
    bad = IMMState(state.x, state.P, modes=state.modes, mode_probabilities=np.array([[0.5, 0.6]]))
    with pytest.raises(InputError, match="mode_probabilities"):
        imm.predict(bad, DT, xe, P_EGO)
    two = imm.initial_state([initialize_paper(m, np.repeat(z0, 2, axis=0), np.eye(2)) for m in imm.models])
    uneven = IMMState(state.x, state.P, modes=(state.modes[0], two.modes[1]),
                      mode_probabilities=state.mode_probabilities)
    with pytest.raises(InputError, match=r"state.modes: one estimate of every track per mode, got \[1, 2\]"):
        imm.predict(uneven, DT, xe, P_EGO)  # (a bare ValueError of the moment matching before; review)
    # the IMM's own state, replaced or copied: a replaced one is validated, a copy frozen
    assert state.checked
    with pytest.raises(InputError, match="mode_probabilities"):
        imm.predict(dataclasses.replace(state, mode_probabilities=np.array([[0.5, 0.6]])), DT, xe, P_EGO)
    twin = copy.deepcopy(state)
    assert twin.checked and not twin.mode_probabilities.flags.writeable
    assert all(m.checked and not m.P.flags.writeable for m in twin.modes)
    np.testing.assert_array_equal(imm.predict(twin, DT, xe, P_EGO).x, imm.predict(state, DT, xe, P_EGO).x)
    with pytest.raises(InputError, match="dt"):
        imm.predict(state, -1.0, xe, P_EGO)
    with pytest.raises(InputError, match="P_ego_z: given without x_ego_z"):  # was dropped silently (review)
        imm.step(state, DT, z0, imm.sensor(lambda m: sensors.relative_position(m, 0.3)), xe, P_EGO,
                 P_ego_z=10 * P_EGO)
    assert np.array_equal(state.x, before)
    # A's conversion depends on the ego's motion: without x_ego there is nothing to convert with
    A = et.relative_model("A")
    imm_a = InteractingMultipleModel([relative_ekf(A, np.diag([30.0, 30.0, *np.diag(V_EGO)])), c_filter()],
                                     np.eye(2), output=1)
    with pytest.raises(InputError, match="x_ego"):
        imm_a.initial_state([initialize_paper(m, z0, np.eye(2)) for m in imm_a.models])


def test_merge_of_alternatives_is_the_mixture_per_mode():
    """JPDA's combination: one alternative per track gives the state back; with one mode the
    merge is the moment-matched mixture of the alternatives' Gaussians."""
    imm = mixed_imm()
    z0 = np.array([[20.0, 1.0], [30.0, -2.0]])
    xe = np.array([[0, 0, 0.1, 0, 15.0, 0]] * 2)
    sens = imm.sensor(lambda m: sensors.relative_position(m, 0.3))
    state = imm.predict(imm.initial_state([initialize_paper(m, z0, sens.R) for m in imm.models]), DT, xe, P_EGO)
    same = imm.merge(state, np.ones(2), np.ones(2, dtype=int))
    assert np.allclose(same.x, state.x) and np.allclose(same.mode_probabilities, state.mode_probabilities)
    one = InteractingMultipleModel([c_filter()], [[1.0]])
    prior = one.predict(one.initial_state(initialize_paper(one.model, z0, sens.R)), DT, xe, P_EGO)
    alternatives = [prior.take([0]), one.update(prior.take([0]), z0[:1] + 0.5, sens.sensors[1], xe[:1]).state,
                    one.update(prior.take([0]), z0[:1] - 0.4, sens.sensors[1], xe[:1]).state, prior.take([1])]
    w = np.array([0.2, 0.5, 0.3, 1.0])
    merged = one.merge(IMMState.concatenate(alternatives), w, np.array([3, 1]))
    xs = np.stack([a.x[0] for a in alternatives[:3]])[None]
    Ps = np.stack([a.P[0] for a in alternatives[:3]])[None]
    want_x, want_P = moment_match(w[None, :3], xs, Ps, angle_indices=(2,))
    assert np.allclose(merged.x[0], want_x[0], atol=1e-12) and np.allclose(merged.P[0], want_P[0], atol=1e-12)
    assert np.allclose(merged.x[1], prior.x[1])
    with pytest.raises(InputError, match="counts"):
        one.merge(IMMState.concatenate(alternatives), w, np.array([2, 1]))
    comps = IMMState.concatenate(alternatives)
    for bad, match in (([np.nan, 0.5, 0.5, 1.0], "finite weights >= 0, got nan for component 0"),
                       ([-0.2, 0.9, 0.3, 1.0], "finite weights >= 0, got -0.2"),
                       ([0.3, 0.3, 0.3, 1.0], "track 0's sum to 0.9"),
                       ([0.2, 0.5, 0.3, 1j], "expected real numbers"),
                       (["a", "b", "c", "d"], "weights: expected an array of numbers")):
        with pytest.raises(InputError, match=match):  # a fuzzing review: all had merged into NaN or a wrong mixture
            one.merge(comps, bad, np.array([3, 1]))
    with pytest.raises(InputError, match="counts: expected integers"):
        one.merge(comps, w, np.array([3.0, 1.0]))


@pytest.mark.parametrize("association", ["gnn", "jpda"])
def test_the_tracker_runs_an_imm_of_b_and_c(association):
    """The multi-target tracker (egotrack.tracking) with the IMM of modes in different state spaces
    (B and C), births through the IMM's initial_state, JPDA through its merge."""
    from egotrack.tracking import Initiator, Tracker, TrackerConfig

    imm = mixed_imm()
    sens = imm.sensor(lambda m: sensors.relative_position(m, 0.3))
    tracker = Tracker(imm, sens, Initiator(imm.model, sens.sensors[imm.output], to_state=imm.initial_state),
                      TrackerConfig(association=association, clutter_density=1e-4, new_target_density=1e-4))
    xe, pe = np.array([0.0, 0.0, 0.0, 0.0, 15.0, 0.0]), np.diag([0, 0, 0, 1e-4, 0.01, 0.01])
    rng = np.random.default_rng(1)
    for k in range(25):
        truth = np.array([[30.0 - 0.3 * k, 1.0], [45.0, -3.0 + 0.1 * k]])
        res = tracker.step(0.1 * k, truth + rng.normal(size=(2, 2)) * 0.3, xe, pe)
    assert res.ids.size == 2 and isinstance(tracker.state, IMMState)
    err = np.min(np.hypot(*(res.x[:, None, :2] - truth[None]).transpose(2, 0, 1)), axis=0)
    assert np.all(err < 1.0), err


@pytest.mark.parametrize("association", ["gnn", "jpda"])
def test_the_tracker_hands_the_ego_to_an_imm_whose_conversions_need_it(association):
    """An IMM of C (mixed) and A (pure relative) modes: their conversion depends on the ego state,
    so the births' ``initial_state`` and JPDA's ``merge`` need the scan's ego estimate; the
    tracker and the initiator pass it (both used to call them without, and the IMM refused)."""
    from egotrack.tracking import Initiator, Tracker, TrackerConfig

    a, c = et.relative_model("A"), et.relative_model("C")
    imm = InteractingMultipleModel([relative_ekf(c, np.diag([0.1, 2.5, *PAPER_CTRA_NOISE])),
                                    relative_ekf(a, 0.5 * np.eye(a.n_noise))], [[0.95, 0.05], [0.05, 0.95]])
    assert imm._needs_ego((i, imm.output) for i in range(imm.n_modes))
    sens = imm.sensor(lambda m: sensors.relative_position(m, 0.3))
    ego = {}
    start = Initiator(c, sens.sensors[0], to_state=imm.initial_state)
    tracker = Tracker(imm, sens, start, TrackerConfig(association=association, clutter_density=1e-4,
                                                      new_target_density=1e-4))
    rng = np.random.default_rng(0)
    for k in range(20):
        ego["x"], ego["P"] = np.array([0.0, 0.0, 0.02 * k, 0.1, 15.0, 0.2]), np.diag([0, 0, 0, 1e-4, 0.01, 0.01])
        truth = np.array([[30.0 - 0.2 * k, 1.0], [25.0, -5.0 + 0.3 * k]])
        z = truth + rng.normal(size=(2, 2)) * 0.3
        if k % 4 == 3:  # a second detection near the first target: a real JPDA merge
            z = np.concatenate([z, z[:1] + np.array([1.0, 0.5])])
        res = tracker.step(0.1 * k, z, ego["x"], ego["P"])
    assert res.ids.size == 2 and isinstance(tracker.state, IMMState) and np.all(np.isfinite(res.x))
    err = np.min(np.hypot(*(res.x[:, None, :2] - truth[None]).transpose(2, 0, 1)), axis=0)
    assert np.all(err < 1.5), err


# -- the configuration, the study and egotrack evaluate ---------------------------------------------


def test_imm_configuration_is_validated_by_field():
    from egotrack.experiments.config import ConfigError, IMMConfig, StudyConfig, default_config_text, parse_config

    assert "[imm]" in default_config_text() and StudyConfig().imm == IMMConfig()
    for bad, field in (({"markov": [[0.9, 0.2], [0.1, 0.9]]}, "imm.markov"),
                       ({"markov": [[0.9, 0.1]]}, "imm.markov"),
                       ({"initial_probabilities": [0.6, 0.6]}, "imm.initial_probabilities"),
                       ({"models": ["B", "D"]}, r"imm.models\[1\]"),
                       ({"noise_scales": [0.1, -1.0]}, r"imm.noise_scales\[1\]"),
                       ({"output": 2}, "imm.output"), ({"conversion_order": 3}, "imm.conversion_order"),
                       ({"colour": 1}, "unknown")):
        with pytest.raises(ConfigError, match=field):
            parse_config({"imm": bad})
    assert parse_config({"imm": {"conversion_order": 1}}).imm.conversion_order == 1
    same_space = parse_config({"imm": {"models": ["C", "C", "C"], "noise_scales": [0.1, 1, 10], "output": 0,
                                       "markov": [[0.9, 0.05, 0.05]] * 3, "initial_probabilities": [1, 0, 0]}})
    assert same_space.imm.models == ("C", "C", "C")


def test_the_study_adds_the_imm_and_changes_nothing_else():
    from dataclasses import replace

    from egotrack.experiments.config import load_config
    from egotrack.experiments.study import run_study

    cfg = replace(load_config(trajectories=3), duration_s=1.0, variants=("exact",))
    with_imm = run_study(cfg).summary()
    without = run_study(replace(cfg, imm=replace(cfg.imm, enabled=False))).summary()
    assert "imm" not in without
    imm = with_imm.pop("imm")
    without["config"]["imm"]["enabled"] = True
    assert with_imm == without
    assert {"rmse_m", "anees", "anees_95_interval", "mode_probability_mean", "smoother", "by_kind"} <= set(imm)
    assert np.isclose(sum(imm["mode_probability_mean"]), 1.0) and imm["modes"] == ["B x0.1", "C x1"]
    assert set(imm["by_kind"]) == {"followed", "oncoming", "crossing"}
    assert np.isfinite(imm["rmse_m"]) and imm["rmse_m"] < 3.0  # 1 m measurement noise, 1 s
    first = run_study(replace(cfg, imm=replace(cfg.imm, conversion_order=1))).summary()["imm"]
    assert first["anees"] != imm["anees"]  # the order reaches the study's IMM


def test_evaluate_runs_the_imm_on_a_recording():
    from egotrack.experiments.config import EvaluationConfig
    from egotrack.experiments.evaluation import evaluate_recording
    from egotrack.recordings import load
    from shared_data import NGSIM_DIR

    path = NGSIM_DIR / "USA_Peach-4_8_T-1.xml"
    if not path.is_file():
        pytest.skip(f"no recording at {path}")
    res = evaluate_recording(load(path), EvaluationConfig(global_baseline=False))
    s = res.summary()["imm"]
    assert np.isclose(sum(s["mode_probability_mean"]), 1.0)
    # against the labels: the smoother beats the filter, which beats the raw measurements
    assert s["smoother"]["rmse_m"] < s["rmse_m"] < res.summary()["baselines"]["measurement"]["rmse_m"]
    assert "imm smoother" in res.table()


@pytest.mark.parametrize("compiled", [True, False])
def test_imm_is_filterpys_imm_estimator_on_a_linear_task(compiled):
    """An independent implementation: FilterPy's IMMEstimator of two KalmanFilters with the jerk
    chain's F and Q (written out, wnj_matrices) against this IMM of two model-B modes with the ego
    at rest, step by step, combined means, covariances and mode probabilities. (With residuals of
    3 m against σ = 0.2 m FilterPy parts from it: its likelihoods underflow, e^-757, and are
    clamped to the smallest float for both modes, which then keep their predicted probabilities;
    this IMM works with log-likelihoods.)"""
    fp = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(11)
    n, k = 6, 12
    markov = np.array([[0.9, 0.1], [0.2, 0.8]])
    x0 = np.array([20.0, -2.0, 5.0, 1.0, 0.5, -0.5]) + rng.normal(size=(n, 6)) @ np.linalg.cholesky(P0_LIN).T
    z = x0[None, :, :2] + rng.normal(size=(k, n, 2)) * 1.0  # measurements that make the modes disagree
    B = et.relative_model("B")
    imm = InteractingMultipleModel([linear_mode(q) for q in Q_LEVELS], markov, [0.4, 0.6])
    imm.compiled = compiled
    sensor = sensors.relative_position(B, 0.2)
    xe = np.broadcast_to(EGO_AT_REST, (n, 6)).copy()
    pe = np.zeros((n, 6, 6))
    state = imm.initial_state(Gaussian(x0, np.broadcast_to(P0_LIN, (n, 6, 6)).copy()), x_ego=xe, P_ego=pe)
    peers = []
    for i in range(n):
        kfs = []
        for q in Q_LEVELS:
            f = fp.KalmanFilter(dim_x=6, dim_z=2)
            f.F, f.Q = wnj_matrices(q, DT_LIN)
            f.H, f.R = H_LIN, R_LIN
            f.x, f.P = x0[i][:, None].copy(), P0_LIN.copy()
            kfs.append(f)
        peers.append(fp.IMMEstimator(kfs, np.array([0.4, 0.6]), markov))
    for j in range(1, k):
        state = imm.step(state, DT_LIN, z[j], sensor, xe, pe).state
        for i, peer in enumerate(peers):
            peer.predict()
            peer.update(z[j, i][:, None])
        assert np.allclose(state.x, [p.x[:, 0] for p in peers], rtol=0, atol=1e-9), j
        assert np.allclose(state.P, [p.P for p in peers], rtol=0, atol=1e-9), j
        assert np.allclose(state.mode_probabilities, [p.mu for p in peers], rtol=0, atol=1e-12), j
    assert np.ptp(state.mode_probabilities[:, 0]) > 0.05  # the modes were told apart differently per track


def test_the_imm_smoothers_gain_of_a_row_does_not_depend_on_the_other_rows():
    """G = C P⁻¹ per row: an exactly singular P, and one singular but for rounding (a converted
    prediction's rank-deficient velocity: smallest eigenvalue 1e-17 of the largest), take the
    pseudo-inverse for their own rows only, a bounded gain with G P = C; a regular but poorly
    conditioned neighbour (1e-9) keeps its solve, the same bits as alone; a non-finite row gives
    NaN (the study's results must not depend on how its trajectories are split into tasks)."""
    from egotrack.filters.smoother import SINGULAR_RTOL
    from egotrack.filters.smoother import smoother_gain as _gain

    rng = np.random.default_rng(8)
    u = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    A = rng.normal(size=(5, 4, 4))
    P = A @ np.swapaxes(A, 1, 2)
    P[1] = np.diag([2.0, 1.0, 0.0, 0.0])  # exactly singular
    P[2] = u @ np.diag([900.0, 25.0, 1.0, 900.0 * 1e-9]) @ u.T  # regular, condition 1e9
    P[3] = u @ np.diag([900.0, 25.0, 1.0, 900.0 * 1e-17]) @ u.T  # singular but for rounding
    C = rng.normal(size=(5, 4, 4)) @ np.where(np.arange(5)[:, None, None] == 3,
                                              u @ np.diag([900.0, 25.0, 1.0, 0.0]) @ u.T, P)  # in the range of P
    C[3] += 1e-10 * np.abs(C[3]).max() * np.outer(rng.normal(size=4), u[:, 3])  # rounding out of the range
    P[4, 0, 0] = np.nan
    assert np.abs(np.linalg.solve(P[3], C[3].T)).max() > 1e4 * np.abs(C[3]).max()  # what a plain solve gives
    G = _gain(C, P)
    for r in (0, 2):
        np.testing.assert_array_equal(G[r], _gain(C[r:r + 1], P[r:r + 1])[0])
        np.testing.assert_array_equal(G[r], np.linalg.solve(P[r], C[r].T).T)
    for r in (1, 3):
        np.testing.assert_allclose(G[r], C[r] @ np.linalg.pinv(P[r], rtol=SINGULAR_RTOL, hermitian=True),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(G[r] @ P[r], C[r], atol=1e-9 * np.abs(C[r]).max())
    assert np.abs(G[3]).max() < 10 * np.abs(C[3]).max()
    assert np.all(np.isnan(G[4]))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 5), st.integers(1, 4), st.lists(st.integers(1, 4), min_size=0, max_size=2), st.integers(0, 99))
def test_components_are_np_stack_along_the_second_axis(n, k, rest, seed):
    from egotrack.filters.mixture import components

    rng = np.random.default_rng(seed)
    arrays = [rng.normal(size=(n, *rest)) for _ in range(k)] if rest else [rng.normal(size=(n, 3)) for _ in range(k)]
    np.testing.assert_array_equal(components(arrays), np.stack(arrays, axis=1))
    with pytest.raises(ValueError, match="one shape"):
        components([rng.normal(size=(n, 2, 3)), rng.normal(size=(n, 1, 3))])


class _KimStub:
    """What the IMM smoother's backward pass reads of an IMM: modes of any dimension, angles,
    heading symmetries and which pairs convert."""

    def __init__(self, markov, dims, angles, symmetries, identity):
        self.n_modes, self.markov = len(dims), markov
        mode = dataclasses.make_dataclass("Mode", ["n", "angle_indices"])
        self.models = [mode(d, a) for d, a in zip(dims, angles, strict=True)]
        self.symmetries, self._identity = symmetries, identity

    def conversion(self, i, j):
        return dataclasses.make_dataclass("Conv", ["identity"])(self._identity[i][j])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(3, 6), min_size=1, max_size=3), st.integers(1, 4), st.integers(2, 6),
       st.integers(0, 2**32 - 1), st.booleans(), st.booleans())
def test_compiled_kim_backward_pass_is_the_numpy_form(dims, n, k, seed, dead, nan):
    """smooth_imm's backward recursion compiled (the numba backend's IMM) against the NumPy
    reference, on random arrays: modes of different dimensions (padded in the compiled form),
    headings across ±π (at C's index 2 where the mode has one) and predictions on the other
    branch (the alignment of converted pairs), a mode nobody can reach (zero smoothed
    probability: its own pair), and non-finite entries (the same NaN where the NumPy form has one)."""
    from egotrack.filters import imm_smoother

    rng = np.random.default_rng(seed)
    m = len(dims)
    markov = rng.uniform(0.05, 1.0, size=(m, m))
    mu = rng.dirichlet(np.ones(m), size=(k, n))
    if dead and m > 1:
        markov[:, 0] = 0.0  # mode 0 unreachable, and absent from the start
        mu[:, :, 0] = 0.0
        mu /= mu.sum(axis=2, keepdims=True)
    markov /= markov.sum(axis=1, keepdims=True)
    angles = [(2,) if rng.uniform() < 0.7 else () for _ in dims]
    symmetries = []
    for d, a in zip(dims, angles, strict=True):
        sign = np.where(rng.uniform(size=d) < 0.3, -1.0, 1.0)
        sign[2] = 1.0
        symmetries.append((2, sign) if a and rng.uniform() < 0.7 else None)
    identity = [[i == j or (dims[i] == dims[j] and rng.uniform() < 0.3) for j in range(m)] for i in range(m)]
    stub = _KimStub(markov, dims, angles, symmetries, identity)

    def spd(*lead, d):
        L = rng.normal(size=(*lead, d, d))
        return L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(d)

    def states(*lead, d, a):
        x = rng.normal(size=(*lead, d)) * 3
        if a:
            x[..., 2] = rng.uniform(-np.pi, np.pi, size=lead)
        return x

    xs = [states(k, n, d=d, a=a) for d, a in zip(dims, angles, strict=True)]
    Ps = [spd(k, n, d=d) for d in dims]
    pred = {(i, j): (states(k - 1, n, d=dims[j], a=angles[j]), spd(k - 1, n, d=dims[j]),
                     rng.normal(size=(k - 1, n, dims[i], dims[j])) * 0.5) for i in range(m) for j in range(m)}
    if nan:  # a track of the filter's history, and a gain, that are not finite
        xs[-1][k - 1, n - 1, 0] = np.nan
        pred[0, m - 1][2][0, 0, 0, 0] = np.inf
        mu[k // 2, 0] = np.nan
    with np.errstate(invalid="ignore"):  # inf - inf in the NumPy form's differences
        want_x, want_P, want_mu = imm_smoother._backward(stub, mu, [a.copy() for a in xs], [a.copy() for a in Ps],
                                                         pred)
    got_x, got_P, got_mu = imm_smoother._backward_compiled(stub, mu, xs, Ps, pred)

    def close(got, want, angle_indices=()):
        assert got.shape == want.shape
        assert np.array_equal(np.isnan(got), np.isnan(want))
        ok = np.isfinite(want)
        assert np.array_equal(got[~ok & ~np.isnan(want)], want[~ok & ~np.isnan(want)])  # the same infinities
        d = got - want
        for a in angle_indices:
            d[..., a] = wrap_angle(d[..., a])
        scale = max(1.0, np.abs(want[ok]).max()) if ok.any() else 1.0
        assert np.all(np.abs(d[ok]) < 1e-11 * scale)

    close(got_mu, want_mu)
    for i in range(m):
        close(got_x[i], want_x[i], angles[i])
        close(got_P[i], want_P[i])
        assert np.array_equal(got_P[i], np.swapaxes(got_P[i], -1, -2), equal_nan=True)


def _with_c_run(first: str, q: float, k: int, n: int, seed: int, dropouts: bool = False):
    """An IMM of model *first* (jerk variance *q*) and C, run over k steps of n tracks measured by
    relative position (every fourth measurement dropped, about, with *dropouts*): (imm, history,
    x_ego, P_ego)."""
    rng = np.random.default_rng(seed)
    xe, pe = ego_track(k, n, rng)
    imm = InteractingMultipleModel([relative_ekf(et.relative_model(first), np.diag([q, q, *np.diag(V_EGO)])),
                                    c_filter()], [[0.95, 0.05], [0.05, 0.95]], output=1)
    sens = imm.sensor(lambda mm: sensors.relative_position(mm, 0.3))
    z = np.cumsum(rng.normal(0, 0.3, size=(k, n, 2)), axis=0) + np.array([25.0, 1.0])
    mask = None
    if dropouts:
        mask = rng.uniform(size=(k, n)) > 0.25
        mask[0] = True
        z[~mask] = np.nan
    start = [initialize_paper(mm, z[0], sens.R) for mm in imm.models]
    h = imm.run(imm.initial_state(start, x_ego=xe[0], P_ego=pe[0]), np.full(k, DT), z, sens, x_ego=xe, P_ego=pe,
                mask=mask)
    return imm, h, xe, pe


def test_imm_smoother_combines_each_step_with_its_own_ego():
    """The combined smoothed estimate, formed for all steps in one call, against the combination
    of the smoother's own mode estimates step by step with that step's ego, on an IMM of A and C
    (whose conversions depend on the ego), with dropouts."""
    imm, h, xe, pe = _with_c_run("A", 30.0, 25, 3, 12, dropouts=True)
    k = h.x.shape[0]
    assert imm.conversion(0, 1).needs_ego
    s = smooth_imm(imm, h, np.full(k, DT), x_ego=xe, P_ego=pe)
    for step in range(k - 1):
        x, P = imm.combine([Gaussian(s.mode_x[i][step], s.mode_cov[i][step]) for i in range(2)],
                           s.mode_probabilities[step], xe[step], pe[step])
        d = x - s.x[step]
        d[:, 2] = wrap_angle(d[:, 2])
        assert np.max(np.abs(d)) < 1e-12 * np.abs(x).max(), step
        assert np.max(np.abs(P - s.P[step])) < 1e-12 * np.abs(P).max(), step
    np.testing.assert_array_equal(s.x[-1], h.x[-1])


def test_the_imm_smoother_refuses_a_run_of_another_imm():
    """A run of an IMM of A and C handed with an IMM of B and C (the same widths, output C) had
    been smoothed into wrong numbers (review): the run carries its IMM's state spaces."""
    imm, h, xe, pe = _with_c_run("A", 30.0, 6, 2, 3)
    other = InteractingMultipleModel([relative_ekf(et.relative_model("B"), np.diag([30.0, 30.0, *np.diag(V_EGO)])),
                                      c_filter()], [[0.95, 0.05], [0.05, 0.95]], output=1)
    assert other.state_space == imm.state_space  # the combined estimate alike: the modes tell them apart
    with pytest.raises(InputError, match="history: a run of another IMM"):
        smooth_imm(other, h, np.full(6, DT), x_ego=xe, P_ego=pe)
    with pytest.raises(InputError, match="history: a run of another model's filter"):
        rts_smoother(imm.filters[0], h, np.full(6, DT), x_ego=xe, P_ego=pe)  # the combined estimate is C's
    smooth_imm(imm, copy.copy(h), np.full(6, DT), x_ego=xe, P_ego=pe)  # its own run (a copy shares the arrays)
    # its output mode's filter smooths the combined estimate, as before the runs carried spaces (review)
    assert rts_smoother(imm.filters[imm.output], h, np.full(6, DT), x_ego=xe, P_ego=pe).x.shape == h.x.shape


def test_an_initiator_takes_the_imms_mode_sensors():
    """The docs pass one ModeSensors to the tracker and its initiator; the initiator's new sensor
    check had refused it (review)."""
    from egotrack.tracking import Initiator, Tracker

    imm = mixed_imm()
    sens = imm.sensor(lambda m: sensors.relative_position(m, 0.3))
    tracker = Tracker(imm, sens, Initiator(imm.model, sens, to_state=imm.initial_state))
    xe, pe = np.array([0.0, 0.0, 0.0, 0.0, 15.0, 0.0]), np.diag([0, 0, 0, 1e-4, 0.01, 0.01])
    for k in range(6):
        res = tracker.step(0.1 * k, np.array([[30.0 - 0.3 * k, 1.0]]), xe, pe)
    assert res.ids.size == 1


def test_imm_smoother_compiled_and_numpy_forms_agree_on_b_and_c():
    """The whole smoother of an IMM of B and C (a state conversion each way, C's heading
    symmetry): its compiled backward pass and gains against the NumPy forms."""
    rng = np.random.default_rng(8)
    k, n = 40, 4
    xe, pe = ego_track(k, n, rng)
    imm = mixed_imm()
    sens = imm.sensor(lambda mm: sensors.relative_position(mm, 0.3))
    z = np.cumsum(rng.normal(0, 0.3, size=(k, n, 2)), axis=0) + np.array([25.0, 1.0])
    start = [initialize_paper(mm, z[0], sens.R) for mm in imm.models]
    h = imm.run(imm.initial_state(start, x_ego=xe[0], P_ego=pe[0]), np.full(k, DT), z, sens, x_ego=xe, P_ego=pe)
    fast, plain = copy.copy(imm), copy.copy(imm)  # the compiled passes run whatever the models' backend
    fast.compiled, plain.compiled = True, False
    got = smooth_imm(fast, h, np.full(k, DT), x_ego=xe, P_ego=pe)
    want = smooth_imm(plain, h, np.full(k, DT), x_ego=xe, P_ego=pe)
    np.testing.assert_allclose(got.mode_probabilities, want.mode_probabilities, rtol=1e-10, atol=1e-14)
    diff = got.x - want.x
    diff[..., 2] = wrap_angle(diff[..., 2])
    assert np.max(np.abs(diff)) < 1e-9 * np.abs(want.x).max()
    assert np.max(np.abs(got.P - want.P)) < 1e-9 * np.abs(want.P).max()
    # the warm-up compiles the pass for exactly the arrays smooth_imm hands over (one signature)
    from egotrack.filters import _kim_backward

    _kim_backward.prepare()
    assert len(_kim_backward.backward.signatures) == 1


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 7), st.integers(1, 3), st.integers(1, 3), st.integers(0, 2**32 - 1), st.booleans(),
       st.booleans(), st.booleans(), st.booleans())
def test_compiled_mixture_update_is_the_numpy_form(n, m_modes, m, seed, from_innovation, dead, lost, singular):
    """The IMM update's mixture step compiled (the numba backend's IMM) against the NumPy
    reference: masked tracks, modes that left a track at its prior (NaN log-likelihood), a mode of
    zero predicted probability, angle components across ±π, a non-finite innovation at a measured
    track (both ask for the modes' predictions instead), and a singular mixture S (NaN NIS for
    that track alone, in both)."""
    from egotrack.filters import _imm_update, imm

    rng = np.random.default_rng(seed)
    c = rng.dirichlet(np.ones(m_modes), size=n)
    if dead and m_modes > 1 and n:
        c[0, 0] = 0.0
        c[0] /= c[0].sum()
    # log-likelihoods hundreds apart too: exp of the terms about any but the largest overflows
    ll = rng.normal(-5.0, 3.0, size=(n, m_modes)) * rng.choice([1.0, 200.0], size=(n, 1))
    ll[rng.uniform(size=(n, m_modes)) < 0.25] = np.nan
    mask = rng.uniform(size=n) < 0.75
    angles = rng.uniform(size=m) < 0.5
    z = rng.normal(0.0, 3.0, size=(n, m))
    k = int(angles.sum())
    z[:, angles] = rng.choice([-1.0, 1.0], size=(n, k)) * rng.uniform(3.0, np.pi, size=(n, k))  # about ±π
    z[~mask] = np.nan
    pred = rng.normal(0.0, 1.0, size=(n, m_modes, m))
    if from_innovation:  # innovations, NaN where the track has no measurement (as the modes' updates give)
        pred[~mask] = np.nan
    else:  # predicted measurements: angles near ±π, on either side of the cut
        pred[:, :, angles] = rng.choice([-1.0, 1.0], size=(n, m_modes, k)) * 3.1
    L = rng.normal(size=(n, m_modes, m, m))
    S = L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(m)
    if singular and n:  # a track whose mixture S is zero: every mode's S zero, the same prediction
        S[-1] = 0.0
        pred[-1] = pred[-1, :1]
    if lost and n:  # (after the singular track, which may be this one: its NaN stays)
        mask[0] = True
        pred[0, -1, 0] = np.nan
    status = rng.integers(0, 3, size=(n, m_modes)).astype(np.int8)
    args = (c, ll, mask, z, pred, S, status, angles, from_innovation)
    with np.errstate(invalid="ignore"):
        want = imm._mixture_update(*args)
    got = _imm_update.mixture_update(*args)
    assert got[0] == want[0] == (not (lost and n and from_innovation))
    if not want[0]:
        return
    for name, g, w, angle in zip(("mu", "log_likelihood", "innovation", "S", "nis", "used", "status"), got[1:],
                                 want[1:], (None, None, angles, None, None, None, None), strict=True):
        assert g.shape == w.shape and g.dtype == w.dtype, name
        if g.dtype.kind != "f":
            assert np.array_equal(g, w), name
            continue
        assert np.array_equal(np.isnan(g), np.isnan(w)), name
        assert np.array_equal(g[np.isinf(w)], w[np.isinf(w)]), name
        ok = np.isfinite(w)
        with np.errstate(invalid="ignore"):  # inf - inf where both are the same infinity
            d = g - w
        if angle is not None:
            d[:, angle] = wrap_angle(d[:, angle])
        assert np.all(np.abs(d[ok]) <= 1e-12 * (1.0 + np.abs(w[ok]))), name
    assert np.array_equal(got[4], np.swapaxes(got[4], 1, 2), equal_nan=True)
    if singular and n and want[6][-1]:  # the singular track, measured: NaN NIS (the other tracks' as they are)
        assert np.isnan(got[5][-1])


def test_imm_smoother_checks_a_users_history_in_full():
    """An IMMHistory not made by a run is checked once (mode probabilities, every mode's means and
    covariances, the combined estimate), a fault named by its array, step and track; checked, it
    smooths as the run's own."""
    import dataclasses

    k = 6
    imm, h, xe, pe = _with_c_run("B", 2.0, k, 3, 13)
    want = smooth_imm(imm, h, np.full(k, DT), x_ego=xe, P_ego=pe)
    same = smooth_imm(imm, dataclasses.replace(h), np.full(k, DT), x_ego=xe, P_ego=pe)
    # (the check renormalises the mode probabilities: equal to rounding)
    np.testing.assert_allclose(same.x, want.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(same.P, want.P, rtol=1e-12, atol=1e-12)
    mu = h.mode_probabilities.copy()
    mu[2, 1] = [0.7, 0.7]
    cov = [c.copy() for c in h.mode_cov]
    cov[1][4, 2] = -cov[1][4, 2]  # negative definite
    xs = [a.copy() for a in h.mode_x]
    xs[0][k - 1, 0, 3] = np.inf
    for change, match in (({"mode_probabilities": mu}, r"history\.mode_probabilities: at step 2, track 1"),
                          ({"mode_probabilities": mu[..., :1]}, r"history\.mode_probabilities: expected \(K, N, 2\)"),
                          ({"mode_cov": tuple(cov)}, r"history\.mode_cov\[1\].*step 4, track 2"),
                          ({"mode_x": tuple(xs)}, rf"history\.mode_x\[0\].*step {k - 1}, track 0"),
                          ({"mode_x": h.mode_x[:1]}, "mode_x and mode_cov of 2 modes")):
        with pytest.raises(InputError, match=match):
            smooth_imm(imm, dataclasses.replace(h, **change), np.full(k, DT), x_ego=xe, P_ego=pe)
