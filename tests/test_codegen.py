"""Code generation: one IR, two printers. The NumPy (structure of arrays) and compiled (LLVM IR
through numba, a per-track loop) forms of the same statements compute the same numbers; the cache
serves what was built and rebuilds what it cannot load."""

import json
import math
import struct
import warnings

import numpy as np
import pytest
import sympy as sp

import egotrack as et
from egotrack.codegen import generate as gen
from egotrack.codegen.ir import Finite, KernelBuilder, Positive, Select, Wrap
from egotrack.codegen.printers import numpy_module


def _ir_probe():
    """A kernel using every IR construct: elementary functions, Select, Wrap, Positive, Finite,
    shared inputs, symmetric and conditional outputs."""
    b = KernelBuilder("probe")
    v = b.input("v", "rows", 2)
    t = b.input("t", "vector")
    M = b.input_matrix(b.input("M", "matrix", 2, symmetric=True))
    c = b.input_matrix(b.input("c", "shared_matrix", 2, symmetric=True))
    flag = b.input("flag", "vector").symbols[0]
    x, y = v.symbols
    tt = t.symbols[0]
    e1 = b.let(x * sp.cos(tt * y) + sp.sqrt(x**2 + 1) + sp.atan2(y, x) + sp.pi * tt)
    e2 = b.let(Wrap(7 * x) + Select(Positive(y), y**3, -(x**-2)) + Finite(x * 1e308 * 1e308)  # Finite(inf) = 0
               + (x**2 + 1) ** sp.Rational(-3, 2) + (y**2 + 2) ** sp.Rational(5, 3))  # rational powers: x**(-3/2)
    S = b.let_matrix(M * c * M + sp.eye(2) * e1, "s", symmetric=True)
    b.output("F", [e1, e2], (2,))
    b.output_matrix("S", S, symmetric=True)
    b.output("G", [e1 * e2, sp.log(abs(e1) + 1)], (2,), when=flag, otherwise=[sp.nan, 0])
    b.output("k", [sp.Integer(3)], ())
    return b.build()


def _probe_inputs(n: int, rng):
    v = rng.normal(size=(n, 2)) * 3
    t = rng.uniform(0.1, 1, n)
    A = rng.normal(size=(n, 2, 2))
    M = A @ np.swapaxes(A, 1, 2)
    c = np.array([[1.0, 0.3], [0.3, 2.0]])
    flag = (rng.uniform(size=n) > 0.5).astype(float)
    return [v, t, M, c, flag]


def _probe_outputs(n: int):
    return [np.empty((n, 2)), np.empty((n, 2, 2)), np.empty((n, 2)), np.empty(n)]


