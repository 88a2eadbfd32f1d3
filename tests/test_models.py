"""Global models: CTRA/CTRV solutions against closed forms and integration, Lie series, registry."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import solve_ivp

import egotrack as et
from egotrack.symbolic.models import (
    CTRA,
    CTRV,
    WHITE_NOISE_JERK,
    closed_form_displacement,
    ctra_to_cartesian,
    lie_series_solution,
)
from oracle import f_ctra, f_ctrv


def _numeric_solution(model: et.GlobalModel):
    x, nu = model.symbols("_s")
    t = sp.Symbol("t", positive=True)
    return sp.lambdify([*x, *nu, t], model.solution(x, t, nu), "numpy")


@pytest.mark.parametrize("yaw_rate", [0.0, 1e-12, 1e-9, 1e-6, 1e-3, 0.3, -1.0, 2.0])
@pytest.mark.parametrize("dt", [0.04, 0.5, 1.0])
def test_ctra_quadrature_matches_closed_form_without_yaw_noise(yaw_rate, dt):
    sol = _numeric_solution(CTRA)
    x0 = {"psi": 0.7, "v": 17.0, "a": -2.5}
    got = np.asarray(sol(3.0, -4.0, x0["psi"], yaw_rate, x0["v"], x0["a"], 0.0, 0.0, dt), float).ravel()
    dx, dy = closed_form_displacement(x0["psi"], yaw_rate, x0["v"], x0["a"], dt)
    scale = x0["v"] * dt
    # The closed form itself carries ~eps/(0.05)^2 = 1e-13 relative cancellation error at the switch.
    assert abs(got[0] - 3.0 - dx) < 1e-12 * scale
    assert abs(got[1] + 4.0 - dy) < 1e-12 * scale


@pytest.mark.parametrize("model, field", [(CTRA, f_ctra), (CTRV, f_ctrv)])
def test_ctra_ctrv_solutions_match_integration_with_constant_noise(model, field):
    """The Fresnel-type case (psi_ddot noise != 0) against DOP853; |Omega t| up to ~4 rad."""
    sol = _numeric_solution(model)
    rng = np.random.default_rng(2)
    for _ in range(20):
        x0 = np.array([rng.uniform(-100, 100), rng.uniform(-100, 100), rng.uniform(-np.pi, np.pi),
                       rng.uniform(-2, 2), rng.uniform(0, 40), rng.uniform(-5, 5)])[:model.n_states]
        nu = rng.normal(size=2) * [1.0, 5.0]
        dt = rng.choice([0.04, 0.5, 1.0, 1.5])
        want = solve_ivp(lambda _, z, nu=nu: field(z, nu), (0, dt), x0,
                         method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
        got = np.asarray(sol(*x0, *nu, dt), float).ravel()
        assert np.max(np.abs(got - want)) < 1e-9 * (1 + np.max(np.abs(want)))


def test_lie_series_reproduces_the_polynomial_solution_of_white_noise_jerk():
    x, nu = WHITE_NOISE_JERK.symbols("_l")
    t = sp.Symbol("t", positive=True)
    lie = lie_series_solution(WHITE_NOISE_JERK, x, t, nu, order=6)
    assert (sp.expand(lie - WHITE_NOISE_JERK.solution(x, t, nu))).is_zero_matrix


def test_ctra_to_cartesian_is_the_ego_of_models_a_and_b():
    psi, w, v, a = sp.symbols("psi w v a", real=True)
    cart = ctra_to_cartesian(sp.Matrix([0, 0, psi, w, v, a]))
    # d/dt of the velocity (v cos psi, v sin psi) along CTRA (no noise) is the acceleration entry.
    vel = sp.Matrix([v * sp.cos(psi), v * sp.sin(psi)])
    dvel = vel.diff(psi) * w + vel.diff(v) * a
    assert sp.simplify(cart[4:, 0] - dvel).is_zero_matrix


def test_registry_and_errors():
    assert set(et.MODELS) == {"wnj", "wna", "ctra", "ctrv"}
    assert set(et.COORDINATE_MAPS) == {"pure_relative", "mixed", "mixed_ctra"}
    with pytest.raises(et.UnknownNameError, match="valid vehicle models: ctra, ctrv, wna, wnj"):
        et.get_model("cv")
    with pytest.raises(et.UnknownNameError, match="valid coordinate maps: mixed, mixed_ctra, pure_relative"):
        et.get_coordinate_map("polar")
    with pytest.raises(et.ModelError, match="neither states nor noises"):
        x, q = sp.symbols("x q")
        et.GlobalModel.from_expressions("bad", [x], [], [q * x])


def test_definitions_are_made_once_and_do_not_change_equality():
    """The cache-key texts are memoised per model and per (map, target): the same text, the same
    object on a second call, equal to a fresh computation; equality of models ignores the memo."""
    from dataclasses import replace

    from egotrack.symbolic.coordinates import get_coordinate_map

    first = CTRA.definition()
    assert CTRA.definition() is first and first == CTRA._definition()
    copy = replace(CTRA)
    assert copy == CTRA and "_definition_text" not in copy.__dict__ and copy.definition() == first
    mixed = get_coordinate_map("mixed_ctra")
    text = mixed.definition(CTRA)
    assert mixed.definition(CTRA) is text and text == mixed._definition(CTRA)
    assert mixed.definition(copy) is text  # keyed by the target's definition, not its identity


def test_one_ego_for_every_target_is_the_ego_tiled_and_ragged_input_is_named():
    """The model API takes the ego as (n_ego,) for every target, as the filters do: the same
    numbers as the ego tiled per target. A ragged x_ego is an InputError naming it (the one-ego
    shape test had let NumPy's ValueError through, for a moment; review of the day's change)."""
    import egotrack as et
    from egotrack.filters import initialize_paper, relative_ekf, run_filter

    m = et.relative_model("C")
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.uniform(10, 40, 5), rng.uniform(-5, 5, 5), rng.uniform(-1, 1, 5),
                         rng.normal(0, 0.1, 5), rng.uniform(5, 20, 5), rng.normal(0, 1, 5)])
    ego = np.array([3.0, -1.0, 0.2, 0.05, 14.0, 0.4])
    tiled = np.tile(ego, (5, 1))
    np.testing.assert_array_equal(m.transition(x, ego, 0.1), m.transition(x, tiled, 0.1))
    for a, b in zip(m.linearize(x, ego, 0.1), m.linearize(x, tiled, 0.1), strict=True):
        np.testing.assert_array_equal(a, b)
    P_ego, V = np.diag([0.1, 0.1, 1e-4, 1e-4, 0.01, 0.01]), np.diag([0.3, 4.0, 1.0, 25.0])
    for a, b in zip(m.noise_covariances(x, ego, 0.1, P_ego, V), m.noise_covariances(x, tiled, 0.1, P_ego, V),
                    strict=True):
        np.testing.assert_array_equal(a, b)
    g = m.to_global(x, ego)
    np.testing.assert_array_equal(g, m.to_global(x, tiled))
    np.testing.assert_allclose(m.to_relative(g, ego), x, atol=1e-12)
    with pytest.raises(et.InputError, match=r"x_ego: expected 5 rows"):
        m.transition(x, ego[None], 0.1)  # (1, n_ego) for 5 targets: rows missing, not one ego
    ekf = relative_ekf(m, V)
    sensor = et.sensors.relative_position(m, 0.3)
    start = initialize_paper(m, x[:, :2], 0.09 * np.eye(2))
    pair = initialize_paper(m, x[:2, :2], 0.09 * np.eye(2))
    ragged = [[0.0] * 6, [0.0] * 5]
    for call in (lambda: m.transition(x[:2], ragged, 0.1), lambda: ekf.predict(pair, 0.1, ragged, P_ego),
                 lambda: run_filter(ekf, start, np.full(3, 0.1), np.zeros((3, 5, 2)), sensor, x_ego=[ragged] * 3,
                                    P_ego=P_ego)):
        with pytest.raises(et.InputError, match="x_ego"):
            call()
