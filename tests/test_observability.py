"""Observability (sec_numerical_observability_analysis, tab_estimation_errors): the paper's
|𝒢| = 960400 Δt¹² for models A and B, derived here symbolically for the plain 2-D white-noise-jerk
chain; model C's loss of observability when the target stands still, its unobservable subspace and
the range of |𝒢|; the time-varying form; the numerics of the module and its input checks."""

from __future__ import annotations

import itertools
from functools import cache

import numpy as np
import pytest
import scipy.linalg
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import egotrack as et
from egotrack.analysis import _singular_values
from egotrack.analysis import observability as ob
from egotrack.compiled.global_model import GlobalTransition
from egotrack.sensors import compile_sensor, relative_position

H_POS = np.hstack([np.eye(2), np.zeros((2, 4))])  # the paper's measurement: relative 2-D position
DT = sp.Symbol("dt", positive=True)


@cache
def model(name: str) -> et.RelativeModel:
    return et.relative_model(name)


@cache
def ego_transition() -> GlobalTransition:
    return GlobalTransition("ctra")


# -- symbolic references -------------------------------------------------------------------------


def gramian_determinant(A: sp.Matrix, H: sp.Matrix, blocks: int) -> sp.Expr:
    """|OᵀO| of the local observability matrix [H; H A; …; H A^(blocks-1)], symbolically."""
    O = sp.Matrix.vstack(*[H * A**j for j in range(blocks)])
    return sp.factor((O.T * O).det(method="berkowitz"))


@cache
def plain_chain_determinant() -> sp.Expr:
    """The plain 2-D white-noise-jerk model: state (x, y, ẋ, ẏ, ẍ, ÿ), F = exp(Δt N) with N the
    nilpotent chain position <- velocity <- acceleration per axis, H = [I2 0], 6 blocks."""
    chain = sp.Matrix(3, 3, lambda i, j: 1 if j == i + 1 else 0)
    F = (sp.kronecker_product(chain, sp.eye(2)) * DT).exp()
    return gramian_determinant(F, sp.Matrix.hstack(sp.eye(2), sp.zeros(2, 4)), 6)


@cache
def straight_ctra_determinant() -> tuple[sp.Expr, sp.Symbol, sp.Symbol]:
    """Model C's |𝒢| when neither vehicle turns (target and ego yaw rate 0), by hand.

    The ego axes do not turn, so the relative position advances by the target's displacement
    ∫₀^Δt (v + a s)(cos ψ(s), sin ψ(s)) ds, ψ(s) = ψ_rel + ψ̇ s, and the ego's own displacement
    (which does not depend on the target state). ψ_rel = 0 without loss of generality (a
    rotation of the plane; the numerical test varies ψ_rel). The Jacobian columns of the position
    rows are the derivatives of that integral at ψ̇ = 0; the other rows are the chains
    ψ_rel' = ψ_rel + ψ̇ Δt, v' = v + a Δt."""
    s, v, a, w = sp.symbols("s v a w", real=True)
    disp = sp.Matrix([(v + a * s) * sp.cos(w * s), (v + a * s) * sp.sin(w * s)])
    d_heading = sp.Matrix([-disp[1], disp[0]])
    A = sp.eye(6)
    A[2, 3] = A[4, 5] = DT
    for col, d in ((2, d_heading), (3, d_heading * s), (4, disp / (v + a * s)), (5, disp * s / (v + a * s))):
        A[0:2, col] = sp.integrate(sp.simplify(d.subs(w, 0)), (s, 0, DT))
    return gramian_determinant(A, sp.Matrix.hstack(sp.eye(2), sp.zeros(2, 4)), 6), v, a


def test_plain_white_noise_jerk_chain_has_the_papers_determinant():
    """sec_numerical_observability_analysis: 960400 (Δt)¹² 'is also the expression for the simple
    2d white noise jerk model'. Per axis the Gram determinant of [1, k Δt, (k Δt)²/2], k = 0…5, is
    980 Δt⁶, and 980² = 960400."""
    d = plain_chain_determinant()
    assert sp.expand(d - 960400 * DT**12) == 0
    one_axis = gramian_determinant(sp.Matrix([[1, DT, DT**2 / 2], [0, 1, DT], [0, 0, 1]]), sp.Matrix([[1, 0, 0]]), 6)
    assert sp.expand(one_axis - 980 * DT**6) == 0


# -- models A and B ------------------------------------------------------------------------------


def ego_grid(rng: np.random.Generator) -> np.ndarray:
    """Ego motions: yaw rates, speeds and accelerations including 0, random pose far from the origin."""
    rows = [[0, 0, 0, w, v, a] for w, v, a in itertools.product([0.0, 1e-9, 1e-3, 0.3, -0.8, 2.0],
                                                                 [0.0, 8.0, 35.0], [0.0, -4.0, 2.5])]
    ego = np.array(rows, dtype=float)
    ego[:, :3] = rng.uniform(-1, 1, (len(ego), 3)) * [2e4, 2e4, np.pi]
    return ego


def draw_wnj(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-1, 1, (n, 6)) * [80, 30, 40, 40, 8, 8]


def draw_ctra(rng: np.random.Generator, n: int, v=(0, 35)) -> np.ndarray:
    return np.column_stack([rng.uniform(-60, 80, n), rng.uniform(-20, 20, n), rng.uniform(-np.pi, np.pi, n),
                            rng.uniform(-0.8, 0.8, n), rng.uniform(*v, n), rng.uniform(-4, 4, n)])


