"""Discrete transitions against the conjugation oracle (fine-step integration), Jacobians
against central differences, noise covariances, and input validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import egotrack as et
from oracle import relative_transition

COMBOS = {  # name -> (target, coordinates), all with the CTRA ego
    "A": ("wnj", "pure_relative"), "B": ("wnj", "mixed"), "C": ("ctra", "mixed_ctra"),
    "wna/pure_relative": ("wna", "pure_relative"), "ctrv/mixed_ctra": ("ctrv", "mixed_ctra"),
}


def model(name: str, variant: str = "exact") -> et.RelativeModel:
    if name in et.PAPER_MODELS:
        return et.relative_model(name, variant=variant)
    target, coordinates = COMBOS[name]
    return et.relative_model(target=target, coordinates=coordinates, variant=variant)


def draw_rel(rng, name: str) -> np.ndarray:
    target, _ = COMBOS[name]
    if target in ("ctra", "ctrv"):
        x = [rng.uniform(-60, 80), rng.uniform(-20, 20), rng.uniform(-np.pi, np.pi), rng.uniform(-0.8, 0.8),
             rng.uniform(0, 35), rng.uniform(-4, 4)]
        return np.array(x[:5] if target == "ctrv" else x)
    scale = np.array([60, 20, 15, 15, 4, 4])
    n = 4 if target == "wna" else 6
    return rng.uniform(-1, 1, n) * scale[:n]


def draw_ego(rng, quadrant: int) -> np.ndarray:
    psi = quadrant * np.pi / 2 + rng.uniform(0.05, np.pi / 2 - 0.05) - np.pi
    return np.array([rng.uniform(-2e4, 2e4), rng.uniform(-2e4, 2e4), psi, rng.uniform(-0.8, 0.8),
                     rng.uniform(0, 35), rng.uniform(-4, 4)])


def draw_noise(rng, name: str, scale: float) -> tuple[np.ndarray, np.ndarray]:
    target, _ = COMBOS[name]
    nu_t = rng.normal(size=2) * ([1.0, 5.0] if target in ("ctra", "ctrv") else [18.0, 18.0]) * scale
    nu_e = rng.normal(size=2) * [1.0, 5.0] * scale
    return nu_t, nu_e


def rel_error(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / (1.0 + np.max(np.abs(b))))


@pytest.mark.parametrize("name", list(COMBOS))
@pytest.mark.parametrize("quadrant", range(4))
def test_exact_transition_matches_integrated_global_dynamics(name, quadrant):
    """F_rel = m(F_t(m^-1), F_ego) by DOP853 at 1e-13, noise zero and noise large; ego poses far
    from the origin in every heading quadrant. The exact variant has no expansion, so it must
    agree to integrator accuracy at any noise level."""
    rng = np.random.default_rng(100 + quadrant)
    m = model(name)
    for noise_scale in (0.0, 1.0, 3.0):
        for _ in range(3):
            xr, e = draw_rel(rng, name), draw_ego(rng, quadrant)
            nu_t, nu_e = draw_noise(rng, name, noise_scale)
            dt = rng.choice([0.01, 0.04, 0.2, 1.0])
            want = relative_transition(*COMBOS[name], xr, e, nu_t, nu_e, dt)
            got = m.transition(xr[None], e[None], dt, np.concatenate([nu_t, nu_e])[None])[0]
            assert rel_error(got, want) < 1e-9, (name, noise_scale, dt, got - want)


@pytest.mark.parametrize("name", list(COMBOS))
def test_paper_variant_equals_exact_without_noise_and_to_second_order_with(name):
    """The variants share F at zero noise; with noise they differ at second order in the
    angular noise: the frame-heading offset nu_psi_ddot dt^2 / 2 and the expansion terms."""
    rng = np.random.default_rng(7)
    exact, paper = model(name), model(name, "paper")
    for _ in range(20):
        xr, e = draw_rel(rng, name)[None], draw_ego(rng, rng.integers(4))[None]
        dt = 0.04
        np.testing.assert_allclose(paper.transition(xr, e, dt), exact.transition(xr, e, dt), rtol=1e-12, atol=1e-9)
        nu_t, nu_e = draw_noise(rng, name, 1.0)
        nu = np.concatenate([nu_t, nu_e])[None]
        f_exact = exact.transition(xr, e, dt, nu)
        d = np.abs(paper.transition(xr, e, dt, nu) - f_exact)[0]
        # The paper's frame lags the ego's by nu_e dt^2 / 2 at the end of the step: the relative
        # position turns by that angle (times the range at the end); the rest is the first-order
        # expansion, O(nu^2 dt^4 |v|), far below 1e-6 m here.
        rng_m = np.hypot(*f_exact[0, :2])
        ang = abs(nu_e[0]) * dt**2 / 2
        assert np.all(d[:2] <= 1.01 * ang * rng_m + 1e-6 * (1 + rng_m))
        assert np.max(d) > 0 or nu_e[0] == 0


def central_jacobian(fun, x0: np.ndarray, rel_step: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(x0.shape[1]):
        h = rel_step * max(1.0, abs(x0[0, j]))
        xp, xm = x0.copy(), x0.copy()
        xp[0, j] += h
        xm[0, j] -= h
        cols.append((fun(xp) - fun(xm))[0] / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("name", list(COMBOS))
@pytest.mark.parametrize("variant", ["exact", "paper"])
@pytest.mark.parametrize("yaw_rate", [0.0, 1e-9, 1e-6, 1e-3, 0.4, -1.9])
def test_jacobians_match_central_differences(name, variant, yaw_rate):
    rng = np.random.default_rng(11)
    m = model(name, variant)
    xr = draw_rel(rng, name)[None]
    e = draw_ego(rng, 2)[None]
    e[0, 3] = yaw_rate
    if COMBOS[name][0] in ("ctra", "ctrv"):
        xr[0, 3] = yaw_rate * 0.5  # the target's own yaw rate near zero too
    dt = 0.04
    nu0 = np.zeros((1, m.n_noise))
    A, B, G = m.jacobians(xr, e, dt)
    num_a = central_jacobian(lambda x: m.transition(x, e, dt), xr)
    num_b = central_jacobian(lambda x: m.transition(xr, x, dt), e)
    num_g = central_jacobian(lambda x: m.transition(xr, e, dt, x), nu0)
    for got, want in ((A[0], num_a), (B[0], num_b), (G[0], num_g)):
        err = np.max(np.abs(got - want)) / (1.0 + np.max(np.abs(want)))
        assert err < 1e-6, err
    assert np.all(B[0][:, :2] == 0)  # translation invariance: the ego position never enters


@pytest.mark.parametrize("name", list(COMBOS))
@pytest.mark.parametrize("variant", ["exact", "paper"])
def test_noise_hessian_matches_second_central_differences(name, variant):
    """d^2 F_k / d nu_i d nu_j at nu = 0 (the second-order filter's term), from the noise
    Jacobian's derivatives, against second differences of the compiled transition."""
    rng = np.random.default_rng(12)
    m = model(name, variant)
    xr, e, dt = draw_rel(rng, name)[None], draw_ego(rng, 1)[None], 0.04
    q = m.n_noise
    H = m.kernels.noise_hessian(xr, e, np.array([dt]))[0].reshape(m.n, q, q)
    h = 0.1  # F is smooth in nu: with h = 0.1 the differences agree to <= 2e-5 relative (measured),
    # with h = 0.01 rounding reaches 2e-3 where the Hessian is tiny (paper B, C: 5e-9)

    def f(i, a, j, b):
        nu = np.zeros((1, q))
        nu[0, i] += a
        nu[0, j] += b
        return m.transition(xr, e, dt, nu)[0]

    want = np.zeros_like(H)
    for i in range(q):
        for j in range(q):
            want[:, i, j] = (f(i, h, j, h) - f(i, h, j, -h) - f(i, -h, j, h) + f(i, -h, j, -h)) / (4 * h * h)
    assert np.max(np.abs(want)) > 0
    err = np.max(np.abs(H - want)) / np.max(np.abs(want))  # relative to the Hessian's own size
    assert err < 1e-4, err
    np.testing.assert_array_equal(H, np.swapaxes(H, 1, 2))  # each pair computed once


def test_process_noise_of_A_is_heading_free_only_for_isotropic_jerk():
    """Claim after eq_pure_relative_highest_derivative (and for B likewise)."""
    rng = np.random.default_rng(3)
    xr = draw_rel(rng, "A")[None].repeat(8, 0)
    e = draw_ego(rng, 0)[None].repeat(8, 0)
    e[:, 2] = np.linspace(-np.pi, np.pi, 8)
    p_ego = np.diag([0.0, 0.0, 1e-3, 1e-4, 0.05, 0.1])
    for name in ("A", "B"):
        m = et.relative_model(name)
        _, q_iso = m.noise_covariances(xr, e, 0.04, p_ego, np.diag([325.0, 325.0, 1.0, 25.0]))
        _, q_aniso = m.noise_covariances(xr, e, 0.04, p_ego, np.diag([325.0, 30.0, 1.0, 25.0]))
        assert np.max(np.abs(q_iso - q_iso[0])) < 1e-12 * np.max(np.abs(q_iso))
        assert np.max(np.abs(q_aniso - q_aniso[0])) > 1e-3 * np.max(np.abs(q_aniso))


def test_input_noise_is_heading_free_and_ignores_ego_position_uncertainty():
    rng = np.random.default_rng(5)
    m = et.relative_model("C")
    xr = draw_rel(rng, "C")[None].repeat(4, 0)
    e = draw_ego(rng, 1)[None].repeat(4, 0)
    e[:, 2] = [0.0, 1.0, 2.5, -2.0]
    p1 = np.diag([0.0, 0.0, 0.0, 1e-4, 0.05, 0.1])
    p2 = p1 + np.diag([1e6, 1e6, 10.0, 0, 0, 0])  # hopeless global pose: must not matter
    q1, _ = m.noise_covariances(xr, e, 0.04, p1, np.eye(4))
    q2, _ = m.noise_covariances(xr, e, 0.04, p2, np.eye(4))
    np.testing.assert_allclose(q1, q2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(q1, q1[:1].repeat(4, 0), rtol=1e-9, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(list(COMBOS)), st.integers(1, 50))
def test_batch_equals_one_at_a_time(seed, name, n):
    rng = np.random.default_rng(seed)
    m = model(name)
    xr = np.stack([draw_rel(rng, name) for _ in range(n)])
    e = np.stack([draw_ego(rng, rng.integers(4)) for _ in range(n)])
    dt = rng.uniform(0.01, 0.1, n)
    F, A, B, G = m.linearize(xr, e, dt)
    for i in (0, n // 2, n - 1):
        Fi, Ai, Bi, Gi = m.linearize(xr[i:i + 1], e[i:i + 1], dt[i])
        for whole, one in ((F, Fi), (A, Ai), (B, Bi), (G, Gi)):
            np.testing.assert_array_equal(whole[i], one[0])


class TestBadInput:
    m = et.relative_model("B")
    xr = np.zeros((2, 6))
    e = np.array([[0, 0, 0.3, 0.1, 10, 0]] * 2, dtype=float)

    def test_wrong_shapes(self):
        with pytest.raises(et.InputError, match="x_rel"):
            self.m.transition(np.zeros((2, 5)), self.e, 0.04)
        with pytest.raises(et.InputError, match="x_ego"):
            self.m.transition(self.xr, self.e[:1], 0.04)
        with pytest.raises(et.InputError, match="x_rel"):
            self.m.transition(np.zeros(6), self.e[:1], 0.04)
        with pytest.raises(et.InputError, match="noise"):
            self.m.transition(self.xr, self.e, 0.04, np.zeros((2, 3)))
        with pytest.raises(et.InputError, match="dt"):
            self.m.transition(self.xr, self.e, [0.04, 0.04, 0.04])

    def test_non_finite(self):
        bad = self.xr.copy()
        bad[1, 3] = np.nan
        with pytest.raises(et.InputError, match=r"x_rel.*index \(1, 3\)"):
            self.m.transition(bad, self.e, 0.04)
        bad_e = self.e.copy()
        bad_e[0, 4] = np.inf
        with pytest.raises(et.InputError, match="x_ego"):
            self.m.jacobians(self.xr, bad_e, 0.04)

    @pytest.mark.parametrize("dt", [0.0, -0.04, np.nan, [0.04, -1.0]])
    def test_bad_steps(self, dt):
        with pytest.raises(et.InputError, match="dt"):
            self.m.transition(self.xr, self.e, dt)

    def test_bad_covariances(self):
        good_p, good_v = np.eye(6), np.eye(4)
        with pytest.raises(et.InputError, match="P_ego.*symmetric"):
            p = np.eye(6)
            p[0, 1] = 0.5
            self.m.noise_covariances(self.xr, self.e, 0.04, p, good_v)
        with pytest.raises(et.InputError, match="P_ego.*positive semi-definite"):
            self.m.noise_covariances(self.xr, self.e, 0.04, -np.eye(6), good_v)
        with pytest.raises(et.InputError, match="V.*shape"):
            self.m.noise_covariances(self.xr, self.e, 0.04, good_p, np.eye(3))
        with pytest.raises(et.InputError, match="V.*non-finite"):
            self.m.noise_covariances(self.xr, self.e, 0.04, good_p, np.full((4, 4), np.nan))

    def test_inputs_untouched(self):
        xr, e = self.xr.copy(), self.e.copy()
        self.m.linearize(xr, e, 0.04)
        np.testing.assert_array_equal(xr, self.xr)
        np.testing.assert_array_equal(e, self.e)


def test_unknown_names():
    with pytest.raises(et.UnknownNameError, match="valid paper models: A, B, C"):
        et.relative_model("D")
    with pytest.raises(et.UnknownNameError, match="valid variants: exact, paper"):
        et.relative_model("A", variant="approx")
    with pytest.raises(et.UnknownNameError, match="valid vehicle models"):
        et.relative_model(target="bicycle", coordinates="mixed")
    with pytest.raises(et.ModelError, match="cannot act on target model 'ctra'"):
        et.relative_model(target="ctra", coordinates="pure_relative")