def test_the_two_printers_of_one_ir_compute_the_same_numbers(tmp_path, monkeypatch):
    """The NumPy form (exec'd) and the LLVM form (compiled through numba) of one kernel agree on
    every output, NaNs and masked entries included, and the NumPy form is right by hand."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    k = _ir_probe()
    n = 9
    args = _probe_inputs(n, np.random.default_rng(0))
    ns: dict = {}
    exec(numpy_module([k]), ns)
    a = _probe_outputs(n)
    with np.errstate(all="ignore"):
        ns["probe"](*args, *a)
    b = _probe_outputs(n)
    gen.cached_kernels("probe-printers", lambda: [k], backend="numba")["probe"](*args, *b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-14, atol=1e-13)
    v, _, _, _, flag = args
    for out in (a, b):
        np.testing.assert_array_equal(out[1], np.swapaxes(out[1], 1, 2))  # symmetric by construction
        assert np.all(np.isnan(out[2][flag == 0, 0])) and np.all(out[2][flag == 0, 1] == 0)
        assert np.all(out[3] == 3)
    wrapped = (a[0][:, 1] - np.where(v[:, 1] > 0, v[:, 1] ** 3, -(v[:, 0] ** -2.0))
               - (v[:, 0] ** 2 + 1) ** -1.5 - (v[:, 1] ** 2 + 2) ** (5 / 3))
    np.testing.assert_allclose(wrapped, np.angle(np.exp(7j * v[:, 0])), atol=1e-12)


def test_the_compiled_form_keeps_numpy_semantics_at_the_edges(tmp_path, monkeypatch):
    """Angles at and across +-pi (Python's float modulo: the wrap lands in (-pi, pi]), NaN and
    inf through Finite, Positive and Select, division by zero and the count of nonzero tracks:
    the compiled kernel gives what NumPy gives, bit for bit."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    b = KernelBuilder("edges")
    x = b.input("x", "vector").symbols[0]
    entries = [Wrap(x), Finite(x), Positive(x), Select(x, 1.0, 2.0), 1 / x, x ** sp.Rational(1, 2)]
    b.output("y", entries, (len(entries),))
    b.count(Finite(x))
    k = b.build()
    values = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, np.nextafter(np.pi, 4), 7.0, -7.0, 0.0, -0.0, 1e300,
                       np.inf, -np.inf, np.nan, -2.0, 2.0 * np.pi])
    ns: dict = {}
    exec(numpy_module([k]), ns)
    want, got = np.empty((values.size, len(entries))), np.empty((values.size, len(entries)))
    with np.errstate(all="ignore"):
        count_numpy = ns["edges"](values, want)
    count = gen.cached_kernels("probe-edges", lambda: [k], backend="numba")["edges"](values, got)
    np.testing.assert_array_equal(got, want)
    assert count == count_numpy == int(np.isfinite(values).sum())
    finite = np.isfinite(values)
    # [-pi, pi]: pi - mod(pi - a, 2 pi) rounds to -pi for a one ulp above pi (both backends, and
    # egotrack.geometry.wrap_angle, use this formula)
    assert np.all((got[finite, 0] >= -np.pi) & (got[finite, 0] <= np.pi))
    assert got[4, 0] == -np.pi and got[0, 0] == got[1, 0] == np.pi


def test_unknown_backend_is_named(monkeypatch):
    with pytest.raises(et.UnknownNameError, match="valid backends: numba, numpy"):
        et.relative_model("B", backend="cuda")
    monkeypatch.setenv("EGOTRACK_BACKEND", "fortran")
    with pytest.raises(et.UnknownNameError, match="EGOTRACK_BACKEND"):
        gen.default_backend()
    monkeypatch.setenv("EGOTRACK_BACKEND", "numpy")
    assert gen.default_backend() == "numpy"
    monkeypatch.delenv("EGOTRACK_BACKEND")
    assert gen.default_backend() == "numba"  # numba is the default (a core dependency)


