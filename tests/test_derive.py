"""The symbolic derivation: against the paper's printed fields, and against numerical time
derivatives of m(xi_t(t), xi_ego(t)) along integrated global trajectories."""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

import egotrack as et
from egotrack.symbolic.derive import canonical, derived_fields, first_order
from egotrack.symbolic.paper import PRINTED_FIELDS
from oracle import MAPS, integrate

COMBOS = {"A": ("wnj", "pure_relative"), "B": ("wnj", "mixed"), "C": ("ctra", "mixed_ctra"),
          "wna/pure_relative": ("wna", "pure_relative"), "ctrv/mixed_ctra": ("ctrv", "mixed_ctra"),
          "wna/mixed": ("wna", "mixed")}


def dynamics(name: str) -> et.RelativeDynamics:
    if name in et.PAPER_MODELS:
        return et.derive(name)
    target, coordinates = COMBOS[name]
    return et.derive(target=target, coordinates=coordinates)


# -- against the printed equations --------------------------------------------------------

nu_ae, nu_pe, t = (*sp.symbols("nu_a_dot_ego nu_psi_ddot_ego", real=True), sp.Symbol("t", nonnegative=True))
jx, jy, psi0, w0 = sp.symbols("nu_jerk_x nu_jerk_y psi_ego psi_dot_ego", real=True)
_th = w0 * t + psi0
#: Verdicts recorded in docs/paper-discrepancies.md: derived (paper's frame, first order in the
#: ego's psi_ddot noise) minus printed.
RESIDUALS = {
    # A: the printed jerk-noise terms are the derived ones with nu_jerk_x and nu_jerk_y swapped
    # (a reflection, not a rotation).
    "A": sp.Matrix([0, 0, 0, 0,
                    (sp.cos(_th) * jx + sp.sin(_th) * jy) - (sp.sin(_th) * jx + sp.cos(_th) * jy),
                    (-sp.sin(_th) * jx + sp.cos(_th) * jy) - (sp.cos(_th) * jx - sp.sin(_th) * jy)]),
    # B and C: the product term -nu_a_dot_ego nu_psi_ddot_ego t^4 / 4 (first order in psi_ddot
    # noise) is dropped in the printed y component; A keeps its analogue.
    "B": sp.Matrix([0, -nu_ae * nu_pe * t**4 / 4, 0, 0, 0, 0]),
    "C": sp.Matrix([0, -nu_ae * nu_pe * t**4 / 4, 0, 0, 0, 0]),
}


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_printed_field_equals_derivation_in_the_papers_frame_up_to_recorded_residuals(name):
    dyn = et.derive(name)
    derived = dyn.field_along_ego("paper")
    printed = PRINTED_FIELDS[name]()
    diff = first_order(derived - printed, [nu_pe])
    for i in range(dyn.n if hasattr(dyn, "n") else len(dyn.state)):
        assert canonical(diff[i] - RESIDUALS[name][i]) == 0, (name, dyn.state_names[i], sp.simplify(diff[i]))


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_printed_field_is_not_the_ego_frame_field(name):
    """In the ego's own frame the yaw rate grows by nu_psi_ddot_ego t over the step: terms the
    paper's frame (constant psi_dot0) lacks. The derivation keeps them (docs/paper-discrepancies.md)."""
    dyn = et.derive(name)
    diff = first_order(dyn.field_along_ego("exact") - PRINTED_FIELDS[name]() - RESIDUALS[name], [nu_pe])
    assert any(canonical(d) != 0 for d in diff)
    assert all(canonical(d.xreplace({nu_pe: 0})) == 0 for d in diff)  # only psi_ddot-noise terms differ


def test_general_field_has_the_form_of_eq_cont_dynamics():
    """For the linear map of model B, d/dt xi_rel = R_dot R^-1 xi_rel + R (f_t - Pi f_ego): check
    by hand-built matrices."""
    dyn = et.derive("B")
    psi, w, v, _a = sp.symbols("psi_ego psi_dot_ego v_ego a_ego", real=True)
    c, s = sp.cos(psi), sp.sin(psi)
    r = sp.Matrix([[c, s], [-s, c]])
    big_r = sp.diag(r, r, r)
    big_r_dot = sp.diff(big_r, psi) * w
    xr = dyn.state
    xt = big_r.T * xr + sp.Matrix([sp.Symbol("x_ego", real=True), sp.Symbol("y_ego", real=True), 0, 0, 0, 0])
    f_t = sp.Matrix([*xt[2:], *dyn.target_noise])
    pi_f_ego = sp.Matrix([v * c, v * s, 0, 0, 0, 0])
    expected = big_r_dot * big_r.T * xr + big_r * (f_t - pi_f_ego)
    assert all(canonical(e) == 0 for e in dyn.field_general - expected)


