"""Checks on numeric inputs: shapes, finiteness, positive steps, symmetric PSD covariances.

Every check raises :class:`egotrack.errors.InputError` naming the argument, and never modifies
its input.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from .errors import InputError

_FLOAT64 = np.dtype(np.float64)


class NotNumbersError(Exception):
    """What :func:`real` raises where NumPy cannot read a value as numbers at all (ragged nesting,
    None, other objects): the caller names the argument and what it expects. Not a ValueError,
    so that a caller's handler cannot take :func:`real`'s own InputError for it."""


def real(name: str, value, *, copy: bool = False) -> np.ndarray:
    """*value* as a float64 array (a copy with *copy*, else where needed). Complex numbers are
    refused by name (a cast to float keeps their real part with only a ``ComplexWarning``), and so
    is text (NumPy would parse ``"1.5"``); what is not numbers at all (ragged nesting, None) raises
    :class:`NotNumbersError`, for the caller, whose message says what it wants."""
    if type(value) is np.ndarray and value.dtype is _FLOAT64:  # the common case, in about 0.1 µs
        return value.copy() if copy else value
    try:
        arr = value if isinstance(value, np.ndarray) else np.asarray(value)
        kind = arr.dtype.kind
        if kind == "c":
            raise InputError(f"{name}: expected real numbers, got complex ones ({arr.dtype})")
        if kind in "USV" or (kind == "O" and any(isinstance(v, str | bytes) for v in arr.flat)):
            raise InputError(f"{name}: expected an array of numbers, got {_describe(value)}")
        return np.array(arr, dtype=float) if copy else np.asarray(arr, dtype=float)
    except InputError:
        raise
    except (TypeError, ValueError):
        raise NotNumbersError from None


def numbers(name: str, value, *, copy: bool = True) -> np.ndarray:
    """*value* as a float array (a copy, unless *copy* is False and it is one already), or an
    :class:`InputError` naming *name* if it is not an array of real numbers (strings, complex
    numbers, ragged nesting, None)."""
    if isinstance(value, str | bytes):
        raise InputError(f"{name}: expected numbers, got {value!r}")
    try:
        return real(name, value, copy=copy)
    except NotNumbersError:
        raise InputError(f"{name}: expected an array of numbers, got {_describe(value)}") from None


def number(name: str, value) -> float:
    """*value* as one float (finite or not: the caller bounds it), or an :class:`InputError`."""
    if isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf":
        value = value[()]  # (a 0-d array of a number: the number)
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InputError(f"{name}: expected a number, got {_describe(value)}")
    return float(value)


def _describe(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else f"{type(value).__name__} {text[:60]}..."


def shape_of(value) -> tuple[int, ...] | None:
    """``np.shape(value)``, or None where *value* has none (ragged nesting, which NumPy refuses
    with a ValueError): the shape tests before a conversion, which then names the fault."""
    try:
        return np.shape(value)
    except ValueError:
        return None


def ego_rows(name: str, value, width: int, n: int) -> np.ndarray:
    """The ego state for *n* tracks: ``(n, width)`` as :func:`batch` checks it, or one
    ``(width,)`` for every track (one ego, many targets), returned as a read-only broadcast view
    of a private copy. A ``(1, width)`` for n > 1 stays an error: it reads as a per-track array
    with rows missing."""
    if shape_of(value) == (width,):
        row = numbers(name, value)
        if not np.isfinite(row).all():
            i = int(np.flatnonzero(~np.isfinite(row))[0])
            raise InputError(f"{name}: non-finite entry {row[i]} at index {i} of the ego state (one for every track)")
        return np.broadcast_to(row[None], (n, width))
    return batch(name, value, width, n)


def batch(name: str, value, width: int, n: int | None = None) -> np.ndarray:
    """An ``(N, width)`` float array; a 1-D ``(width,)`` input is not accepted (be explicit)."""
    try:
        arr = real(name, value)
    except NotNumbersError:
        raise InputError(f"{name}: expected an array of numbers of shape (N, {width}), got {type(value).__name__}"
                         ) from None
    if arr.ndim != 2 or arr.shape[1] != width:
        raise InputError(f"{name}: expected shape (N, {width}), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise InputError(f"{name}: expected {n} rows (one per track), got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(f"{name}: non-finite entry {arr[tuple(bad)]} for track {int(bad[0])} "
                         f"(index {tuple(int(i) for i in bad)})")
    return arr


#: The longest time step a filter or a model accepts (s). The relative models are local: one
#: prediction over more than this is not tracking any more, and the covariance of a 1e5 s step of
#: a jerk or CTRA model (~dt^5 q) leaves double precision's useful range.
MAX_STEP_S = 1000.0


def _holds_bool(value) -> bool:
    if isinstance(value, bool | np.bool_):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype.kind == "b"
    return isinstance(value, list | tuple) and any(_holds_bool(v) for v in value)


def seconds(name: str, value, expected: str) -> np.ndarray:
    """*value* as a float array; strings, booleans (True is not 1 s) and ragged nestings refused."""
    if isinstance(value, str | bytes) or _holds_bool(value):
        raise InputError(f"{name}: expected {expected}, got {value!r}")
    try:
        return real(name, value)
    except NotNumbersError:
        raise InputError(f"{name}: expected {expected}, got {type(value).__name__}") from None


def steps(name: str, value, n: int) -> np.ndarray:
    """Time steps as an ``(N,)`` array of finite seconds in (0, MAX_STEP_S]."""
    if type(value) is float and 0.0 < value <= MAX_STEP_S:  # the common case, checked in a few ns
        return np.full(n, value)
    arr = seconds(name, value, "a number of seconds or an array of them")
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise InputError(f"{name}: expected a scalar or shape ({n},), got {arr.shape}")
    bad = ~(np.isfinite(arr) & (arr > 0) & (arr <= MAX_STEP_S))
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{name}: time steps must be finite, > 0 and <= {MAX_STEP_S:g} s; track {i} has "
                         f"{float(arr[i])!r}")
    return np.ascontiguousarray(arr)  # (a strided or broadcast dt: the kernels read it in place)


#: ``definite=True`` asks for the smallest eigenvalue above this times max|P| (about).
DEFINITE_MARGIN = 1e-12


def _screen_passes(arr: np.ndarray, tol: float, shift: float) -> bool:
    """Whether the compiled screen (``_covariance_screen``) accepts every matrix of the float64
    stack *arr* (N, n, n)."""
    if os.environ.get("EGOTRACK_BACKEND") == "numpy":
        return False
    from ._covariance_screen import covariances_pass

    return covariances_pass(np.ascontiguousarray(arr), tol, shift)


def covariance(name: str, value, dim: int, n: int, *, tol: float = 1e-9, definite: bool = False,
               where: Callable[[int], str] | None = None) -> np.ndarray:
    """An ``(N, dim, dim)`` (or broadcast ``(dim, dim)``) symmetric positive semi-definite array
    (positive definite with ``definite=True``: the Cholesky test of ``P - 1e-12 * scale * I``, so
    that a matrix singular to working precision is refused although rounding may let its own
    factorisation end on a tiny positive pivot).

    The PSD test is a batched Cholesky factorisation of ``P + tol * scale * I``; only when it
    fails are the eigenvalues computed, to name the offending matrix. A compiled screen makes the
    same tests in one pass (measured 8× faster at N = 1, 4× at N = 1000, 7× at N = 10⁴); only
    when it finds a fault do the NumPy checks run, to name it (``EGOTRACK_BACKEND=numpy``: the
    NumPy checks alone). A fault names the matrix: "of track i", or ``where(i)``."""
    label = where or (lambda i: f"of track {i}")
    try:
        arr = real(name, value)
    except NotNumbersError:
        raise InputError(f"{name}: expected an array of numbers, got {type(value).__name__}") from None
    if arr.shape == (dim, dim):  # one matrix for every track: check it once, then broadcast
        return np.broadcast_to(covariance(name, arr[None], dim, 1, tol=tol, definite=definite)[0], (n, dim, dim))
    if arr.shape != (n, dim, dim):
        raise InputError(f"{name}: expected shape ({dim}, {dim}) or ({n}, {dim}, {dim}), got {arr.shape}")
    if n > 1 and arr.strides[0] == 0:  # a broadcast of one matrix: its first track is every track
        return np.broadcast_to(covariance(name, arr[:1], dim, 1, tol=tol, definite=definite, where=where), arr.shape)
    shift = -DEFINITE_MARGIN if definite else tol
    if _screen_passes(arr, tol, shift):
        return arr
    # the first matrix with any fault is named, with its fault: not finite, not symmetric, not PSD
    count = arr.shape[0]
    finite = np.isfinite(arr).all(axis=(1, 2))
    first_nonfinite = _first(~finite, count)
    scale = np.maximum(np.max(np.abs(arr), axis=(1, 2)), 1e-300)
    with np.errstate(invalid="ignore"):  # (NaN entries: their asymmetry is NaN, not > tol)
        asym = np.max(np.abs(arr - np.swapaxes(arr, 1, 2)), axis=(1, 2)) / scale
    first_asym = _first(asym > tol, count)
    clean = min(first_nonfinite, first_asym)  # the matrices before both are finite and symmetric
    first_indefinite = _first_not_factorized(arr[:clean] + (shift * scale[:clean])[:, None, None] * np.eye(dim))
    i = min(first_nonfinite, first_asym, first_indefinite)
    if i == count:  # (the screen refused, by rounding at the tolerance's edge; these checks accept)
        return arr
    if i == first_nonfinite:
        raise InputError(f"{name}: covariance {label(i)} has non-finite entries")
    if i == first_asym:
        raise InputError(f"{name}: covariance {label(i)} is not symmetric (relative asymmetry {asym[i]:.2e})")
    kind = "positive definite" if definite else "positive semi-definite"
    raise InputError(f"{name}: covariance {label(i)} is not {kind} "
                     f"(smallest eigenvalue {np.linalg.eigvalsh(arr[i]).min():.3e})")


def _first(flags: np.ndarray, none: int) -> int:
    """The index of the first True in *flags*, *none* if there is none."""
    hits = np.flatnonzero(flags)
    return int(hits[0]) if hits.size else none


def _factorizes(stack: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(stack)
        return True
    except np.linalg.LinAlgError:
        return False


def _first_not_factorized(stack: np.ndarray) -> int:
    """The index of the first matrix of *stack* whose Cholesky factorisation fails (its length if
    none does): one batched factorisation, and where it fails a bisection over halves of the
    part still in question (about twice the work of one factorisation of the whole stack)."""
    lo, hi = 0, stack.shape[0]
    if _factorizes(stack):
        return hi
    while hi - lo > 1:  # the first failure lies in [lo, hi)
        mid = (lo + hi) // 2
        if _factorizes(stack[lo:mid]):
            lo = mid
        else:
            hi = mid
    return lo


def steps_per_step(name: str, value, k: int, n: int) -> np.ndarray:
    """A run's time steps, ``(K,)`` or ``(K, N)``, as a C-contiguous ``(K, N)`` array; steps 1 .. K-1
    finite seconds in (0, MAX_STEP_S] (step 0 is the initial estimate's and is not used), a fault
    named by its step and track."""
    arr = seconds(name, value, f"seconds of shape ({k},) or ({k}, {n})")
    if arr.shape not in ((k,), (k, n)):
        raise InputError(f"{name}: expected shape ({k},) or ({k}, {n}), got {arr.shape}")
    arr = np.ascontiguousarray(np.broadcast_to(arr[:, None] if arr.ndim == 1 else arr, (k, n)))
    bad = ~(np.isfinite(arr[1:]) & (arr[1:] > 0) & (arr[1:] <= MAX_STEP_S))
    if np.any(bad):
        k, i = (int(v[0]) for v in np.nonzero(bad))  # the first bad one: steps counted from 1
        raise InputError(f"{name}: time steps must be finite, > 0 and <= {MAX_STEP_S:g} s; step {k + 1}, track {i} "
                         f"has {float(arr[k + 1, i])!r}")
    return arr


def run_inputs(dt, z, mask, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A run's time steps, measurements and mask, checked as one (the filters' ``run``): z
    ``(K, N, dim)`` with K >= 1 (step 0 is the initial estimate's), dt as :func:`steps_per_step`,
    the mask ``(K, N)`` boolean (default all True), and every measurement of steps 1 .. K-1 that
    the mask keeps finite (a masked one may be anything); a fault named by its step and track.

    Returns
    -------
    (dt, z, mask)
        ``(K, N)``, ``(K, N, dim)`` and ``(K, N)`` arrays.
    """
    try:
        z = real("z", z)
    except NotNumbersError:
        raise InputError(f"z: expected an array of numbers of shape (K, N, {dim})") from None
    if z.ndim != 3 or z.shape[2] != dim:
        raise InputError(f"z: expected shape (K, N, {dim}), got {z.shape}")
    k, n, _ = z.shape
    if k < 1:
        raise InputError("z: expected at least one step (K >= 1; step 0 is the initial estimate)")
    dts = steps_per_step("dt", dt, k, n)
    masks = np.ones((k, n), dtype=bool) if mask is None else np.asarray(mask)
    if masks.shape != (k, n) or masks.dtype != bool:
        raise InputError(f"mask: expected a boolean array of shape ({k}, {n}), got {masks.dtype} {masks.shape}")
    finite = np.isfinite(z).all(axis=2)
    if not np.all(finite[1:][masks[1:]]):
        s, i = (int(v[0]) for v in np.nonzero(~finite[1:] & masks[1:]))
        raise InputError(f"z: non-finite measurement at step {s + 1}, track {i}; mark it missing with mask")
    return dts, z, masks


def _per_step(name: str, value, k: int, n: int, entry: tuple[int, ...]) -> np.ndarray:
    try:
        arr = real(name, value)
    except NotNumbersError:
        raise InputError(f"{name}: expected an array of numbers, got {type(value).__name__}") from None
    if arr.shape != (k, n, *entry):
        raise InputError(f"{name}: expected one entry per step and track, shape {(k, n, *entry)}, got {arr.shape}")
    return arr


def one_row(name: str, value, width: int, count: str | None = None) -> np.ndarray:
    """*value*, *width* numbers in any layout ((width,), (width, 1), (1, width), a Stone Soup
    StateVector), as one finite (1, width) row; an InputError naming *name* otherwise (*count*
    says how many are expected, default "width components")."""
    try:
        arr = real(name, value)
    except NotNumbersError:
        raise InputError(f"{name}: expected {width} numbers, got {type(value).__name__}") from None
    if arr.size != width:
        raise InputError(f"{name}: {count or f'expected {width} components'}, got shape {arr.shape}")
    return batch(name, arr.reshape(1, width), width)


def batch_per_step(name: str, value, width: int, k: int, n: int, *, one_for_all: bool = False) -> np.ndarray:
    """A ``(K, N, width)`` float array, one row per step and track, finite; a fault is named by
    its step and track. With *one_for_all* also ``(K, width)``, one row per step for every track,
    which comes back as a read-only broadcast view (the ego estimate: the kernels read its one
    row in place for every track)."""
    if one_for_all and shape_of(value) == (k, width):
        per = numbers(name, value)
        if not np.all(np.isfinite(per)):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(per))[0])
            raise InputError(f"{name}: non-finite entry {per[bad]} at step {bad[0]} (for every track)")
        return np.broadcast_to(per[:, None], (k, n, width))
    arr = _per_step(name, value, k, n, (width,))
    if not np.all(np.isfinite(arr)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise InputError(f"{name}: non-finite entry {arr[bad]} at step {bad[0]}, track {bad[1]} (index {bad})")
    return arr


def covariance_per_step(name: str, value, dim: int, k: int, n: int, *, one_for_all: bool = False) -> np.ndarray:
    """A ``(K, N, dim, dim)`` C-contiguous array, one covariance per step and track, checked as
    :func:`covariance` checks them (in one pass over all K·N); a fault is named by its step and track.
    With *one_for_all* also ``(K, dim, dim)``, one per step for every track, or ``(dim, dim)`` for
    every step and track, each checked once and returned as a read-only broadcast view."""
    shape = shape_of(value) if one_for_all else None
    if shape == (k, dim, dim):  # one per step for every track
        per = covariance(name, numbers(name, value), dim, k, where=lambda i: f"at step {i} (for every track)")
        return np.broadcast_to(per[:, None], (k, n, dim, dim))
    if shape == (dim, dim):  # one for every step and track
        one = covariance(name, numbers(name, value)[None], dim, 1, where=lambda _: "(for every step and track)")
        return np.broadcast_to(one, (k, n, dim, dim))
    arr = _per_step(name, value, k, n, (dim, dim))
    flat = covariance(name, arr.reshape(k * n, dim, dim), dim, k * n,
                      where=lambda i: f"at step {i // n}, track {i % n}")
    return np.ascontiguousarray(flat).reshape(k, n, dim, dim)