@pytest.mark.parametrize("name", ["B", "C"])
def test_numba_backend_matches_numpy_backend(name):
    rng = np.random.default_rng(3)
    n = 50
    fast, ref = et.relative_model(name, backend="numba"), et.relative_model(name, backend="numpy")
    xr = np.column_stack([rng.uniform(5, 60, n), rng.uniform(-10, 10, n), rng.uniform(-3, 3, n),
                          rng.uniform(-0.5, 0.5, n), rng.uniform(0, 30, n), rng.uniform(-3, 3, n)])
    xe = np.column_stack([np.zeros((n, 2)), rng.uniform(-3, 3, n), rng.uniform(-0.5, 0.5, n),
                          rng.uniform(5, 30, n), rng.uniform(-3, 3, n)])
    for a, b in zip(fast.linearize(xr, xe, 0.04), ref.linearize(xr, xe, 0.04), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
    nu = rng.normal(size=(n, 4))
    np.testing.assert_allclose(fast.transition(xr, xe, 0.04, nu), ref.transition(xr, xe, 0.04, nu), rtol=1e-13,
                               atol=1e-13)


def test_the_cache_serves_what_was_built_and_both_backends_texts_are_stored(tmp_path, monkeypatch):
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    x = sp.Symbol("x", real=True)
    builds = []

    def build():
        builds.append(1)
        return [gen.kernel("sq", [("v", [x])], [("y", sp.Matrix([x**2 + 1]))])]

    key = "probe-cache-test"
    fns = gen.cached_functions(key, build, ["sq"], backend="numpy")
    np.testing.assert_allclose(fns["sq"](np.array([[2.0], [3.0]]))[0], [[5.0], [10.0]])
    assert len(builds) == 1
    assert {p.name for p in tmp_path.glob(f"{key}.*.py")} == {f"{key}.numpy.py", f"{key}.numba.py"}
    gen._LOADED.clear()  # a new process: the disk cache, no build
    fns = gen.cached_functions(key, build, ["sq"], backend="numba")
    np.testing.assert_allclose(fns["sq"](np.array([[2.0]]))[0], [[5.0]])
    assert len(builds) == 1


def _cube_kernels():
    """The probe kernel of the numba-cache tests, y = x³ (a ``build`` for the cache)."""
    x = sp.Symbol("x", real=True)
    return [gen.kernel("cube", [("v", [x])], [("y", sp.Matrix([x**3]))])]


def _cube(key: str, value: float) -> float:
    """The probe kernel under *key*, looked up afresh (nothing kept in memory), at *value*."""
    gen._LOADED.clear()
    return gen.cached_functions(key, _cube_kernels, ["cube"], backend="numba")["cube"](np.array([[value]]))[0][0, 0]


def test_a_corrupt_numba_cache_is_rebuilt_with_a_warning(tmp_path, monkeypatch):
    """Garbage in numba's index or object files, with no hashes recorded for them (a cache of an
    older version): the kernel is compiled again, with a KernelCacheWarning, never an
    UnpicklingError."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    key = "probe-numba-cache"
    assert _cube(key, 2.0) == 8.0
    pycache = tmp_path / "__pycache__"
    cache_files = [*pycache.glob("egotrack_kernels_probe_numba_cache.cube-*.nbi"),
                   *pycache.glob("egotrack_kernels_probe_numba_cache.cube-*.nbc")]
    assert len(cache_files) == 2, "numba wrote no cache"
    for p in cache_files:
        p.write_bytes(b"\x80garbage, not a pickle")
    (record,) = pycache.glob("egotrack_kernels_probe_numba_cache.cube-*.sha256")
    record.unlink()
    with pytest.warns(gen.KernelCacheWarning, match="could not be loaded"):
        out = _cube(key, 3.0)
    assert out == 27.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rebuilt and stored again: loads without a warning now
        assert _cube(key, 1.5) == 3.375


def test_a_numba_object_file_altered_so_that_it_still_loads_is_not_run(tmp_path, monkeypatch):
    """An object file whose constant 2.5 was changed to 3.5 still unpickles; without the hashes
    recorded when it was written, numba would run it (1 + 2.5 = 3.5, no warning: found by review).
    It is removed with a KernelCacheWarning and compiled again; the new files are recorded."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    x = sp.Symbol("x", real=True)
    key = "probe-numba-tamper"

    def build():
        return [gen.kernel("addc", [("v", [x])], [("y", sp.Matrix([x + sp.Float(2.5)]))])]

    def run():
        gen._LOADED.clear()
        return gen.cached_functions(key, build, ["addc"], backend="numba")["addc"](np.array([[1.0]]))[0][0, 0]

    assert run() == 3.5
    pycache = tmp_path / "__pycache__"
    assert list(pycache.glob("egotrack_kernels_probe_numba_tamper.addc-*.sha256")), "no hashes recorded"
    (obj,) = pycache.glob("egotrack_kernels_probe_numba_tamper.addc-*.nbc")
    raw = obj.read_bytes()
    old, new = struct.pack("<d", 2.5), struct.pack("<d", 3.5)
    assert raw.count(old) == 1
    obj.write_bytes(raw.replace(old, new))
    with pytest.warns(gen.KernelCacheWarning, match="does not match the hashes recorded"):
        assert run() == 3.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # compiled again and recorded: loads without a warning
        assert run() == 3.5


def test_a_kernel_module_rewritten_under_its_name_is_compiled_again_without_a_warning(tmp_path, monkeypatch):
    """A kernel module whose text changes under the same name (its text entry rebuilt): numba's
    files and their record are of the old text, untouched, so not a sign of corruption; numba
    sees the new source and compiles again, and the new files are recorded. No warning."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    x = sp.Symbol("x", real=True)
    key = "probe-rewritten"

    def run(factor):
        gen._LOADED.clear()
        build = lambda: [gen.kernel("scale", [("v", [x])], [("y", sp.Matrix([factor * x]))])]  # noqa: E731
        return gen.cached_functions(key, build, ["scale"], backend="numba")["scale"](np.array([[1.5]]))[0][0, 0]

    assert run(2) == 3.0
    (record,) = (tmp_path / "__pycache__").glob("egotrack_kernels_probe_rewritten.scale-*.sha256")
    before = json.loads(record.read_text())
    for text in tmp_path.glob(f"{key}.*.py"):  # the text entries gone: rebuilt from the new build
        text.unlink()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert run(3) == 4.5
    assert json.loads(record.read_text()) != before

def test_entry_point_leaves_a_numpy_kernel_as_it_is(tmp_path, monkeypatch):
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    fn = gen.cached_kernels("probe-entry", lambda: [_ir_probe()], backend="numpy")["probe"]
    assert gen.entry_point(fn) is fn


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_a_negative_power_of_zero_is_inf_in_both_backends(backend, tmp_path, monkeypatch):
    """x**(-3/2) at x = 0: numba's own ** raises ZeroDivisionError there even with the NumPy
    error model, so negative powers print as 1/(x**p) (inf in both backends, as NumPy gives)."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    x = sp.Symbol("x", real=True)

    def build():
        y = sp.Matrix([x ** sp.Rational(-3, 2), x ** sp.Rational(-1, 3)])
        return [gen.kernel("negpow", [("v", [x])], [("y", y)])]

    fn = gen.cached_functions(f"probe-negpow-{backend}", build, ["negpow"], backend=backend)["negpow"]
    with np.errstate(divide="ignore"):
        out = fn(np.array([[0.0], [4.0]]))[0]
    assert np.isinf(out[0]).all()
    np.testing.assert_allclose(out[1], [4.0**-1.5, 4.0 ** (-1 / 3)], rtol=1e-14)


def test_the_same_kernel_in_two_cache_entries_links_twice_in_one_process(tmp_path, monkeypatch):
    """The LLVM function's symbol names its text's hash, so two cache entries holding one kernel
    define the same (weak) symbol in two compiled functions: both load and compute, fresh and
    from numba's cache."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    k = _ir_probe()
    n = 5
    args = _probe_inputs(n, np.random.default_rng(1))
    results = []
    for _ in range(2):  # compiled, then (a new process's view) loaded from numba's cache
        gen._LOADED.clear()
        for key in ("probe-twice-a", "probe-twice-b"):
            out = _probe_outputs(n)
            gen.cached_kernels(key, lambda: [k], backend="numba")["probe"](*args, *out)
            results.append(out)
    for other in results[1:]:
        for x, y in zip(results[0], other, strict=True):
            np.testing.assert_array_equal(x, y)


_x, _y = sp.symbols("x y", real=True)
_MORE_FORMS = [sp.sign(_x), sp.Heaviside(_x), sp.Min(_x, _y, 0.5), sp.Max(_x, _y), sp.Mod(_x, _y), sp.Mod(_x, 2.5),
               sp.floor(_x), sp.ceiling(_x), sp.asinh(_x), sp.atanh(_x / 200), sp.acosh(1 + _x * _x), sp.sec(_x),
               sp.cot(_x), sp.Piecewise((_x, _x < _y), (_y * 2, sp.And(_x >= 1, sp.Not(sp.Eq(_y, 0)))), (-1, True)),
               sp.Piecewise((_x, sp.Or(_x > 3, sp.Ne(_y, _y))), (0, True)), _x ** 0.5, _x ** -0.5, _y * _x ** -2.5,
               sp.Abs(_x) * _y ** 7]


@pytest.mark.parametrize("expr", _MORE_FORMS, ids=[str(e) for e in _MORE_FORMS])
def test_every_elementary_form_compiles_as_numpy_computes_it(expr, tmp_path, monkeypatch):
    """sign, Heaviside, Min/Max, Mod, floor/ceiling, inverse hyperbolic and reciprocal functions,
    Piecewise with compound conditions and Float exponents (what user models may hold): the
    compiled form equals the NumPy form at ordinary values and at NaN, +-inf and +-0."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    b = KernelBuilder("form")
    x, y = (s for s in b.input("v", "rows", 2).symbols)
    b.output("out", [expr.xreplace({_x: x, _y: y})], ())
    k = b.build()
    specials = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1.0, -3.0]
    rng = np.random.default_rng(4)
    v = np.array([(a, c) for a in specials for c in specials] + list(rng.normal(size=(40, 2)) * 4))
    ns: dict = {}
    exec(numpy_module([k]), ns)
    want, got = np.empty(len(v)), np.empty(len(v))
    with np.errstate(all="ignore"):
        ns["form"](v, want)
    gen.cached_kernels(f"probe-form-{abs(hash(str(expr)))}", lambda: [k], backend="numba")["form"](v, got)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=0)