def draw_ego(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-1e3, 1e3, n), rng.uniform(-1e3, 1e3, n), rng.uniform(-np.pi, np.pi, n),
                            rng.uniform(-0.8, 0.8, n), rng.uniform(0, 35, n), rng.uniform(-4, 4, n)])


@pytest.mark.parametrize("name", ["A", "B"])
@pytest.mark.parametrize("dt", [0.01, 0.04, 0.1])
def test_models_A_and_B_have_the_plain_chain_determinant_at_every_state(name, dt):
    """tab_estimation_errors: |𝒢| = 960400 Δt¹² (1.6e-11 at 40 ms) for A and B, W = I, H = [I2 0],
    6 blocks, local form — at 54 ego motions × random target states, to 1e-9 relative (measured:
    below 1e-13). H comes from the compiled relative-position sensor, whose Jacobian is [I2 0]."""
    rng = np.random.default_rng(int(dt * 1000))
    m = model(name)
    ego = ego_grid(rng)
    xr = draw_wnj(rng, len(ego))
    sensor = relative_position(m)
    np.testing.assert_array_equal(sensor.evaluate(xr)[1], np.broadcast_to(H_POS, (len(ego), 2, 6)))
    want = float(plain_chain_determinant().subs(DT, dt))
    report = ob.analyze(m, xr, ego, dt, sensor, blocks=6)
    np.testing.assert_allclose(report.determinant, want, rtol=1e-9)
    assert np.all(report.rank == 6)
    if dt == 0.04:
        assert f"{want:.1e}" == "1.6e-11"  # the table's value


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["A", "B"]), st.floats(0.002, 0.3))
def test_models_A_and_B_determinant_is_state_free(seed, name, dt):
    rng = np.random.default_rng(seed)
    xr, ego = draw_wnj(rng, 8), draw_ego(rng, 8)
    ego[:2, 3:] = 0.0  # an ego at rest, and one with zero yaw rate
    ego[2, 3] = 0.0
    report = ob.analyze(model(name), xr, ego, dt, H_POS)
    np.testing.assert_allclose(report.determinant, 960400 * dt**12, rtol=1e-9)


def _rot(theta: float) -> np.ndarray:
    return np.array([[np.cos(theta), np.sin(theta)], [-np.sin(theta), np.cos(theta)]])


@pytest.mark.parametrize("name", ["A", "B"])
def test_why_A_and_B_equal_the_plain_chain(name):
    """A_k depends only on the ego yaw rate ω and Δt: for B, A_k = R F with R = diag(r(ωΔt)) (r of
    eq_2d_rotation) and F the plain chain; for A, A_k = R K F K⁻¹ with K(ω) the unipotent non-inertial
    part of M (app_rotations: M = diag(r(ψ)) K(ω)). Hence H A_k^j = r(jωΔt) H F^j K⁻¹, i.e.
    O = diag(r(jωΔt)) O_plain K⁻¹ (K = I for B): an orthogonal factor on the left and a factor of
    determinant 1 on the right, so |OᵀO| = |O_plainᵀ O_plain| exactly, for every state."""
    rng = np.random.default_rng(4)
    I2, Z2, J = np.eye(2), np.zeros((2, 2)), np.array([[0.0, 1.0], [-1.0, 0.0]])
    ego = ego_grid(rng)
    xr = draw_wnj(rng, len(ego))
    dt = 0.04
    A = model(name).jacobians(xr, ego, dt)[0]
    F = np.kron(np.array([[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]]), I2)
    for i, w in enumerate(ego[:, 3]):
        R = np.kron(np.eye(3), _rot(w * dt))
        K = np.block([[I2, Z2, Z2], [w * J, I2, Z2], [-w * w * I2, 2 * w * J, I2]]) if name == "A" else np.eye(6)
        np.testing.assert_allclose(A[i], R @ K @ F @ np.linalg.inv(K), atol=1e-13)


# -- model C -------------------------------------------------------------------------------------


def test_model_C_determinant_without_turning_is_960400_dt12_times_mean_speed_to_the_fourth():
    """Derived by hand (straight_ctra_determinant): with neither vehicle turning, model C splits into
    the chain (x, v, a) — the plain jerk chain along the target's heading — and (y, ψ_rel, ψ̇), a chain
    scaled by the mean speed over the step v + aΔt/2; so |𝒢| = 960400 Δt¹² (v + aΔt/2)⁴. Checked
    against the compiled model C at random positions, headings, target accelerations and ego speeds."""
    d, v, a = straight_ctra_determinant()
    assert sp.expand(d - 960400 * DT**12 * (v + a * DT / 2) ** 4) == 0
    rng = np.random.default_rng(8)
    xr, ego = draw_ctra(rng, 40), draw_ego(rng, 40)
    xr[:, 3] = ego[:, 3] = 0.0
    for dt in (0.01, 0.04, 0.1):
        report = ob.analyze(model("C"), xr, ego, dt, H_POS)
        want = [float(d.subs({DT: dt, v: x[4], a: x[5]})) for x in xr]
        np.testing.assert_allclose(report.determinant, want, rtol=1e-9)


