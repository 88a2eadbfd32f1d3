"""The compiled batched solve (egotrack._batched_solve) against NumPy's LAPACK solve."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from egotrack import _batched_solve


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 7), st.integers(1, 7),
       st.sampled_from([(0,), (1,), (5,), (3, 4)]), st.floats(-4, 4))
def test_compiled_solve_equals_lapack(seed, n, k, lead, grade):
    """Random systems with rows and columns scaled over up to 8 decades: the residual is at
    rounding level and the solution equals LAPACK's to rounding of the conditioning."""
    rng = np.random.default_rng(seed)
    scale = 10.0 ** (grade * np.linspace(-1, 1, n))
    A = (rng.normal(size=(*lead, n, n)) + 3 * np.eye(n)) * scale[:, None] * scale[None, :]
    B = rng.normal(size=(*lead, n, k))
    want = np.linalg.solve(A, B)
    got = _batched_solve.solve(A, B)
    assert got.shape == want.shape
    cond = np.linalg.cond(A.reshape(-1, n, n)).max(initial=1.0) if A.size else 1.0
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14 * cond * max(1.0, np.abs(want).max(initial=0)))
    if A.size:
        resid = np.abs(A @ got - B).max()
        assert resid <= 1e-13 * np.abs(A).max() * np.abs(got).max() * n


def _outcome(fn, A, B):
    try:
        return fn(A, B)
    except np.linalg.LinAlgError as exc:
        return str(exc)


def test_pivoting_and_non_finite_systems():
    """A zero leading entry needs the row exchange. With NaN or inf in A, NumPy's outcome (NaN,
    or LinAlgError, depending on where) is the pass's too, since such a pivot hands the batch to
    NumPy; a NaN in B only gives NaN in that system, as LAPACK's."""
    A = np.array([[[0.0, 1.0], [1.0, 0.0]], [[2.0, 1.0], [1.0, 3.0]]])
    B = np.array([[[1.0], [2.0]], [[1.0], [0.0]]])
    got = _batched_solve.solve(A, B)
    np.testing.assert_allclose(got[0], [[2.0], [1.0]])
    np.testing.assert_allclose(got[1], np.linalg.solve(A[1], B[1]), rtol=1e-15)
    for bad in (np.nan, np.inf):
        for pos in [(1, 0, 0), (1, 0, 1), (1, 1, 1)]:
            A_bad = A.copy()
            A_bad[pos] = bad
            want, got = _outcome(np.linalg.solve, A_bad, B), _outcome(_batched_solve.solve, A_bad, B)
            if isinstance(want, str):
                assert got == want
            else:
                np.testing.assert_array_equal(got, want)
    B_bad = B.copy()
    B_bad[1, 0, 0] = np.nan
    got, want = _batched_solve.solve(A, B_bad), np.linalg.solve(A, B_bad)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[0], want[0])


def test_singular_system_raises_as_numpy_and_inputs_are_untouched():
    A = np.stack([np.eye(3), np.array([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]])])
    B = np.ones((2, 3, 2))
    A0, B0 = A.copy(), B.copy()
    with pytest.raises(np.linalg.LinAlgError, match="Singular"):
        _batched_solve.solve(A, B)
    np.testing.assert_array_equal(A, A0)
    np.testing.assert_array_equal(B, B0)


def test_numpy_path_and_shapes_the_pass_does_not_take():
    """compiled=False is NumPy's call bit for bit; a broadcast A or a vector B goes to NumPy too."""
    rng = np.random.default_rng(3)
    A, B = rng.normal(size=(4, 3, 3)) + 3 * np.eye(3), rng.normal(size=(4, 3, 2))
    np.testing.assert_array_equal(_batched_solve.solve(A, B, compiled=False), np.linalg.solve(A, B))
    np.testing.assert_array_equal(_batched_solve.solve(A[0], B), np.linalg.solve(A[0], B))
    np.testing.assert_array_equal(_batched_solve.solve(A[0], B[0, :, 0]), np.linalg.solve(A[0], B[0, :, 0]))
    T = np.swapaxes(A, 1, 2)  # not C-contiguous: copied for the pass
    np.testing.assert_allclose(_batched_solve.solve(T, B), np.linalg.solve(T, B), rtol=1e-12, atol=1e-12)