def test_compiled_kernels_refuse_arrays_of_the_wrong_shape(tmp_path, monkeypatch):
    """The LLVM loop indexes with the declared widths and N: the numba wrapper checks every
    shape first (a short input, a wide one, a short output), where a wrong one would read or
    write past an array; dtype and layout are the signature's to refuse."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    fn = gen.cached_kernels("probe-shapes", lambda: [_ir_probe()], backend="numba")["probe"]
    n = 4
    good = _probe_inputs(n, np.random.default_rng(2))
    fn(*good, *_probe_outputs(n))
    bad_inputs = [[good[0], good[1][:2], *good[2:]], [np.hstack([good[0], good[0]]), *good[1:]],
                  [*good[:3], np.eye(3), good[4]]]
    for args in bad_inputs:
        with pytest.raises(ValueError, match="expected C-contiguous arrays of shapes"):
            fn(*args, *_probe_outputs(n))
    outs = _probe_outputs(n)
    outs[1] = np.empty((n - 1, 2, 2))
    with pytest.raises(ValueError, match="expected C-contiguous arrays of shapes"):
        fn(*good, *outs)
    with pytest.raises(TypeError):
        fn(good[0].astype(np.float32), *good[1:], *_probe_outputs(n))


def test_compiled_kernels_refuse_strided_arrays_and_accept_one_row_views(tmp_path, monkeypatch):
    """The filters call kernels past numba's type dispatch (``entry_point``), which refuses a
    strided array for the C-layout signature; the kernel checks the strides itself (a transposed
    matrix, a column slice, every other row, a strided output), where a strided array would be
    read as if packed. A length-one dimension may have any stride (NumPy calls such an array
    contiguous)."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    dispatched = gen.cached_kernels("probe-layout", lambda: [_ir_probe()], backend="numba")["probe"]
    fn = gen.entry_point(dispatched)
    assert fn is not dispatched
    n = 4
    good = _probe_inputs(n, np.random.default_rng(3))
    want = _probe_outputs(n)
    fn(*good, *want)
    strided = [[good[0][::-1], *good[1:]],  # negative row stride
               [np.repeat(good[0], 2, axis=0)[::2], *good[1:]],  # every other row
               [good[0], np.repeat(good[1], 2)[::2], *good[2:]],  # a strided vector
               [*good[:2], np.swapaxes(np.swapaxes(good[2], 1, 2).copy(), 1, 2), *good[3:]],  # transposed entries
               [*good[:3], np.asfortranarray(good[3] + [[0, 1e-3], [0, 0]]), good[4]]]  # a shared matrix
    for args in strided:
        assert not all(a.flags.c_contiguous for a in args)
        with pytest.raises(ValueError, match="expected C-contiguous arrays of shapes"):
            fn(*args, *_probe_outputs(n))
        with pytest.raises(TypeError):  # what numba's dispatch says
            dispatched(*args, *_probe_outputs(n))
    outs = _probe_outputs(n)
    outs[0] = np.empty((n, 4))[:, ::2]
    with pytest.raises(ValueError, match="expected C-contiguous arrays of shapes"):
        fn(*good, *outs)
    one = np.repeat(good[0][:1], 3, axis=0)[::3]  # (1, 2) with a row stride of 48 bytes
    assert one.shape == (1, 2) and one.strides[0] == 48 and one.flags.c_contiguous
    got, ref = _probe_outputs(n), _probe_outputs(n)
    fn(one, *good[1:], *got)
    fn(np.ascontiguousarray(one), *good[1:], *ref)
    for a, b in zip(got, ref, strict=True):
        np.testing.assert_array_equal(a, b)
    empty = [np.broadcast_to(a[:1], (0, *a.shape[1:])) if a.ndim and a.shape[0] == n else a for a in good]
    empty[0] = np.zeros((0, 2))[:, ::-1]  # no tracks: any strides do (NumPy's own empty arrays have odd ones)
    assert empty[0].strides[1] != 8 and empty[2].strides[0] == 0
    fn(*empty, *_probe_outputs(0))