def test_model_C_rank_condition():
    """Analytically: A_k = [[Rr, C], [0, L]] with Rr a rotation, L the two chains (ψ_rel, ψ̇), (v, a)
    and C = Rr [c_ψ, c_ψ̇, c_v, c_a] the position rows' derivatives. A null vector (p, z) of O needs
    p = 0 and C L^i z = 0, i.e. C z = 0 and c_ψ z_ψ̇ + c_v z_a = 0: a 4×4 system of determinant
    det[c_ψ, c_v]². With c_ψ = ∫ v(s) n(ψ(s)) ds, c_v = ∫ u(ψ(s)) ds (u, n the unit vectors along
    and across the heading), det[c_ψ, c_v] = -∫∫ v(s) cos(ψ̇ (s - s')) ds ds'
    = -(v + aΔt/2) |∫₀^Δt e^{iψ̇s} ds|² = -(v + aΔt/2) (2 sin(ψ̇Δt/2) / ψ̇)².
    So the local form is unobservable exactly where v + aΔt/2 = 0 (and at ψ̇Δt ∈ 2πℤ∖{0}, i.e.
    |ψ̇| = 157 rad/s at 40 ms). Here: the compiled Jacobians obey that formula."""
    rng = np.random.default_rng(12)
    xr, ego = draw_ctra(rng, 200, v=(-1, 35)), draw_ego(rng, 200)
    xr[:5, 3] = 0.0
    for dt in (0.01, 0.04, 0.1):
        A = model("C").jacobians(xr, ego, dt)[0]
        det_p = A[:, 0, 2] * A[:, 1, 4] - A[:, 1, 2] * A[:, 0, 4]
        w = xr[:, 3]
        kernel = np.where(w == 0, dt**2, (2 * np.sin(w * dt / 2) / np.where(w == 0, 1.0, w)) ** 2)
        want = -(xr[:, 4] + xr[:, 5] * dt / 2) * kernel
        np.testing.assert_allclose(det_p, want, rtol=1e-9, atol=1e-15)


def test_model_C_is_unobservable_when_the_target_stands_still():
    """sec_numerical_observability_analysis: C 'can become unobservable … when speed and
    acceleration over ground become zero'. There |𝒢| vanishes, the rank is 4 and the unobservable
    subspace is exactly span{ψ_rel, ψ̇} (heading and yaw rate of a target that does not move), at any
    target yaw rate and any ego motion; the reported directions are null vectors of O."""
    rng = np.random.default_rng(13)
    n = 30
    xr, ego = draw_ctra(rng, n), draw_ego(rng, n)
    xr[:, 4:] = 0.0
    xr[:3, 3] = 0.0
    ego[:3, 3:] = 0.0
    generic = xr.copy()
    generic[:, 4], generic[:, 5] = rng.uniform(1, 35, n), rng.uniform(-4, 4, n)
    m, dt = model("C"), 0.04
    still = ob.analyze(m, xr, ego, dt, relative_position(m))
    moving = ob.analyze(m, generic, ego, dt, H_POS)
    assert np.all(still.rank == 4) and np.all(moving.rank == 6)
    assert np.all(still.determinant < 1e-30 * moving.determinant.min())
    assert moving.determinant.min() > 1e-9
    m_index = {s: i for i, s in enumerate(m.state_names)}
    for i in range(n):
        basis = still.unobservable_directions(i)
        np.testing.assert_allclose(basis, np.eye(6)[[m_index["psi_rel"], m_index["psi_dot"]]], atol=1e-9)
        O = still.matrix[i]
        for v in [*basis, *still.directions[i, 4:]]:
            assert abs(np.linalg.norm(v) - 1) < 1e-12
            assert np.linalg.norm(O @ v) < 1e-12 * np.linalg.norm(O)
        assert still.describe(i).endswith("unobservable: 1.00 psi_rel; 1.00 psi_dot")


def test_model_C_local_form_is_also_unobservable_at_zero_mean_speed_but_the_trajectory_is_not():
    """The local form freezes A_k; on v = -aΔt/2 (the target reverses at mid-step, e.g. braking
    at 2 m/s² through v = 4 cm/s at 40 ms) its rank is 5, with the null vector ψ_rel - λ v, λ = c_ψ/c_v
    (0 without target yaw rate). Along the actual trajectory v changes by aΔt per step, and the
    time-varying form is observable there: only standstill (v = a = 0) stays unobservable."""
    m, dt = model("C"), 0.04
    rng = np.random.default_rng(14)
    n = 12
    xr, ego = draw_ctra(rng, n), draw_ego(rng, n)
    xr[:, 5] = rng.choice([-3.0, -2.0, -1.0, 1.0, 2.0], n)
    xr[:, 4] = -xr[:, 5] * dt / 2
    xr[:4, 3] = 0.0
    local = ob.analyze(m, xr, ego, dt, H_POS)
    assert np.all(local.rank == 5)
    A = m.jacobians(xr, ego, dt)[0]
    ip, iv = m.index("psi_rel"), m.index("v")
    for i in range(n):
        c_psi, c_v = A[i, :2, ip], A[i, :2, iv]
        want = np.zeros(6)
        want[ip], want[iv] = 1.0, -(c_psi @ c_v) / (c_v @ c_v)
        want /= np.linalg.norm(want)
        (got,) = local.unobservable_directions(i)
        assert min(np.linalg.norm(got - want), np.linalg.norm(got + want)) < 1e-8
        assert np.linalg.norm(local.matrix[i] @ got) < 1e-12 * np.linalg.norm(local.matrix[i])
        if xr[i, 3] == 0:
            assert local.weakest_name(i) == "1.00 psi_rel"
    xs, es = trajectory(m, xr, ego, dt, 6)
    assert np.all(ob.analyze(m, xs, es, dt, H_POS, form="time_varying").rank == 6)