# -- against numerical derivatives of the map along global trajectories ------------------

def _lambdified(dyn: et.RelativeDynamics, field: sp.Matrix, ego_symbols: bool = True):
    args = [*dyn.state, *dyn.ego_state, *dyn.noise, dyn.t]
    f = sp.lambdify(args, field, "numpy")
    return lambda xr, e, nu, tt: np.asarray(f(*xr, *e, *nu, tt), dtype=float).ravel()


_LAMBDA_CACHE: dict = {}


def fields(name: str):
    if name not in _LAMBDA_CACHE:
        dyn = dynamics(name)
        fs = derived_fields(dyn)
        _LAMBDA_CACHE[name] = {k: _lambdified(dyn, v) for k, v in fs.items()}
    return _LAMBDA_CACHE[name]


def _initial_target(rng_floats, target: str, e0: np.ndarray) -> np.ndarray:
    u = np.asarray(rng_floats)
    c, s = np.cos(e0[2]), np.sin(e0[2])
    p = e0[:2] + np.array([[c, -s], [s, c]]) @ np.array([60 * u[0], 20 * u[1]])
    if target in ("ctra", "ctrv"):
        x = [*p, np.pi * u[2], 0.6 * u[3], 20 + 15 * u[4], 3 * u[5]]
        return np.array(x[:5] if target == "ctrv" else x)
    rest = [25 * u[2], 25 * u[3], 3 * u[4], 3 * u[5]]
    return np.array([*p, *(rest if target == "wnj" else rest[:2])])


def _numeric_derivative(fun, t1: float, h: float) -> np.ndarray:
    """Fourth-order central difference (-f2 + 8 f1 - 8 f-1 + f-2) / 12 h."""
    return (-fun(t1 + 2 * h) + 8 * fun(t1 + h) - 8 * fun(t1 - h) + fun(t1 - 2 * h)) / (12 * h)


unit = st.floats(-1, 1)


@settings(max_examples=15, deadline=None)
@given(name=st.sampled_from(list(COMBOS)), u=st.lists(unit, min_size=14, max_size=14), t1=st.floats(0.05, 0.8))
def test_derived_fields_equal_numerical_derivative_of_the_map(name, u, t1):
    """Along a global trajectory (noise held constant, as in the discrete-time counterpart),
    xi_rel(t) = m(xi_t(t), xi_ego(t)) with the ego's actual heading and yaw rate; its numerical
    time derivative must equal the general field at the current states and the field with the
    ego trajectory inserted at (xi_rel(t1), xi_ego(0), t1).

    Tolerance: the 4th-order stencil with h = 1e-2 s has truncation error h^4/30 |xi^(5)|
    (< 1e-7 for these bounded motions) and amplifies the integrator's 1e-13 relative error of
    global coordinates of magnitude <= 1e4 m by 1/h: about 1e-7. We allow 1e-5 (1 + |f|)."""
    target, coordinates = COMBOS[name]
    e0 = np.array([5e3 * u[0], -5e3 * u[1], np.pi * u[2], 0.6 * u[3], 18 + 15 * u[4], 3 * u[5]])
    xt0 = _initial_target(u[6:12], target, e0)
    nu_t = np.array([u[12], u[13]]) * ([1.0, 5.0] if target in ("ctra", "ctrv") else [18.0, 18.0])
    nu_e = np.array([u[13], -u[12]]) * [1.0, 5.0]
    sol = integrate(target, xt0, e0, nu_t, nu_e, t1 + 0.1, dense=True)
    m, _ = MAPS[coordinates]
    n = len(xt0)

    def rel(tt: float) -> np.ndarray:
        z = sol(tt)
        return m(z[:n], z[n:])

    numeric = _numeric_derivative(rel, t1, 1e-2)
    z1 = sol(t1)
    nu = np.concatenate([nu_t, nu_e])
    f = fields(name)
    tol = 1e-5 * (1 + np.max(np.abs(numeric)))
    general = f["general"](rel(t1), z1[n:], nu, 0.0)
    along = f["exact"](rel(t1), e0, nu, t1)
    assert np.max(np.abs(general - numeric)) < tol, (general - numeric)
    assert np.max(np.abs(along - numeric)) < tol, (along - numeric)


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_paper_frame_field_is_the_derivative_in_axes_turning_at_the_initial_rate(name):
    """The 'paper' field is exact for coordinates in axes at psi0 + psi_dot0 t (relative heading
    still against the ego's own heading), checked numerically; the printed field misses that
    by the recorded residuals only, and both miss the ego-frame derivative by O(nu_psi_ddot t)."""
    rng = np.random.default_rng(17)
    target, coordinates = COMBOS[name]
    e0 = np.array([300.0, -800.0, 2.2, 0.35, 22.0, 1.5])
    xt0 = _initial_target(rng.uniform(-1, 1, 6), target, e0)
    nu_t = np.array([0.4, -2.0]) if target == "ctra" else np.array([12.0, -7.0])
    nu_e = np.array([1.5, -4.0])
    t1 = 0.5
    sol = integrate(target, xt0, e0, nu_t, nu_e, t1 + 0.1, dense=True)
    m, _ = MAPS[coordinates]
    n = len(xt0)

    def rel_paper_axes(tt: float) -> np.ndarray:
        z = sol(tt)
        return m(z[:n], z[n:], axes=(e0[2] + e0[3] * tt, e0[3]))

    numeric = _numeric_derivative(rel_paper_axes, t1, 1e-2)
    nu = np.concatenate([nu_t, nu_e])
    got = fields(name)["paper"](rel_paper_axes(t1), e0, nu, t1)
    assert np.max(np.abs(got - numeric)) < 1e-5 * (1 + np.max(np.abs(numeric)))

    # The ego-frame derivative differs from the paper-frame field by O(nu_psi_ddot t) terms.
    def rel_ego_axes(tt: float) -> np.ndarray:
        z = sol(tt)
        return m(z[:n], z[n:])

    ego_numeric = _numeric_derivative(rel_ego_axes, t1, 1e-2)
    ego_field = fields(name)["exact"](rel_ego_axes(t1), e0, nu, t1)
    paper_at_ego = fields(name)["paper"](rel_ego_axes(t1), e0, nu, t1)
    assert np.max(np.abs(ego_field - ego_numeric)) < 1e-5 * (1 + np.max(np.abs(ego_numeric)))
    assert np.max(np.abs(paper_at_ego - ego_numeric)) > 1e-2


