"""SymPy -> batched NumPy code generation: the one place that compiles anything.

:func:`generate` takes named input groups (each a list of symbols, passed at run time as an
``(N, k)`` array, or a single symbol passed as an ``(N,)`` array) and named matrix outputs,
runs common-subexpression elimination over all outputs together, and prints a plain Python
function over NumPy arrays whose every operation is vectorised over the batch axis N.
:func:`compile_source` turns that text into a callable. The text is what gets cached on disk
(``egotrack.cache``), so a warm start never touches SymPy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import sympy as sp
from sympy.printing.numpy import NumPyPrinter

from .cache import cached_text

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


_LOADED: dict[str, dict[str, object]] = {}


def cached_functions(key: str, build: Callable[[], str], names: Sequence[str]) -> dict[str, object]:
    """The functions *names* of the generated source cached under *key* (memory, then disk).

    *build* runs only on a cold miss; it returns source text that defines every name."""
    if key not in _LOADED:
        source = cached_text(key, ".py", build)
        _LOADED[key] = {n: compile_source(source, n) for n in names} | {"__source__": source}
    return _LOADED[key]