def trajectory(m, xr0, e0, dt, K, rng=None, sigma_target=(0.0, 0.0), sigma_ego=(0.0, 0.0)):
    """K states of a relative trajectory and its ego trajectory (noise redrawn every step)."""
    xs, es = [xr0], [e0]
    for _ in range(K - 1):
        n = len(xr0)
        nt = rng.normal(size=(n, 2)) * sigma_target if rng is not None else np.zeros((n, 2))
        ne = rng.normal(size=(n, 2)) * sigma_ego if rng is not None else np.zeros((n, 2))
        xs.append(m.transition(xs[-1], es[-1], dt, np.hstack([nt, ne])))
        es.append(ego_transition().transition(es[-1], dt, ne))
    return np.stack(xs), np.stack(es)


def test_model_C_scan_for_unobservable_states():
    """A grid over v (including reversing), a, ψ̇, ψ_rel, the ego yaw rate, at 40 ms. Local form: rank < 6
    exactly where v + aΔt/2 = 0 (rank 4 at v = a = 0, else 5). Time-varying form along the 6-step
    noise-free trajectories: rank < 6 only at v = a = 0."""
    m, dt = model("C"), 0.04
    grid = list(itertools.product([-1, -0.1, -0.04, -0.02, 0, 0.02, 0.04, 0.1, 1, 10],
                                  [-4, -2, -1, 0, 1, 2, 4], [-0.8, 0, 0.3, 2.0], [-2.5, 0.4, 3.0], [-0.5, 0, 0.3]))
    xr = np.array([[20, 3, p, w, v, a] for v, a, w, p, _ in grid], dtype=float)
    ego = np.array([[0, 0, 0.2, we, 15, 0.5] for *_, we in grid], dtype=float)
    mean_speed_zero = np.isclose(xr[:, 4] + xr[:, 5] * dt / 2, 0, atol=1e-15)
    standstill = (xr[:, 4] == 0) & (xr[:, 5] == 0)
    local = ob.analyze(m, xr, ego, dt, H_POS)
    np.testing.assert_array_equal(local.rank < 6, mean_speed_zero)
    np.testing.assert_array_equal(local.rank == 4, standstill)
    xs, es = trajectory(m, xr, ego, dt, 6)
    tv = ob.analyze(m, xs, es, dt, H_POS, form="time_varying")
    assert tv.batch == (1, len(grid))
    np.testing.assert_array_equal(tv.rank[0] < 6, standstill)
    np.testing.assert_array_equal(tv.rank[0][standstill], 4)


def test_model_C_determinant_range_over_plausible_states():
    """tab_estimation_errors gives 0 … 3.2·10⁻³ for C. Sampled uniformly: target x ∈ [-60, 80] m,
    y ∈ [-20, 20] m, ψ_rel ∈ [-π, π], ψ̇ ∈ [-0.8, 0.8] rad/s, v ∈ [0, 35] m/s, a ∈ [-4, 4] m/s²; ego
    pose anywhere, yaw rate ∈ [-0.8, 0.8] rad/s, speed ∈ [0, 35] m/s, acceleration ∈ [-4, 4] m/s²;
    Δt = 40 ms, W = I. |𝒢| = 960400 Δt¹² (v + aΔt/2)⁴ f with f ∈ [0.998, 1] from the turning, so the
    range is 0 … 2.44·10⁻⁵ (v = 35, a = 4). The paper's upper end would need v + aΔt/2 ≈ 119 m/s."""
    rng = np.random.default_rng(15)
    n, dt = 20000, 0.04
    xr, ego = draw_ctra(rng, n), draw_ego(rng, n)
    det = ob.analyze(model("C"), xr, ego, dt, H_POS).determinant
    f = det / (960400 * dt**12 * (xr[:, 4] + xr[:, 5] * dt / 2) ** 4)
    assert f.min() > 0.998 and f.max() <= 1 + 1e-9
    bound = 960400 * dt**12 * (35 + 4 * dt / 2) ** 4
    assert det.max() <= bound and det.max() > 0.8 * bound
    assert bound < 3e-5 < 3.2e-3
    assert det.min() < 1e-12 * det.max()


