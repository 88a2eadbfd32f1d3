"""Code generation: the vectorised NumPy functions and their per-element loop form (the optional
numba backend) compute the same numbers."""

import importlib.util

import numpy as np
import pytest
import sympy as sp

import egotrack as et
from egotrack.codegen import compile_source, generate, loop_source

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