@pytest.mark.parametrize("backend", gen.BACKENDS)
def test_a_per_track_input_of_one_row_is_shared_by_every_track(tmp_path, monkeypatch, backend):
    """A per-track input given as one row (one ego estimate for all targets) is read in place for
    every track: the same numbers as that row repeated n times, for each input alone and for all
    of them at once; n comes from the outputs."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    fn = gen.cached_kernels("probe-one-row", lambda: [_ir_probe()], backend=backend)["probe"]
    n = 5
    args = _probe_inputs(n, np.random.default_rng(4))
    tracked = [0, 1, 2, 4]  # v, t, M, flag (c is shared by kind)
    for which in [[k] for k in tracked] + [tracked]:
        one = [a[:1] if k in which else a for k, a in enumerate(args)]
        repeated = [np.repeat(a[:1], n, axis=0) if k in which else a for k, a in enumerate(args)]
        want, got = _probe_outputs(n), _probe_outputs(n)
        fn(*repeated, *want)
        fn(*one, *got)
        for w, g in zip(want, got, strict=True):
            np.testing.assert_array_equal(g, w)
    # the allocating wrappers pass a broadcast view (strides 0 along the tracks) as its one row
    alloc = gen.cached_functions("probe-one-row", lambda: [_ir_probe()], ["probe"], backend=backend)["probe"]
    views = [np.broadcast_to(a[:1], a.shape) if k in tracked[:3] else a for k, a in enumerate(args)]
    full = [np.ascontiguousarray(v) for v in views]
    assert all(v.strides[0] == 0 for v in views[:3])
    for w, g in zip(alloc(*full), alloc(*views), strict=True):
        np.testing.assert_array_equal(g, w)
    # every per-track input a broadcast view: the outputs still have the n rows the views have
    views = [np.broadcast_to(a[:1], a.shape) if k in tracked else a for k, a in enumerate(args)]
    full = [np.ascontiguousarray(v) for v in views]
    for w, g in zip(alloc(*full), alloc(*views), strict=True):
        assert g.shape[0] == n
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("backend", gen.BACKENDS)
def test_one_row_inputs_meet_full_ones_in_every_form(tmp_path, monkeypatch, backend):
    """A one-row input combined with a full one inside And, Or, Min, Max, Piecewise and Mod (the
    NumPy printer's SymPy forms stacked such arrays into one and failed, found by review): the
    same numbers as the row repeated."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    b = KernelBuilder("mixed")
    x, y = b.input("v", "rows", 2).symbols
    t = b.input("t", "vector").symbols[0]
    b.output("out", [sp.Piecewise((x, sp.And(x > 0, t > 0.5)), (y, sp.Or(y < 0, t < 0.2, x > 2)), (t, True)),
                     sp.Min(x, t, y), sp.Max(t, x), sp.Mod(t, x), sp.Heaviside(x - t)], (5,))
    fn = gen.cached_kernels("probe-mixed", lambda: [b.build()], backend=backend)["mixed"]
    rng = np.random.default_rng(7)
    n = 9
    v, t_ = rng.normal(size=(n, 2)) * 2, rng.uniform(0, 1, n)
    for args in ([v[:1], t_], [v, t_[:1]]):
        want, got = np.empty((n, 5)), np.empty((n, 5))
        with np.errstate(all="ignore"):
            fn(*[np.repeat(a, n, axis=0) if len(a) == 1 else a for a in args], want)
            fn(*args, got)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("backend", gen.BACKENDS)
def test_compiled_models_and_sensors_keep_the_rows_of_broadcast_states(backend):
    """A broadcast state (one row for every track) through a sensor's h and a model's maps: one
    result row per track, equal to the repeated state's; a sensor without ego inputs passes an
    empty (N, 0) array, which is not a broadcast row, and one of the wrong length is refused."""
    m = et.relative_model("C", backend=backend)
    position, radar = et.sensors.relative_position(m, 0.3), et.sensors.radar(m, 0.5, 0.01, 0.3)
    x0 = np.array([30.0, 2.0, 0.1, 0.05, 20.0, 0.1])
    e0 = np.array([1.0, -2.0, 0.3, 0.05, 20.0, 0.5])
    n = 5
    xb, eb = np.broadcast_to(x0, (n, 6)), np.broadcast_to(e0, (n, 6))
    xt, et_ = np.tile(x0, (n, 1)), np.tile(e0, (n, 1))
    for got, want in [(position.h(xb), position.h(xt)), (radar.h(xb, eb), radar.h(xt, et_)),
                      (m.to_global(xb, eb), m.to_global(xt, et_))]:
        assert got.shape[0] == n
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError):
        position.kernel(xt, np.zeros((7, 0)))


