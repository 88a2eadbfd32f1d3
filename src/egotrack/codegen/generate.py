"""SymPy -> batched NumPy code generation: the one place that compiles anything.

:func:`generate` takes named input groups (each a list of symbols, passed at run time as an
``(N, k)`` array, or a single symbol passed as an ``(N,)`` array) and named matrix outputs,
runs common-subexpression elimination over all outputs together, and prints a plain Python
function over NumPy arrays whose every operation is vectorised over the batch axis N.
:func:`compile_source` turns that text into a callable. The text is what gets cached on disk
(``egotrack.cache``), so a warm start never touches SymPy.
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import sympy as sp
from sympy.printing.numpy import NumPyPrinter

from ..errors import ModelError, unknown
from .cache import cache_dir, cached_text

Inputs = Sequence[tuple[str, Sequence[sp.Symbol] | sp.Symbol]]
Outputs = Sequence[tuple[str, sp.Matrix]]


class _Printer(NumPyPrinter):
    def _print_Float(self, expr: sp.Float) -> str:
        return repr(float(expr))


def generate(fname: str, inputs: Inputs, outputs: Outputs) -> str:
    """Source text of ``def fname(<input names>) -> tuple of (N, rows, cols) arrays``."""
    printer = _Printer({"fully_qualified_modules": True, "inline": True, "allow_unknown_functions": False})
    rename: dict[sp.Symbol, sp.Symbol] = {}
    head: list[str] = []
    used = set().union(*(m.free_symbols for _, m in outputs)) if outputs else set()
    for gi, (arg, syms) in enumerate(inputs):
        if isinstance(syms, sp.Symbol):
            local = sp.Symbol(f"_a{gi}")
            rename[syms] = local
            if syms in used:
                head.append(f"    {local} = {arg}")
            continue
        for j, s in enumerate(syms):
            local = sp.Symbol(f"_a{gi}_{j}")
            rename[s] = local
            if s in used:
                head.append(f"    {local} = {arg}[:, {j}]")
    flat = [e.xreplace(rename) for _, m in outputs for e in m]
    unknown = set().union(*(e.free_symbols for e in flat)) - set(rename.values()) if flat else set()
    if unknown:
        raise ValueError(f"{fname}: outputs use symbols that are not inputs: {sorted(map(str, unknown))}")
    replacements, reduced = sp.cse(flat, symbols=sp.numbered_symbols("_c"), order="none")
    lines = [f"def {fname}({', '.join(a for a, _ in inputs)}):", f"    _n = {inputs[0][0]}.shape[0]", *head]
    lines += [f"    {s} = {printer.doprint(e)}" for s, e in replacements]
    k = 0
    rets = []
    for oi, (_, m) in enumerate(outputs):
        rows, cols = m.shape
        lines.append(f"    _o{oi} = numpy.zeros((_n, {rows * cols}))")
        for j in range(rows * cols):
            e = reduced[k]
            k += 1
            if e != 0:
                lines.append(f"    _o{oi}[:, {j}] = {printer.doprint(e)}")
        rets.append(f"_o{oi}.reshape(_n, {rows}, {cols})" if cols > 1 else f"_o{oi}")
    lines.append(f"    return ({', '.join(rets)},)")
    return "\n".join(lines) + "\n"


def compile_source(source: str, fname: str):
    """Compile generated source and return the function called *fname*."""
    namespace: dict[str, object] = {"numpy": np}
    exec(compile(source, f"<egotrack generated {fname}>", "exec"), namespace)
    return namespace[fname]


_LOADED: dict[tuple[str, str], dict[str, object]] = {}

#: Backends for generated code: "numpy" (vectorised over the batch; the default, always there)
#: and "numba" (the same statements in a loop over the batch, compiled by Numba when it is
#: installed: optional, opt in with ``EGOTRACK_BACKEND=numba`` or ``backend="numba"``).
BACKENDS = ("numpy", "numba")


def default_backend() -> str:
    return os.environ.get("EGOTRACK_BACKEND", "numpy") or "numpy"


def cached_functions(key: str, build: Callable[[], str], names: Sequence[str],
                     backend: str | None = None) -> dict[str, object]:
    """The functions *names* of the generated source cached under *key* (memory, then disk).

    *build* runs only on a cold miss; it returns source text that defines every name. With the
    ``numba`` backend each function is rewritten into a per-element loop (:func:`loop_source`)
    and compiled by Numba, with Numba's own on-disk cache next to the source."""
    backend = backend or default_backend()
    if backend not in BACKENDS:
        raise unknown("backend", backend, BACKENDS)
    if (key, backend) not in _LOADED:
        source = cached_text(key, ".py", build)
        if backend == "numpy":
            fns = {n: compile_source(source, n) for n in names}
        else:
            fns = {n: _numba_function(key, source, n) for n in names}
        _LOADED[key, backend] = fns | {"__source__": source}
    return _LOADED[key, backend]