# -- time-varying form ---------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 5), st.integers(1, 3), st.integers(1, 4), st.integers(0, 3))
def test_time_varying_matrix_is_the_product_along_the_trajectory(seed, n, m, N, extra):
    rng = np.random.default_rng(seed)
    blocks = -(-n // m) + (seed % 2)
    K = blocks + extra
    A = rng.normal(size=(K, N, n, n))
    H = rng.normal(size=(K, N, m, n))
    O = ob.time_varying_observability_matrix(A, H, blocks)
    assert O.shape == (K - blocks + 1, N, blocks * m, n)
    for k in range(K - blocks + 1):
        for i in range(N):
            phi = np.eye(n)
            for j in range(blocks):
                np.testing.assert_allclose(O[k, i, j * m:(j + 1) * m], H[k + j, i] @ phi, rtol=1e-10, atol=1e-10)
                phi = A[k + j, i] @ phi
    # with constant A and H both forms agree
    const = ob.time_varying_observability_matrix(np.broadcast_to(A[:1], A.shape), H[0, :, :, :][None].repeat(K, 0),
                                                 blocks)
    np.testing.assert_allclose(const[0], ob.observability_matrix(A[0], H[0], blocks), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ob.time_varying_observability_matrix(A, H[0, 0], blocks),
                               ob.time_varying_observability_matrix(A, np.broadcast_to(H[0, 0], H.shape), blocks))


def _tv_and_local(name, rng, noisy, K=20, N=30):
    m, dt = model(name), 0.04
    xr0 = draw_wnj(rng, N) if name != "C" else draw_ctra(rng, N, v=(5, 35))
    e0 = draw_ego(rng, N)
    e0[:, :2] = 0.0
    sig_t = ((18.0, 18.0) if name != "C" else (1.0, 5.0)) if noisy else (0.0, 0.0)
    xs, es = trajectory(m, xr0, e0, dt, K, rng, sig_t, (1.0, 5.0) if noisy else (0.0, 0.0))
    tv = ob.analyze(m, xs, es, dt, H_POS, form="time_varying")
    local = ob.analyze(m, xs[:K - 5].reshape(-1, 6), es[:K - 5].reshape(-1, 6), dt, H_POS)
    return tv, local


def test_time_varying_form_of_B_equals_the_local_form_on_any_trajectory():
    """For B, H_{k+j} A_{k+j-1} ⋯ A_k = r(θ) H F^j with θ the accumulated ego rotation: 𝒢 is the same
    in both forms, even with ego yaw-acceleration noise (σ = 1 rad/s², redrawn every 40 ms step)."""
    tv, local = _tv_and_local("B", np.random.default_rng(21), noisy=True)
    np.testing.assert_allclose(tv.gramian.reshape(-1, 6, 6), local.gramian, rtol=1e-9, atol=1e-13)
    np.testing.assert_allclose(tv.determinant, 960400 * 0.04**12, rtol=1e-9)


def test_time_varying_form_of_A_departs_only_when_the_ego_yaw_rate_changes():
    """For A, A_k = R K(ω_k) F K(ω_k)⁻¹: with a constant ego yaw rate the factors K cancel in the
    products and both forms agree; with yaw-acceleration noise (σ = 1 rad/s² per 40 ms step) the
    K(ω_{k+1})⁻¹ K(ω_k) left between steps change 𝒢 slightly (measured: |𝒢| up to 1.2·10⁻⁴ relative,
    𝒢 itself by up to 2·10⁻⁴ in Frobenius norm)."""
    tv, local = _tv_and_local("A", np.random.default_rng(22), noisy=False)
    np.testing.assert_allclose(tv.gramian.reshape(-1, 6, 6), local.gramian, rtol=1e-9, atol=1e-13)
    tv, local = _tv_and_local("A", np.random.default_rng(23), noisy=True)
    ratio = tv.determinant.reshape(-1) / local.determinant
    diff = np.linalg.norm(tv.gramian.reshape(-1, 6, 6) - local.gramian, axis=(1, 2))
    rel = diff / np.linalg.norm(local.gramian, axis=(1, 2))
    assert np.all(np.abs(ratio - 1) < 1e-3) and np.max(np.abs(ratio - 1)) > 1e-7
    assert np.max(rel) < 2e-3 and np.median(rel) > 1e-7


def test_time_varying_form_of_C_departs_by_percents_for_moving_targets():
    """For C the Jacobians change along the trajectory, mostly through the speed (|𝒢| ∝ speed⁴):
    for targets starting at 5 … 35 m/s, a ∈ [-4, 4] m/s², the time-varying |𝒢| over 6 steps of 40 ms
    is a few percent off the local one at the same start (docs/observability.md: median 3 %)."""
    tv, local = _tv_and_local("C", np.random.default_rng(24), noisy=False)
    ratio = tv.determinant.reshape(-1) / local.determinant
    assert np.all((ratio > 0.5) & (ratio < 2)) and 1e-3 < np.median(np.abs(ratio - 1)) < 0.1


# -- Gramian, report, naming ---------------------------------------------------------------------


def test_gramian_with_measurement_covariance():
    rng = np.random.default_rng(31)
    A, H = rng.normal(size=(3, 4, 4)) * 0.5, rng.normal(size=(2, 4))
    O = ob.observability_matrix(A, H, 3)
    L = rng.normal(size=(2, 2))
    W = L @ L.T + 0.5 * np.eye(2)
    want = np.swapaxes(O, 1, 2) @ np.linalg.inv(scipy.linalg.block_diag(W, W, W)) @ O
    np.testing.assert_allclose(ob.gramian(O, W), want, rtol=1e-10)
    np.testing.assert_allclose(ob.gramian(O), np.swapaxes(O, 1, 2) @ O)
    np.testing.assert_allclose(ob.gramian(O, np.broadcast_to(W, (3, 2, 2))), want, rtol=1e-10)
    sigma = 0.5  # W = σ² I divides |𝒢| by σ^(2n)
    r1, r2 = ob.observability_report(O), ob.observability_report(O, sigma**2 * np.eye(2))
    np.testing.assert_allclose(r2.determinant, r1.determinant / sigma**8, rtol=1e-10)
    # the time-varying form's extra leading axis broadcasts
    tv = ob.time_varying_observability_matrix(rng.normal(size=(5, 3, 4, 4)), H, 3)
    np.testing.assert_allclose(ob.gramian(tv, W)[1], np.swapaxes(tv[1], 1, 2) @ np.linalg.inv(
        scipy.linalg.block_diag(W, W, W)) @ tv[1], rtol=1e-10)


def test_report_quantities():
    rng = np.random.default_rng(32)
    A, H = rng.normal(size=(5, 4, 4)) * 0.7, rng.normal(size=(5, 2, 4))
    W = np.diag([0.3, 2.0])
    r = ob.observability_report(ob.observability_matrix(A, H), W, ("p", "q", "v", "a"))
    G = ob.gramian(ob.observability_matrix(A, H), W)
    np.testing.assert_allclose(r.gramian, G)
    np.testing.assert_allclose(r.eigenvalues, np.linalg.eigvalsh(G), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(r.determinant, np.linalg.det(G), rtol=1e-8)
    np.testing.assert_allclose(r.condition, np.sqrt(np.linalg.cond(G)), rtol=1e-6)
    assert r.batch == (5,) and np.all(r.rank == 4) and np.all(r.observable)
    np.testing.assert_allclose(np.linalg.norm(r.weakest, axis=1), 1.0)
    for i in range(5):  # the weakest direction is the eigenvector of the smallest eigenvalue
        lam = r.eigenvalues[i, 0]
        np.testing.assert_allclose(G[i] @ r.weakest[i], lam * r.weakest[i], atol=1e-9 * r.eigenvalues[i, -1])
    assert r.describe(0).startswith("|G| = ") and "weakest direction" in r.describe(0)
    # singular values only: the same numbers, and no directions to ask for
    lean = ob.observability_report(ob.observability_matrix(A, H), W, ("p", "q", "v", "a"), directions=False)
    np.testing.assert_allclose(lean.singular_values, r.singular_values, rtol=1e-12)
    np.testing.assert_allclose(lean.determinant, r.determinant, rtol=1e-12)
    np.testing.assert_array_equal(lean.rank, r.rank)
    assert lean.directions is None
    with pytest.raises(et.InputError, match="directions=False"):
        lean.describe(0)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 7), st.integers(0, 5), st.integers(0, 3), st.floats(-6, 6),
       st.integers(-300, 300))
