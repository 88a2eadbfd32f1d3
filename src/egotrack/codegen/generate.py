"""SymPy -> batched numeric code: the one place that compiles anything.

:func:`kernel` turns named input groups (each a list of symbols, passed at run time as an
``(N, k)`` array, or a single symbol passed as an ``(N,)`` array) and named matrix outputs into a
:class:`~egotrack.codegen.ir.Kernel` (common-subexpression elimination over all outputs
together). Kernels built elsewhere (the fused filter steps of :mod:`egotrack.filters.kernels`)
go the same way. :func:`cached_kernels` prints a set of kernels with both printers
(:mod:`egotrack.codegen.printers`, :mod:`egotrack.codegen.llvm`), stores the two texts on disk
(``egotrack.codegen.cache``), and compiles the one of the chosen backend:

* ``numba`` (the default): a loop over the tracks, four per pass in vector lanes, printed as
  LLVM IR (:mod:`egotrack.codegen.llvm`), linked into a one-line numba function per kernel
  that numba compiles with an explicit signature (float64, C-contiguous arrays) and keeps in
  its on-disk cache beside the source file, so a warm start neither runs SymPy nor compiles;
  the filters call it through that compiled overload's entry point, past numba's type dispatch
  (:func:`entry_point`; the kernel checks shapes and strides itself);
* ``numpy``: the structure-of-arrays form, executed as plain Python over NumPy (no compiler);
  ``EGOTRACK_BACKEND=numpy`` forces it everywhere.

A compiled kernel writes into output arrays the caller allocates (``fn(*inputs, *outputs)``);
:func:`cached_functions` wraps each in a function that allocates them and returns them, the form
the compiled models use.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import CodeType

import numpy as np
import sympy as sp

from ..errors import KernelCacheWarning, unknown
from .cache import (
    HEADER_LINES,
    KERNEL_MODULE_PREFIX,
    cache_dir,
    cached_text,
    read_verified,
    write_verified,
)
from .ir import Kernel, KernelBuilder
from .llvm import numba_module
from .printers import numpy_module

Inputs = Sequence[tuple[str, Sequence[sp.Symbol] | sp.Symbol]]
Outputs = Sequence[tuple[str, sp.Matrix]]

#: Backends for generated code: "numba" (a compiled loop over the tracks; the default) and "numpy"
#: (structure of arrays over NumPy; no compiler). ``EGOTRACK_BACKEND`` chooses the default.
BACKENDS = ("numba", "numpy")


def default_backend() -> str:
    """``$EGOTRACK_BACKEND`` if set, else "numba" (numba is a core dependency)."""
    name = os.environ.get("EGOTRACK_BACKEND", "") or "numba"
    if name not in BACKENDS:
        raise unknown("backend (EGOTRACK_BACKEND)", name, BACKENDS)
    return name


def kernel(fname: str, inputs: Inputs, outputs: Outputs) -> Kernel:
    """A kernel computing the matrix *outputs* from the *inputs* (CSE over all outputs).

    Parameters
    ----------
    fname : str
        The function's name.
    inputs : sequence of (name, symbols)
        Each group is passed as an ``(N, len(symbols))`` array, or, for a lone symbol, an
        ``(N,)`` array.
    outputs : sequence of (name, Matrix)
        Each ``(rows, cols)`` matrix becomes an ``(N, rows, cols)`` output (``(N, rows)`` for a
        column).

    Returns
    -------
    Kernel
        Its statements are the CSE temporaries, bound to the inputs' symbols.
    """
    b = KernelBuilder(fname)
    rename: dict[sp.Symbol, sp.Symbol] = {}
    for name, syms in inputs:
        if isinstance(syms, sp.Symbol):
            inp = b.input(name, "vector")
            rename[syms] = inp.symbols[0]
        else:
            inp = b.input(name, "rows", len(syms))
            rename.update(zip(syms, inp.symbols, strict=True))
    flat = [sp.sympify(e).xreplace(rename) for _, m in outputs for e in m]
    extra = set().union(*(e.free_symbols for e in flat)) - set(rename.values()) if flat else set()
    if extra:
        raise ValueError(f"{fname}: outputs use symbols that are not inputs: {sorted(map(str, extra))}")
    reduced = b.cse(flat, "c")
    k = 0
    for name, m in outputs:
        rows, cols = m.shape
        entries = reduced[k:k + rows * cols]
        k += rows * cols
        b.output(name, entries, (rows,) if cols == 1 else (rows, cols))
    return b.build()


# --- compilation ----------------------------------------------------------------------------

def _spec(k: Kernel) -> dict:
    return {"inputs": [[i.name, i.kind, i.width] for i in k.inputs],
            "outputs": [[o.name, list(o.shape)] for o in k.outputs], "counts": k.counted is not None}


def _text(kernels: Sequence[Kernel], backend: str) -> str:
    """The *backend*'s module text of *kernels*, headed by their specs (NotImplementedError where
    its printer has no form for an expression)."""
    head = "# egotrack generated kernels; do not edit\n# SPEC " + json.dumps({k.name: _spec(k) for k in kernels}) + "\n"
    return (numpy_module if backend == "numpy" else numba_module)(kernels, head)


def _loadable(text: str, key: str, backend: str) -> CodeType:
    """*text*'s code, compiled as :func:`_source` says; raise unless it is a kernel module: its
    spec reads and it compiles (a cache entry that verifies but fails this is rebuilt)."""
    spec = _read_spec(text)
    filename, offset = _source(key, backend)
    code = compile("\n" * offset + text, filename, "exec", dont_inherit=True)
    missing = set(spec) - set(code.co_names)
    if missing:
        raise ValueError(f"kernels {sorted(missing)} are not defined")
    return code


def _module_name(key: str) -> str:
    """The numba backend's module of the kernels of *key* (its file: this name + ".py")."""
    return KERNEL_MODULE_PREFIX + key.replace("-", "_")


