"""Code generation: the vectorised NumPy functions and their per-element loop form (the optional
numba backend) compute the same numbers."""

import importlib.util

import numpy as np
import pytest
import sympy as sp

import egotrack as et
from egotrack.codegen.generate import compile_source, generate, loop_source

HAS_NUMBA = importlib.util.find_spec("numba") is not None


def test_loop_form_equals_vectorised_form_in_plain_python():
    """The rewrite into a loop is checked without numba: exec both and compare."""
    x, y = sp.symbols("x y", real=True)
    t = sp.Symbol("t", positive=True)
    outputs = [("F", sp.Matrix([x * sp.cos(t * y), sp.sqrt(x**2 + 1) + sp.atan2(y, x) + sp.pi * t])),
               ("J", sp.Matrix([[sp.sin(x), 0], [t, x * y]]))]
    src = generate("f", [("v", [x, y]), ("t", t)], outputs)
    vectorised = compile_source(src, "f")
    kernel_src, wrapper_src = loop_source(src, "f")
    ns: dict = {}
    exec(kernel_src, ns)
    wrapper_ns = {"numpy": np, "_kernel": ns["f_kernel"]}
    exec(wrapper_src, wrapper_ns)
    rng = np.random.default_rng(0)
    v, tt = rng.normal(size=(7, 2)), rng.uniform(0.1, 1, 7)
    for a, b in zip(vectorised(v, tt), wrapper_ns["f"](v, tt), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-15)


def test_unknown_backend_is_named():
    with pytest.raises(et.UnknownNameError, match="valid backends: numba, numpy"):
        et.relative_model("B", backend="cuda")


@pytest.mark.skipif(not HAS_NUMBA, reason="numba is not installed (it is an optional backend)")
@pytest.mark.parametrize("name", ["B", "C"])
def test_numba_backend_matches_numpy_backend(name):
    rng = np.random.default_rng(3)
    n = 50
    fast, ref = et.relative_model(name, backend="numba"), et.relative_model(name)
    xr = np.column_stack([rng.uniform(5, 60, n), rng.uniform(-10, 10, n), rng.uniform(-3, 3, n),
                          rng.uniform(-0.5, 0.5, n), rng.uniform(0, 30, n), rng.uniform(-3, 3, n)])
    xe = np.column_stack([np.zeros((n, 2)), rng.uniform(-3, 3, n), rng.uniform(-0.5, 0.5, n),
                          rng.uniform(5, 30, n), rng.uniform(-3, 3, n)])
    for a, b in zip(fast.linearize(xr, xe, 0.04), ref.linearize(xr, xe, 0.04), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    nu = rng.normal(size=(n, 4))
    np.testing.assert_allclose(fast.transition(xr, xe, 0.04, nu), ref.transition(xr, xe, 0.04, nu), rtol=1e-13,
                               atol=1e-13)


@pytest.mark.skipif(not HAS_NUMBA, reason="numba is not installed (it is an optional backend)")
def test_numba_filter_kernels_match_the_numpy_filter():
    """The numba backend also runs the EKF equations as kernels: same estimates, covariances, NIS,
    log-likelihoods and masks as the NumPy equations, over a radar run with dropouts."""
    from egotrack import sensors
    from egotrack.filters import initialize_paper, relative_ekf, run_filter

    rng = np.random.default_rng(8)
    k, n = 60, 7
    ref_model = et.relative_model("C")
    ref_radar = sensors.radar(ref_model, 0.5, 0.01, 0.3)
    ego = np.tile([0.0, 0.0, 0.3, 0.05, 15.0, 0.2], (k, n, 1))
    truth = [np.column_stack([rng.uniform(10, 40, n), rng.uniform(-5, 5, n), rng.uniform(-3, 3, n), np.zeros(n),
                              rng.uniform(5, 20, n), np.zeros(n)])]
    for _ in range(k - 1):
        truth.append(ref_model.transition(truth[-1], ego[0], 0.04))
    z = np.stack([ref_radar.h(t, ego[0]) for t in truth]) + rng.normal(size=(k, n, 3)) * [0.5, 0.01, 0.3]
    mask = rng.uniform(size=(k, n)) > 0.3
    p_ego = np.tile(np.diag([0, 0, 1e-4, 1e-4, 0.01, 0.04]), (k, n, 1, 1))
    results = []
    for backend in ("numpy", "numba"):
        m = et.relative_model("C", backend=backend)
        radar = sensors.radar(m, 0.5, 0.01, 0.3)
        ekf = relative_ekf(m, np.diag([1.0, 25.0, 1.0, 25.0]))
        assert ekf.backend == backend
        init = initialize_paper(m, truth[0][:, :2], np.eye(2) * 0.25)
        results.append(run_filter(ekf, init, np.full(k, 0.04), z, radar, x_ego=ego, P_ego=p_ego, mask=mask))
    ref, fast = results
    np.testing.assert_allclose(fast.x, ref.x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.P, ref.P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.nis, ref.nis, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fast.log_likelihood, ref.log_likelihood, rtol=1e-9, atol=1e-12)
    assert np.array_equal(np.isnan(fast.innovation), np.isnan(ref.innovation))