def test_compiled_singular_values_equal_lapack(seed, n, extra_rows, rank_drop, grade, exponent):
    """The compiled pass (Householder QR, then one-sided Jacobi) against LAPACK's SVD: tall
    matrices, rank-deficient ones, columns graded over up to 12 decades, at scales from 1e-300 to
    1e300; the rotations settle by themselves (no matrix left to LAPACK) and agree to 1e-13 of the
    largest singular value, in LAPACK's order."""
    rng = np.random.default_rng(seed)
    m, N = n + extra_rows, 9
    O = rng.normal(size=(N, m, n)) * 10.0 ** (grade * np.linspace(-1, 1, n))
    drop = min(rank_drop, n - 1)
    if drop:  # the last columns combinations of the others: rank n - drop
        O[:, :, n - drop:] = O[:, :, : n - drop] @ rng.normal(size=(n - drop, drop))
    O = O / np.abs(O).max() * 10.0 ** exponent
    ref = np.linalg.svd(O, compute_uv=False)
    got = np.empty((N, n))
    assert _singular_values.compiled_pass()(O, got).all()
    assert np.all(np.abs(got - ref) <= 1e-13 * ref[:, :1])  # per matrix, of its largest
    assert np.all(np.diff(got, axis=1) <= 0)
    np.testing.assert_array_equal(_singular_values.singular_values(O), got)


@pytest.mark.parametrize("exponent", [-150, -156, -160, -170, -300])
def test_compiled_singular_values_with_one_column_tiny_beside_the_others(exponent):
    """A column 1e-150 … 1e-300 of the largest entry: its Householder reflector is formed from the
    column scaled by a power of two (found by review: unscaled, its sum of squares went subnormal
    and the pass reported 7e-4 errors as converged); also columns of random scales over 600
    decades."""
    rng = np.random.default_rng(-exponent)
    O = rng.normal(size=(50, 12, 6))
    O[:, :, 0] *= 10.0 ** exponent
    mixed = rng.normal(size=(50, 12, 6)) * 10.0 ** rng.uniform(-300, 300, size=(50, 1, 6))
    for M in (O, mixed, np.array([[[10.0 ** exponent, 1.0], [10.0 ** exponent, -1.0]]])):
        got = np.empty(M.shape[::2])
        assert _singular_values.compiled_pass()(M, got).all()
        ref = np.linalg.svd(M, compute_uv=False)
        assert np.all(np.abs(got - ref) <= 1e-13 * ref[:, :1])  # per matrix, of its largest


def test_compiled_singular_values_of_column_graded_matrices_keep_the_small_ones():
    """Jacobi's relative accuracy: orthonormal columns scaled by 1 … 1e-12 have exactly those
    singular values, and the pass (its rotations settled, no LAPACK) gives each small one to
    1e-12 relative."""
    rng = np.random.default_rng(7)
    d = 10.0 ** -np.arange(0, 13, 2.0)  # 1 … 1e-12
    Q = np.linalg.qr(rng.normal(size=(9, 7)))[0]
    O = (Q * d)[None]
    got = np.empty((1, 7))
    assert _singular_values.compiled_pass()(O, got).all()
    np.testing.assert_allclose(got[0], d, rtol=1e-12)


def test_compiled_report_equals_the_lapack_report_on_model_C_and_falls_back_where_rotations_do_not_settle(
        monkeypatch):
    """The study's use: model C's lean report, its unobservable states (a target standing still)
    included, is the same with the compiled singular values; rows whose rotations do not converge
    go to LAPACK."""
    rng = np.random.default_rng(13)
    n = 40
    xr, ego = draw_ctra(rng, n), draw_ego(rng, n)
    xr[:10, 4:] = 0.0
    xr[:10, 3] = 0.0
    m = model("C")
    A = ob.local_linearization(m, xr, ego, 0.04, H_POS)[0]
    O = ob.observability_matrix(A, H_POS)
    calls = []
    monkeypatch.setattr(ob, "singular_values", lambda a: calls.append(a.shape) or _singular_values.singular_values(a))
    fast, slow = (ob.observability_report(O, None, m.state_names, directions=False, compiled=c) for c in (True, False))
    assert calls == [O.shape]  # the compiled pass ran for the compiled report only
    monkeypatch.undo()
    np.testing.assert_allclose(fast.singular_values, slow.singular_values, rtol=0,
                               atol=1e-13 * slow.singular_values[:, :1].max())
    np.testing.assert_array_equal(fast.rank, slow.rank)
    assert np.all(fast.rank[:10] == 4) and np.all(fast.rank[10:] == 6)
    np.testing.assert_allclose(fast.determinant[10:], slow.determinant[10:], rtol=1e-9)
    np.testing.assert_array_equal(ob.analyze(m, xr, ego, 0.04, H_POS, directions=False).singular_values,
                                  (fast if m.backend == "numba" else slow).singular_values)  # the model's backend

    def unsettled(O, out):  # every matrix reported as not converged: LAPACK answers for all
        out[:] = -1.0
        return np.zeros(len(O), dtype=bool)
    monkeypatch.setattr(_singular_values, "compiled_pass", lambda: unsettled)
    O = rng.normal(size=(4, 5, 3))
    np.testing.assert_array_equal(_singular_values.singular_values(O), np.linalg.svd(O, compute_uv=False))