def _source(key: str, backend: str) -> tuple[str, int]:
    """The file name the kernels' code is compiled under, and the lines before their text there:
    the numba backend's module file in the cache folder, below its verification header (numba's
    on-disk cache keys on the file and on the functions' line numbers in it), else a name of its
    own and none."""
    folder = cache_dir() if backend == "numba" else None
    if folder is None:
        return f"<egotrack kernels {key}>", 0
    return str(folder / f"{_module_name(key)}.py"), HEADER_LINES


def _read_spec(text: str) -> dict:
    for line in text.splitlines()[:3]:
        if line.startswith("# SPEC "):
            return json.loads(line[len("# SPEC "):])
    raise ValueError("no SPEC line")


_LOADED: dict[tuple[str, str], KernelSet] = {}
#: Seconds spent compiling (or loading from numba's cache) per (key, kernel name, backend).
LOAD_SECONDS: dict[tuple[str, str, str], float] = {}


class KernelSet(Mapping):
    """The kernels of one cache entry, compiled on first access (``kernels["step"]``).

    With numba, each kernel is compiled (or loaded from numba's cache) only when first used, so
    a model costs only the functions a program calls. ``spec`` describes every kernel's inputs
    and outputs."""

    def __init__(self, key: str, backend: str, text: str, code: CodeType | None = None):
        self.key, self.backend, self.text = key, backend, text
        self.spec = _read_spec(text)
        self._fns: dict[str, Callable] = {}
        self._module = None
        self._code = code  # the text compiled when it was checked (as _source(key, backend) says), if it was

    def __getitem__(self, name: str) -> Callable:
        fn = self._fns.get(name)
        if fn is None:
            if name not in self.spec:
                raise KeyError(name)
            t0 = time.perf_counter()
            fn = self._compile(name)
            LOAD_SECONDS[self.key, name, self.backend] = time.perf_counter() - t0
            self._fns[name] = fn
        return fn

    def __iter__(self):
        return iter(self.spec)

    def __len__(self) -> int:
        return len(self.spec)

    def _compile(self, name: str) -> Callable:
        if self.backend == "numpy":
            if self._module is None:
                namespace: dict[str, object] = {"numpy": np}
                code = self._code or _loadable(self.text, self.key, "numpy")
                exec(code, namespace)  # our own generated code
                self._module = namespace
            return _quiet(self._module[name])
        return _numba_kernel(self, name)


def _quiet(fn: Callable) -> Callable:
    """The NumPy form without floating-point warnings: the kernels handle NaN and inf themselves
    (the status flags), as the numba form does silently."""

    def run(*args):
        with np.errstate(all="ignore"):
            return fn(*args)

    run.__name__ = fn.__name__
    return run


def cached_kernels(key: str, build: Callable[[], Sequence[Kernel]], backend: str | None = None) -> KernelSet:
    """The kernels built by *build*, cached under *key* (memory, then disk), compiled on first use.

    *build* runs only on a cold miss; both backends' texts are stored then (the other backend's
    only where its printer has a form for every expression: the LLVM printer has none for a few
    special functions, which the NumPy backend still runs). Each kernel has the in-place signature
    ``fn(*inputs, *outputs)`` on float64 C-contiguous arrays; outputs must not alias inputs."""
    backend = backend or default_backend()
    if backend not in BACKENDS:
        raise unknown("backend", backend, BACKENDS)
    if (key, backend) in _LOADED:
        return _LOADED[key, backend]
    built: list[Sequence[Kernel]] = []

    def build_all(which: str) -> str:
        if not built:
            built.append(build())
        return _text(built[0], which)

    codes: list[CodeType] = []  # an entry read from the cache is compiled once, to check it, and run as compiled
    text = cached_text(key, f".{backend}.py", lambda: build_all(backend),
                       check=lambda t: codes.append(_loadable(t, key, backend)))
    if built:  # built now: store the other backend's text too, so switching never rebuilds
        other = "numpy" if backend == "numba" else "numba"
        with contextlib.suppress(NotImplementedError):  # that printer cannot: it says so if ever asked
            cached_text(key, f".{other}.py", lambda: build_all(other))
    kernels = KernelSet(key, backend, text, codes[0] if codes else None)
    _LOADED[key, backend] = kernels
    return kernels