def test_a_form_only_numpy_prints_still_runs_on_the_numpy_backend(tmp_path, monkeypatch):
    """sinc has a NumPy form but no LLVM one: the NumPy backend builds and runs the kernel (the
    compiled text is not stored), and the numba backend says what it cannot print and where to
    go instead."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    b = KernelBuilder("sinc")
    x = b.input("v", "vector").symbols[0]
    b.output("y", [sp.sinc(x)], ())
    k = b.build()
    out = np.empty(3)
    gen.cached_kernels("probe-sinc", lambda: [k], backend="numpy")["sinc"](np.array([0.0, 1.0, np.pi]), out)
    np.testing.assert_allclose(out, [1.0, np.sin(1.0), 0.0], atol=1e-16)
    assert not list(tmp_path.glob("probe-sinc.numba.py"))
    gen._LOADED.clear()
    with pytest.raises(NotImplementedError, match="no form for sinc.*NumPy backend"):
        gen.cached_kernels("probe-sinc", lambda: [k], backend="numba")


def test_a_tracks_numbers_do_not_depend_on_its_lane_or_on_n(tmp_path, monkeypatch):
    """The compiled loop evaluates LANES tracks at once, one per vector lane, the last block
    partly filled: every n from 0 to 3 blocks and a half gives each track exactly the numbers
    it gets alone and in the largest batch (outputs past n untouched), and the count of the
    counted expression covers the tracks before n only."""
    from egotrack.codegen.llvm import LANES

    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    b = KernelBuilder("lanes")
    x, y = b.input("v", "rows", 2).symbols
    b.output("out", [sp.sin(x) * y + sp.sqrt(abs(y)), sp.atan2(y, x), sp.log(1 + x * x)], (3,))
    b.count(Positive(x))
    fn = gen.cached_kernels("probe-lanes", lambda: [b.build()], backend="numba")["lanes"]
    largest = 3 * LANES + LANES // 2 + 1
    v = np.random.default_rng(5).normal(size=(largest, 2)) * 3
    full = np.empty((largest, 3))
    assert fn(v, full) == int((v[:, 0] > 0).sum())
    for n in range(largest):
        room = np.full((n + LANES, 3), 7.0)  # the rows after n: where a stray lane would write
        assert fn(v[:n], room[:n]) == int((v[:n, 0] > 0).sum())
        np.testing.assert_array_equal(room[:n], full[:n])
        assert np.all(room[n:] == 7.0)
        alone = np.empty((1, 3))
        if n:
            fn(v[n - 1:n], alone)
            np.testing.assert_array_equal(alone[0], full[n - 1])


def test_the_compiled_sine_and_cosine_are_the_c_librarys_to_two_units_in_the_last_place(tmp_path, monkeypatch):
    """The compiled kernels compute sin and cos in vector arithmetic (Cephes' reduction and
    polynomials, llvm.py): within 2 units in the last place of the C library's (``math``),
    relatively, at every multiple of pi/4 and its neighbours, next to the zeros of sin and cos
    (the doubles nearest k pi/2, where the reduction's absolute error would be a large relative
    one) and for |x| up to 1e8; the C library's own values beyond 1e8, mixed with near lanes in
    one vector; NaN at NaN and +-inf; sin(-0) = -0."""
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    b = KernelBuilder("sincos")
    x = b.input("x", "vector").symbols[0]
    b.output("y", [sp.sin(x), sp.cos(x)], (2,))
    fn = gen.cached_kernels("probe-sincos", lambda: [b.build()], backend="numba")["sincos"]
    rng = np.random.default_rng(6)
    quarters = np.arange(-400, 401) * (np.pi / 4)
    zeros = np.concatenate([np.arange(1, 20001) * (np.pi / 2), np.exp(rng.uniform(0, np.log(2e7), 4000)).round()
                            * (np.pi / 2), [321307.9594422229, 11661.591930125313, 23437789.16025358]])
    near = np.concatenate([quarters, np.nextafter(quarters, np.inf), np.nextafter(quarters, -np.inf), zeros,
                           np.nextafter(zeros, 0), rng.uniform(-10, 10, 4000), rng.uniform(-1e3, 1e3, 4000),
                           np.exp(rng.uniform(np.log(1e3), np.log(1e8), 4000)) * rng.choice([-1, 1], 4000),
                           [0.0, 5e-324, -5e-324, 1e-300, -1e-8, 1e8, -1e8, 2.343312935045155]])
    far = np.concatenate([np.exp(rng.uniform(np.log(1.01e8), np.log(1e300), 500)), [np.nextafter(1e8, 2e8)]])
    mixed = np.ravel(np.column_stack([far[:300], near[:300]]))  # far and near lanes in one vector
    for values, ulps in [(near, 2), (far, 0), (mixed, 2)]:
        got = np.empty((values.size, 2))
        fn(values, got)
        want = np.array([[math.sin(a), math.cos(a)] for a in values])
        assert np.all(np.abs(got - want) <= ulps * np.spacing(np.abs(want)))
    got = np.empty((4, 2))
    fn(np.array([np.nan, np.inf, -np.inf, -0.0]), got)
    assert np.all(np.isnan(got[:3])) and np.signbit(got[3, 0]) and got[3, 0] == 0.0 and got[3, 1] == 1.0


def test_a_cached_kernel_module_runs_the_code_its_check_compiled(tmp_path, monkeypatch):
    """Read from the cache, a numba-backend kernel module is compiled once, by the check that it
    loads, and that code is run: the code importing its file gives, line numbers included (numba's
    on-disk cache keys on them), so numba loads what it stored instead of compiling again."""
    import importlib.util

    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path))
    key = "probe-compiled-once"
    assert _cube(key, 2.0) == 8.0
    gen._LOADED.clear()
    kernels = gen.cached_kernels(key, _cube_kernels, "numba")
    assert kernels._code is not None  # compiled by the check
    fn = kernels["cube"]
    assert sum(fn.stats.cache_hits.values()) == 1 and not fn.stats.cache_misses  # numba's stored machine code
    spec = importlib.util.spec_from_file_location("probe_imported", kernels._module.__file__)
    imported = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(imported)
    ran, want = kernels._module.cube.__code__, imported.cube.__code__
    assert any(c is ran for c in kernels._code.co_consts)  # the function of the check's code
    assert (ran.co_code, ran.co_firstlineno, ran.co_filename) == (want.co_code, want.co_firstlineno, want.co_filename)
    assert list(ran.co_lines()) == list(want.co_lines())
