"""egotrack.validation.covariance: the compiled screen accepts exactly what the NumPy checks
accept (away from the tolerance's edge), and a fault is still named by the NumPy checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from egotrack import _covariance_screen, validation
from egotrack.errors import InputError

FAULTS = ("none", "indefinite", "asymmetric", "nan", "inf", "semidefinite")


def _stack(seed: int, n: int, dim: int, fault: str, where: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    scale = 10.0 ** rng.uniform(-6, 6)
    A = rng.normal(size=(n, dim, dim))
    P = (A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(dim)) * scale
    k = where % n
    if fault == "indefinite":
        P[k] -= (np.linalg.eigvalsh(P[k]).min() + 0.3 * np.abs(P[k]).max()) * np.eye(dim)
    elif fault == "asymmetric" and dim > 1:
        P[k, 0, dim - 1] += 1e-3 * np.abs(P[k]).max()
    elif fault in ("nan", "inf"):
        P[k, dim - 1, 0] = np.nan if fault == "nan" else np.inf
    elif fault == "semidefinite":  # rank 1: PSD but singular (accepted unless definite)
        v = rng.normal(size=dim) * np.sqrt(scale)
        P[k] = np.outer(v, v)
    return P


def _accepts(P, dim, definite) -> bool:
    try:
        validation.covariance("P", P, dim, P.shape[0], definite=definite)
        return True
    except InputError:
        return False


def _numpy_accepts(P, dim, definite, monkeypatch) -> bool:
    """The decision of the NumPy checks alone (the screen is off with the NumPy backend)."""
    with monkeypatch.context() as m:
        m.setenv("EGOTRACK_BACKEND", "numpy")
        return _accepts(P, dim, definite)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 12), dim=st.integers(1, 6), fault=st.sampled_from(FAULTS),
       where=st.integers(0, 100), definite=st.booleans())
def test_screen_agrees_with_the_numpy_checks(seed, n, dim, fault, where, definite):
    """The decision with the screen is the NumPy checks' decision; away from the edge the screen
    makes it alone, and an exactly singular matrix checked for definiteness is left to NumPy."""
    P = _stack(seed, n, dim, fault, where)
    with pytest.MonkeyPatch.context() as mp:
        numpy_decision = _numpy_accepts(P, dim, definite, mp)
    assert _accepts(P, dim, definite) == numpy_decision
    shift = -validation.DEFINITE_MARGIN if definite else 1e-9
    screen = _covariance_screen.covariances_pass(P, 1e-9, shift)
    if definite and fault == "semidefinite" and dim > 1:
        assert not screen  # on the edge: the NumPy checks decide
        return
    expected = fault in ("none", "semidefinite") or (fault == "asymmetric" and dim == 1)
    assert screen == expected == numpy_decision
    if not expected:
        with pytest.raises(InputError, match=r"P: covariance (of track )?\d+"):
            validation.covariance("P", P, dim, n, definite=definite)


def test_a_singular_matrix_is_not_positive_definite():
    """Rounding lets a Cholesky factorisation of [[a, a], [a, a]] end on a tiny positive pivot
    (LAPACK's gives 1.7e-7 for a = 238): `definite` asks for a margin, so both paths refuse it.
    (tests/test_fuzz.py found it.)"""
    R = np.full((1, 2, 2), 238.0)
    assert np.linalg.cholesky(R[0])[1, 1] > 0  # what the margin is for
    assert not _covariance_screen.covariances_pass(R, 1e-9, -validation.DEFINITE_MARGIN)
    for backend in ("numba", "numpy"):
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("EGOTRACK_BACKEND", backend)
            with pytest.raises(InputError, match="not positive definite"):
                validation.covariance("R", R, 2, 1, definite=True)
    assert validation.covariance("R", R + 1e-6 * np.eye(2), 2, 1, definite=True) is not None


@pytest.mark.parametrize("fault, message", [("indefinite", "covariance of track 3 is not positive semi-definite"),
                                            ("asymmetric", "covariance of track 3 is not symmetric"),
                                            ("nan", "covariance of track 3 has non-finite entries")])
def test_a_fault_the_screen_finds_is_named_by_the_numpy_checks(fault, message):
    P = _stack(7, 6, 4, fault, 3)
    before = P.copy()
    with pytest.raises(InputError, match=message):
        validation.covariance("P", P, 4, 6)
    np.testing.assert_array_equal(P, before)  # nothing changed


def test_the_numpy_backend_does_not_use_the_screen(monkeypatch):
    def refuse(*args):
        raise AssertionError("the compiled screen ran")

    monkeypatch.setattr(_covariance_screen, "covariances_pass", refuse)
    monkeypatch.setenv("EGOTRACK_BACKEND", "numpy")
    P = _stack(1, 5, 3, "none", 0)
    assert validation.covariance("P", P, 3, 5) is not None
    monkeypatch.delenv("EGOTRACK_BACKEND")
    with pytest.raises(AssertionError, match="screen ran"):
        validation.covariance("P", P, 3, 5)


def test_read_only_and_strided_stacks_are_screened():
    P = _stack(2, 8, 6, "none", 0)
    P.flags.writeable = False
    assert _covariance_screen.covariances_pass(P, 1e-9, 1e-9)
    assert validation.covariance("P", np.broadcast_to(P[0], (5, 6, 6)), 6, 5).shape == (5, 6, 6)
    assert validation.covariance("P", P[::2], 6, 4).shape == (4, 6, 6)


def test_a_broadcast_stack_is_checked_once_and_stays_a_view(monkeypatch):
    """One matrix broadcast to N tracks is checked as that one matrix (the screen sees one; its
    fault is named at track 0, the first bad one), and what passes is returned as the same
    broadcast view of it."""
    good = _stack(3, 1, 4, "none", 0)
    view = np.broadcast_to(good, (7, 4, 4))
    seen = []
    real = validation._screen_passes
    monkeypatch.setattr(validation, "_screen_passes", lambda arr, *a: seen.append(arr.shape[0]) or real(arr, *a))
    got = validation.covariance("P", view, 4, 7)
    assert seen == [1]
    assert got.strides[0] == 0 and np.shares_memory(got, good)
    np.testing.assert_array_equal(got, view)
    for fault, message in (("indefinite", "not positive semi-definite"), ("nan", "non-finite")):
        bad = np.broadcast_to(_stack(3, 1, 4, fault, 0), (7, 4, 4))
        with pytest.raises(InputError, match=f"P: covariance of track 0 .*{message}"):
            validation.covariance("P", bad, 4, 7)


@pytest.mark.parametrize("fault, message", [("asymmetric", "not symmetric"),
                                            ("indefinite", "not positive semi-definite"), ("nan", "non-finite")])
def test_the_first_bad_matrix_is_named_not_the_worst(fault, message):
    """Faults at tracks 1 and 3, the later one worse: track 1 is named (the asymmetry and the
    eigenvalue tests named the worst, found by review; the NaN case held before)."""
    P = _stack(5, 6, 3, "none", 0)
    for k, size in ((1, 1e-3), (3, 1e-1)):
        scale = np.abs(P[k]).max()
        if fault == "asymmetric":
            P[k, 0, 2] += size * scale
        elif fault == "indefinite":
            P[k] -= (np.linalg.eigvalsh(P[k]).min() + size * scale) * np.eye(3)
        else:
            P[k, 2, 0] = np.nan
    with pytest.raises(InputError, match=f"P: covariance of track 1 .*{message}"):
        validation.covariance("P", P, 3, 6)


@pytest.mark.parametrize("n", [2, 3, 64, 1000])
def test_the_first_bad_matrix_is_named_whatever_its_fault(n):
    """Faults of different kinds: the first matrix with any fault is named, with its own fault
    (each kind was searched in turn, so an indefinite track 0 was reported as track 1's asymmetry,
    found by review). Faults at random places among n, and the indefinite one found by bisection
    at either end."""
    rng = np.random.default_rng(n)
    kinds = {"indefinite": "not positive semi-definite", "asymmetric": "not symmetric", "nan": "non-finite"}
    for _ in range(6):
        P = _stack(int(rng.integers(1 << 30)), n, 3, "none", 0)
        where = np.sort(rng.choice(n, size=min(n, 3), replace=False))
        order = rng.permutation(list(kinds))
        for k, fault in zip(where, order, strict=False):
            P[k] = _stack(int(rng.integers(1 << 30)), 1, 3, fault, 0)[0]
        first = order[0]
        with pytest.raises(InputError, match=f"P: covariance of track {where[0]} .*{kinds[first]}"):
            validation.covariance("P", P, 3, n)
    for k in (0, n - 1):
        P = _stack(9, n, 3, "none", 0)
        P[k] = _stack(10, 1, 3, "indefinite", 0)[0]
        with pytest.raises(InputError, match=f"P: covariance of track {k} is not positive semi-definite"):
            validation.covariance("P", P, 3, n)


def test_complex_numbers_and_text_are_refused_not_cut_to_their_real_part():
    """A cast to float keeps a complex number's real part with only a ComplexWarning, and parses
    text: a fuzzing review found a filter step, a model's transition and an initialisation running
    on the real parts of complex inputs. Every conversion of the checks refuses them by name."""
    import warnings

    import egotrack as et
    from egotrack.filters import Gaussian, initialize_paper, relative_ekf

    row, P = np.zeros((1, 3)), np.eye(3)[None]
    checks = [(lambda v: validation.numbers("a", v), row), (lambda v: validation.batch("a", v, 3), row),
              (lambda v: validation.covariance("a", v, 3, 1), P), (lambda v: validation.steps("a", v, 3), row[0] + 1),
              (lambda v: validation.one_row("a", v, 3), row),
              (lambda v: validation.batch_per_step("a", v, 3, 1, 1), row[None])]
    for check, value in checks:
        check(value)  # real numbers pass
        with pytest.raises(InputError, match="a: expected real numbers, got complex"):
            check(value + 1j)
        with pytest.raises(InputError, match="a: expected an array of numbers"):
            check(value.astype(str))
    m = et.relative_model("C")
    ekf = relative_ekf(m, np.diag([1.0, 25.0, 1.0, 25.0]))
    sensor = et.sensors.relative_position(m, 0.5)
    xe, pe = np.array([0, 0, 0, 0.05, 15.0, 0]), 1e-4 * np.eye(6)
    state = initialize_paper(m, [[20.0, 1.5]], sensor.R)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # (no ComplexWarning either: refused before any cast)
        for call, match in ((lambda: ekf.step(state, 0.1, np.array([[20.3 + 100j, 1.6]]), sensor, xe, pe), "z:"),
                            (lambda: ekf.step(state, 0.1, [[20.3, 1.6]], sensor, xe + 1j, pe), "x_ego:"),
                            (lambda: ekf.predict(Gaussian(state.x + 5j, state.P), 0.1, xe, pe), "state.x:"),
                            (lambda: m.transition(state.x + 1e3j, xe[None], 0.1), "x"),
                            (lambda: initialize_paper(m, [[20.0 + 1j, 1.5]], sensor.R), "z")):
            with pytest.raises(InputError, match=rf"{match}.*expected real numbers"):
                call()


def test_a_zero_dimensional_number_is_a_number_and_text_in_object_arrays_is_not():
    """Review: chi2_quantile(np.array(0.5), 2) had worked and was refused; text inside an object
    array was still parsed as numbers."""
    assert validation.number("a", np.array(0.5)) == 0.5
    with pytest.raises(InputError, match="a: expected a number"):
        validation.number("a", np.array([0.5]))
    with pytest.raises(InputError, match="a: expected an array of numbers"):
        validation.numbers("a", np.array(["1.5", 2.0], dtype=object))
    np.testing.assert_array_equal(validation.numbers("a", np.array([1.5, 2], dtype=object)), [1.5, 2.0])
    z = np.ones((2, 3))
    assert validation.real("a", z) is z and validation.real("a", z, copy=True) is not z
