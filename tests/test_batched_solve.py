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
    or LinAlgError, depending on where) is the pass's too, since such a pivot hands that system to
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


def test_regular_systems_are_solved_by_the_compiled_loop_itself():
    """The pass's own flags: SPD and diagonally dominant systems (the smoothers' and NEES' kind)
    never go back to NumPy, so the speed the bench measures is the loop's."""
    rng = np.random.default_rng(5)
    M = rng.normal(size=(200, 6, 6))
    A = np.concatenate([M @ np.swapaxes(M, 1, 2) + 0.1 * np.eye(6), M + 6 * np.eye(6)])
    B = rng.normal(size=(400, 6, 3))
    X = np.empty_like(B)
    assert _batched_solve.compiled_pass()(A, B, X).all()
    np.testing.assert_allclose(X, np.linalg.solve(A, B), rtol=1e-10, atol=1e-12)


def test_near_singular_systems_go_to_numpy_and_raise_where_it_raises():
    """Exactly rank-deficient systems with small rational entries, where LAPACK's rounding often
    reaches an exactly zero pivot and a plain loop's one of 1e-16 (found by review: the loop
    returned entries of 4.5e15 where NumPy raised, in 573 of 5000): such a pivot goes to NumPy,
    and the outcome is NumPy's, system by system."""
    rng = np.random.default_rng(0)
    B = np.ones((1, 3, 1))
    raised = 0
    for _ in range(500):
        A = rng.integers(-3, 4, size=(3, 3)).astype(float)
        c = rng.integers(1, 7, size=2).astype(float)
        A[-1] = A[0] / c[0] + A[1] * c[1] / 3.0
        want, got = _outcome(np.linalg.solve, A[None], B), _outcome(_batched_solve.solve, A[None], B)
        assert type(got) is type(want)
        if isinstance(want, str):
            raised += 1
        else:
            np.testing.assert_allclose(got, want, rtol=1e-9)
    assert raised > 100  # the case the test is about does occur


def test_a_system_handed_to_numpy_does_not_change_the_others():
    """Rows are independent: with a non-finite system in the batch (NumPy's answer for it: NaN)
    the other systems are the loop's, bit for bit the same as in a batch without it."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(5, 4, 4)) + 4 * np.eye(4)
    B = rng.normal(size=(5, 4, 2))
    alone = _batched_solve.solve(A, B)
    bad_A = np.concatenate([A, np.full((1, 4, 4), np.nan)])
    bad_B = np.concatenate([B, np.ones((1, 4, 2))])
    want_bad = _outcome(np.linalg.solve, bad_A[5:], bad_B[5:])
    got = _outcome(_batched_solve.solve, bad_A, bad_B)
    if isinstance(want_bad, str):
        assert got == want_bad
    else:
        np.testing.assert_array_equal(got[:5], alone)
        np.testing.assert_array_equal(got[5:], want_bad)


@pytest.mark.parametrize("shapes", [((0, 3, 3), (0, 3, 2)), ((4, 0, 0), (4, 0, 2)), ((4, 3, 3), (4, 3, 0))])
def test_empty_stacks_and_other_dtypes_are_numpys(shapes):
    A, B = np.ones(shapes[0]) + np.eye(shapes[0][-1]), np.ones(shapes[1])
    np.testing.assert_array_equal(_batched_solve.solve(A, B), np.linalg.solve(A, B))
    A32 = (np.eye(3) * 2 + 0.1)[None].astype(np.float32)
    got = _batched_solve.solve(A32, np.ones((1, 3, 1), np.float32))
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, np.linalg.solve(A32, np.ones((1, 3, 1), np.float32)))