# -- user-defined models and caching ------------------------------------------------------

def test_user_defined_target_model_goes_through_the_pipeline():
    """A user's own field: a 'drifting unicycle' whose speed decays towards a cruise speed."""
    x, y, psi, v = sp.symbols("x y psi v", real=True)
    n_psi, n_v = sp.symbols("w_psi w_v", real=True)
    tau, v_c = sp.Rational(5), sp.Integer(25)
    model = et.GlobalModel.from_expressions(
        "unicycle", [x, y, psi, v], [n_psi, n_v],
        [v * sp.cos(psi), v * sp.sin(psi), n_psi, (v_c - v) / tau + n_v],
        layout=et.Layout("heading"))
    dyn = et.derive(target=model, coordinates="mixed_ctra")
    assert dyn.state_names == ("x_rel", "y_rel", "psi_rel", "v")
    f = dyn.field_general
    assert canonical(f[2] - (sp.Symbol("nu_w_psi", real=True) - sp.Symbol("psi_dot_ego", real=True))) == 0
    m = et.RelativeModel(dyn)
    xr, e = np.array([[20.0, 3.0, 0.1, 20.0]]), np.array([[0.0, 0.0, 0.5, 0.1, 15.0, 0.0]])
    out = m.transition(xr, e, 0.04)
    assert out.shape == (1, 4) and np.all(np.isfinite(out))
    # The Lie series (order 6) of this non-polynomial model: speed follows v_c + (v0 - v_c) e^(-t/tau).
    np.testing.assert_allclose(out[0, 3], 25 - 5 * np.exp(-0.04 / 5), rtol=1e-12)


def test_translation_variant_model_is_refused():
    x, y, vx, vy = sp.symbols("x y vx vy", real=True)
    ax, ay = sp.symbols("ax ay", real=True)
    spring = et.GlobalModel.from_expressions("spring", [x, y, vx, vy], [ax, ay], [vx, vy, -x + ax, -y + ay],
                                             layout=et.Layout("cartesian", 2))
    with pytest.raises(et.ModelError, match="global position"):
        _ = et.derive(target=spring, coordinates="mixed").field_general


def test_derivation_is_cached_on_disk(tmp_path, monkeypatch):
    """A second derivation of the same model reads the fields from the cache folder: it derives
    nothing (the fields' properties fail if touched), and the fields are those derived."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    cold = derived_fields(et.derive("A"))
    assert list(tmp_path.glob("*-fields.json"))
    dyn = et.derive("A")

    def derives(*_args, **_kwargs):
        pytest.fail("the fields were derived again: the cache missed")

    monkeypatch.setattr(type(dyn), "field_general", property(derives))
    monkeypatch.setattr(type(dyn), "field_along_ego", derives)
    warm = derived_fields(dyn)
    assert all(canonical(a - b) == 0 for k in cold for a, b in zip(cold[k], warm[k], strict=True))