def test_rank_tolerance_and_unobservable_basis():
    """An unobservable coordinate plane hidden by a rotation of the state: the canonical basis
    recovers its unit vectors; rtol moves the rank threshold."""
    rng = np.random.default_rng(33)
    Q = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    A = np.diag([0.9, 0.8, 1.1, 1.0])[None]
    H = np.array([[1.0, 1.0, 0.0, 0.0]])  # states 2 and 3 decoupled and unmeasured
    O = ob.observability_matrix(Q @ A @ Q.T, H @ Q.T, 4) @ Q  # the same system, in rotated coordinates
    r = ob.observability_report(O, state_names=("a", "b", "c", "d"))
    assert int(r.rank[0]) == 2 and not r.observable[0]
    np.testing.assert_allclose(r.unobservable_directions(0), np.eye(4)[2:], atol=1e-12)
    assert r.describe(0).endswith("unobservable: 1.00 c; 1.00 d")
    s = r.singular_values[0]
    loose = ob.observability_report(O, rtol=s[1] / s[0] * 1.01)
    assert int(loose.rank[0]) == 1
    assert int(ob.observability_report(O, rtol=0.0).rank[0]) >= 2
    assert r.tolerance[0] == pytest.approx(8 * np.finfo(float).eps * s[0])


def test_describe_direction():
    names = ("x", "y", "v", "a")
    assert ob.describe_direction([0, 0, 1, 1], names) == "0.71 v + 0.71 a"
    assert ob.describe_direction([0, 0, -1, -1], names) == "0.71 v + 0.71 a"
    assert ob.describe_direction([0.001, 0, -3, 1], names) == "0.95 v - 0.32 a"  # largest component positive
    assert ob.describe_direction([1, 0, 0, 0], names) == "1.00 x"
    assert ob.describe_direction([0.6, -0.8, 0, 0], names, digits=1) == "-0.6 x + 0.8 y"
    assert ob.describe_direction([0, 0, 0, 0], names) == "0"
    with pytest.raises(et.InputError, match="v: expected a vector of 4"):
        ob.describe_direction([1, 0], names)


def test_analyze_with_a_sensor_needing_the_ego_state_and_per_track_H():
    """A radar's Jacobian depends on the ego state (range rate in mixed coordinates); analyze passes it."""
    from egotrack.sensors import radar

    m = model("C")
    rng = np.random.default_rng(34)
    xr, ego = draw_ctra(rng, 6, v=(5, 30)), draw_ego(rng, 6)
    sensor = radar(m)
    r = ob.analyze(m, xr, ego, 0.04, sensor, W=sensor.R)
    H = sensor.evaluate(xr, ego)[1]
    r2 = ob.analyze(m, xr, ego, 0.04, H, W=sensor.R)
    np.testing.assert_allclose(r.determinant, r2.determinant)
    assert np.all(r.rank == 6) and r.matrix.shape == (6, 18, 6)


# -- bad input -----------------------------------------------------------------------------------