_MATH = {"cos": "cos", "sin": "sin", "sqrt": "sqrt", "exp": "exp", "log": "log", "arctan2": "atan2", "tan": "tan",
         "arctan": "atan", "pi": "pi", "e": "e"}
_NUMPY_NAME = re.compile(r"\bnumpy\.(\w+)")


def _to_math(statement: str) -> str:
    def repl(m: re.Match) -> str:
        if m.group(1) not in _MATH:
            raise ValueError(f"no scalar form for numpy.{m.group(1)} in {statement!r}")
        return "math." + _MATH[m.group(1)]

    return _NUMPY_NAME.sub(repl, statement)


def loop_source(source: str, fname: str) -> tuple[str, str]:
    """Rewrite the vectorised function *fname* of :func:`generate`'s output into (kernel, wrapper):
    ``<fname>_kernel(args..., outputs...)`` computes element by element, and ``<fname>`` allocates
    the outputs, calls the kernel and returns what the vectorised function returns."""
    lines = source.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith(f"def {fname}("))
    body = []
    for ln in lines[start + 1:]:
        if not ln.startswith("    "):
            break
        body.append(ln.strip())
    args = lines[start][len(f"def {fname}("):-2]
    allocs = [b for b in body if b.startswith("_o") and "numpy.zeros" in b]
    ret = next(b for b in body if b.startswith("return "))
    outs = [b.split(" = ")[0] for b in allocs]
    loop = []
    for b in body:
        if b.startswith("_n = ") or b in allocs or b is ret:
            continue
        loop.append(_to_math(b.replace("[:, ", "[_i, ")))
    # a whole-batch input (a lone symbol passed as an (N,) array) is read element-wise
    loop = [f"{b.split(' = ')[0]} = {b.split(' = ')[1]}[_i]" if b.startswith("_a") and "[" not in b else b
            for b in loop]
    first = args.split(",")[0].strip()
    kernel = "\n".join([f"def {fname}_kernel({args}, {', '.join(outs)}):",
                        f"    for _i in range({first}.shape[0]):", *("        " + b for b in loop)])
    wrapper = "\n".join([f"def {fname}({args}):", f"    _n = {first}.shape[0]", *("    " + a for a in allocs),
                         f"    _kernel({args}, {', '.join(outs)})", f"    {ret}"])
    return "import math\n\n\n" + kernel + "\n", wrapper + "\n"


def _numba_function(key: str, source: str, fname: str):
    try:
        import numba
    except ImportError:
        raise ModelError("backend 'numba' needs numba: pip install 'egotrack[numba]'") from None
    import importlib.util
    import tempfile

    kernel_src, wrapper_src = loop_source(source, fname)
    folder = cache_dir() or Path(tempfile.mkdtemp(prefix="egotrack-numba-"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"nb_{key.replace('-', '_')}_{fname}.py"
    if not path.is_file() or path.read_text(encoding="utf-8") != kernel_src:
        path.write_text(kernel_src, encoding="utf-8")
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module  # Numba's on-disk cache finds the module by name
    spec.loader.exec_module(module)
    # error_model="numpy": 0/0 gives nan and x/0 inf, as in the NumPy backend (not ZeroDivisionError)
    kernel = numba.njit(cache=True, error_model="numpy")(getattr(module, f"{fname}_kernel"))
    namespace: dict[str, object] = {"numpy": np, "_kernel": kernel}
    exec(compile(wrapper_src, f"<egotrack numba wrapper {fname}>", "exec"), namespace)  # our own generated code
    return namespace[fname]