_INPUT_NDIM = {"rows": 2, "vector": 1, "matrix": 3, "shared_rows": 1, "shared_matrix": 2}


def _numba_type(ndim: int, readonly: bool):
    """float64, C-contiguous; inputs read-only (mutable arrays convert to that type, and the
    filter's own estimates are read-only), outputs writable."""
    from numba import types

    return types.Array(types.float64, ndim, "C", readonly=readonly)


def _signature(spec: dict):
    import numba

    types = [_numba_type(_INPUT_NDIM[kind], True) for _, kind, _ in spec["inputs"]]
    types += [_numba_type(len(shape) + 1, False) for _, shape in spec["outputs"]]
    return (numba.int64 if spec.get("counts") else numba.void)(*types)


def _numba_module(ks: KernelSet):
    """The kernels' module, imported from its file in the cache folder (numba's on-disk cache
    keys on the file)."""
    if ks._module is not None:
        return ks._module
    folder = cache_dir()
    name = _module_name(ks.key)
    path = folder / f"{name}.py" if folder is not None else None
    stored = path is not None and (read_verified(path) == ks.text or write_verified(path, ks.text))
    if not stored:  # no cache folder, or its name blocked: a module for this process only
        path = Path(tempfile.mkdtemp(prefix="egotrack-numba-")) / f"{name}.py"
        path.write_text(ks.text, encoding="utf-8")
    mspec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(mspec)
    sys.modules[name] = module  # numba's on-disk cache finds the module by name
    if ks._code is not None and ks._code.co_filename == str(path):  # compiled from this very file's text
        exec(ks._code, module.__dict__)
    else:
        mspec.loader.exec_module(module)
    module._egotrack_path = path
    ks._module = module
    return module


def _numba_kernel(ks: KernelSet, name: str) -> Callable:
    """The compiled kernel *name*: numba's cached machine code, checked against the hashes
    recorded when it was written (:mod:`egotrack._jit`: removed with a warning, and the kernel
    compiled again, where it does not match or cannot be loaded), or a fresh compilation."""
    from .._jit import cached_njit

    return cached_njit(_signature(ks.spec[name]), getattr(_numba_module(ks), name), error_model="python")


def entry_point(fn: Callable) -> Callable:
    """*fn* (a compiled kernel of :func:`cached_kernels`) as its one compiled overload's entry
    point, called past numba's type dispatch (0.54 µs of the WNJ step's 1.24 µs kernel call at
    N = 1, measured); a NumPy-backend kernel as it is. Only for callers whose arrays are all
    their own: float64 ndarrays of the kernel's dimensions, outputs writable. The kernel checks
    shapes and strides itself (:func:`egotrack.codegen.llvm.linked`), but unboxing checks neither
    the dtype (an int64 array would be read as doubles) nor the number of dimensions (extra ones
    overrun numba's array structure) nor that an output is writable, which the dispatcher did."""
    overloads = getattr(fn, "overloads", None)
    if not overloads:
        return fn
    (compiled,) = overloads.values()
    return compiled.entry_point


def cached_functions(key: str, build: Callable[[], Sequence[Kernel]], names: Sequence[str],
                     backend: str | None = None) -> dict[str, Callable]:
    """The kernels *names* of :func:`cached_kernels`, each wrapped to allocate its outputs:
    ``fn(*inputs) -> tuple of (N, ...) arrays`` (inputs converted to C-contiguous float64),
    compiled on first call."""
    kernels = cached_kernels(key, build, backend)
    return {name: _allocating(kernels, name) for name in names}


def track_rows(a) -> np.ndarray:
    """A per-track kernel input as C-contiguous float64; an array that repeats one row for every
    track (a broadcast view: one ego estimate, or one covariance, for all targets) as that row
    alone, which the kernels read in place for every track instead of a copy per track."""
    a = np.asarray(a)
    if a.ndim and a.shape[0] > 1 and a.strides[0] == 0 and a.size:  # (an empty array has zero strides too)
        a = a[:1]
    return np.ascontiguousarray(a, dtype=float)


def _allocating(kernels: KernelSet, name: str) -> Callable:
    spec = kernels.spec[name]
    kinds = [kind for _, kind, _ in spec["inputs"]]
    tracked = [i for i, kind in enumerate(kinds) if kind in ("rows", "vector", "matrix")]
    shapes = [tuple(shape) for _, shape in spec["outputs"]]
    compiled: list[Callable] = []

    def run(*args):
        if not compiled:
            compiled.append(kernels[name])
        # n from the arguments as given: a broadcast view has its n rows, passed as its one row
        n = next((m for m in (np.shape(args[i])[0] for i in tracked) if m != 1), 1)
        arrays = [track_rows(a) if k in tracked else np.ascontiguousarray(a, dtype=float) for k, a in enumerate(args)]
        outs = [np.empty((n, *shape)) for shape in shapes]
        compiled[0](*arrays, *outs)
        return tuple(outs)

    run.__name__ = name
    return run


__all__ = ["BACKENDS", "KernelCacheWarning", "KernelSet", "cached_functions", "cached_kernels", "default_backend",
           "kernel", "track_rows"]