class TestBadInput:
    A = np.broadcast_to(np.eye(6), (2, 6, 6))
    xr = np.zeros((2, 6))
    e = np.array([[0, 0, 0.3, 0.1, 10, 0]] * 2, dtype=float)

    def test_matrix_shapes(self):
        with pytest.raises(et.InputError, match=r"A: expected a 3-D array"):
            ob.observability_matrix(np.eye(6), H_POS)
        with pytest.raises(et.InputError, match=r"A: expected shape \(N, n, n\)"):
            ob.observability_matrix(np.zeros((2, 6, 5)), H_POS)
        with pytest.raises(et.InputError, match=r"H: expected 6 columns"):
            ob.observability_matrix(self.A, np.zeros((2, 5)))
        with pytest.raises(et.InputError, match=r"H: expected shape \(m, 6\) or \(2, m, 6\)"):
            ob.observability_matrix(self.A, np.zeros((3, 2, 6)))
        with pytest.raises(et.InputError, match=r"H: expected a 2-D or 3-D"):
            ob.observability_matrix(self.A, np.zeros(6))
        with pytest.raises(et.InputError, match=r"A: non-finite entry nan at index \(1, 2, 3\)"):
            bad = self.A.copy()
            bad[1, 2, 3] = np.nan
            ob.observability_matrix(bad, H_POS)

    @pytest.mark.parametrize("blocks", [0, -1, 2, 2.0, 3.5, True, "6"])
    def test_blocks(self, blocks):
        with pytest.raises(et.InputError, match="blocks"):
            ob.observability_matrix(self.A, H_POS, blocks)

    def test_blocks_message_names_the_rank_condition(self):
        with pytest.raises(et.InputError, match=r"2 blocks of 2 measurement rows give 4 rows.*n = 6.*blocks >= 3"):
            ob.observability_matrix(self.A, H_POS, 2)
        assert ob.observability_matrix(self.A, H_POS, 3).shape == (2, 6, 6)

    def test_time_varying_shapes(self):
        seq = np.broadcast_to(np.eye(6), (4, 2, 6, 6))
        with pytest.raises(et.InputError, match=r"A_seq: 4 steps are fewer than blocks = 6"):
            ob.time_varying_observability_matrix(seq, H_POS)
        with pytest.raises(et.InputError, match=r"A_seq: expected a 4-D"):
            ob.time_varying_observability_matrix(self.A, H_POS, 3)
        with pytest.raises(et.InputError, match=r"A_seq: expected shape \(K, N, n, n\)"):
            ob.time_varying_observability_matrix(np.zeros((4, 2, 6, 5)), H_POS, 3)
        with pytest.raises(et.InputError, match=r"H_seq: expected shape \(m, 6\) or \(4, 2, m, 6\)"):
            ob.time_varying_observability_matrix(seq, np.zeros((3, 2, 2, 6)), 3)
        assert ob.time_varying_observability_matrix(seq, H_POS, 3).shape == (2, 2, 6, 6)

    def test_measurement_covariance(self):
        O = ob.observability_matrix(self.A, H_POS)
        with pytest.raises(et.InputError, match="W: the measurement covariance must be square"):
            ob.gramian(O, np.zeros((2, 3)))
        with pytest.raises(et.InputError, match="W: covariance of track 0 is not symmetric"):
            ob.gramian(O, np.array([[1.0, 0.5], [0.0, 1.0]]))
        with pytest.raises(et.InputError, match="W: covariance of track 0 is not positive definite"):
            ob.gramian(O, np.diag([1.0, -1.0]))
        with pytest.raises(et.InputError, match="W: covariance of track 0 is not positive definite"):
            ob.gramian(O, np.zeros((2, 2)))
        with pytest.raises(et.InputError, match="W: O has 12 rows, not a whole number of blocks of m = 5"):
            ob.gramian(O, np.eye(5))
        with pytest.raises(et.InputError, match=r"W: expected shape \(2, 2\) or \(2, 2, 2\)"):
            ob.gramian(O, np.broadcast_to(np.eye(2), (3, 2, 2)))
        with pytest.raises(et.InputError, match="W: covariance of track 0 has non-finite"):
            ob.gramian(O, np.full((2, 2), np.nan))
        with pytest.raises(et.InputError, match=r"O: expected shape \(N, rows, n\)"):
            ob.gramian(O[0])
        with pytest.raises(et.InputError, match=r"W: expected shape \(2, 2\).*for the 2 measurement rows"):
            ob.analyze(model("B"), self.xr, self.e, 0.04, H_POS, W=np.eye(3))  # 12 rows would divide by 3

    def test_report_arguments(self):
        O = ob.observability_matrix(self.A, H_POS)
        with pytest.raises(et.InputError, match="state_names: expected 6 names"):
            ob.observability_report(O, state_names=("a", "b"))
        with pytest.raises(et.InputError, match="rtol"):
            ob.observability_report(O, rtol=-1.0)
        r = ob.observability_report(O)
        with pytest.raises(et.InputError, match="index: expected 1 indices"):
            r.describe((0, 1))

    def test_analyze_arguments(self):
        m = model("B")
        with pytest.raises(et.InputError, match="x_rel"):
            ob.analyze(m, np.zeros((2, 5)), self.e, 0.04, H_POS)
        with pytest.raises(et.InputError, match="x_ego"):
            ob.analyze(m, self.xr, self.e[:1], 0.04, H_POS)
        with pytest.raises(et.InputError, match="dt"):
            ob.analyze(m, self.xr, self.e, -0.04, H_POS)
        with pytest.raises(et.InputError, match="form: expected 'local' or 'time_varying'"):
            ob.analyze(m, self.xr, self.e, 0.04, H_POS, form="global")
        with pytest.raises(et.InputError, match="model: expected a RelativeModel"):
            ob.analyze("B", self.xr, self.e, 0.04, H_POS)
        q = sp.Symbol("q", real=True)
        tiny = compile_sensor("tiny", ("q",), [q], [q], [], np.eye(1))
        with pytest.raises(et.InputError, match="H: sensor 'tiny' acts on 1 states, the model has 6"):
            ob.analyze(m, self.xr, self.e, 0.04, tiny)
        xs, es = self.xr[None].repeat(7, 0), self.e[None].repeat(7, 0)
        with pytest.raises(et.InputError, match=r"x_ego: expected shape \(7, 2, 6\)"):
            ob.analyze(m, xs, es[:, :1], 0.04, H_POS, form="time_varying")
        with pytest.raises(et.InputError, match=r"dt: expected a scalar, shape \(7,\) or \(7, 2\)"):
            ob.analyze(m, xs, es, np.full(3, 0.04), H_POS, form="time_varying")
        with pytest.raises(et.InputError, match="x_rel: expected a 3-D"):
            ob.analyze(m, self.xr, self.e, 0.04, H_POS, form="time_varying")
        assert ob.analyze(m, xs, es, np.full(7, 0.04), H_POS, form="time_varying").batch == (2, 2)

    def test_inputs_untouched(self):
        A, H = self.A.copy(), H_POS.copy()
        ob.observability_matrix(A, H)
        np.testing.assert_array_equal(A, self.A)
        np.testing.assert_array_equal(H, H_POS)
