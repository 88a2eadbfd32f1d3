"""Printers of the kernel IR (:mod:`egotrack.codegen.ir`): the same statements as NumPy code over
structure-of-arrays (one (N,) array per scalar) or as a numba per-track loop.

Both print ``def <name>(<inputs>, <outputs>)``: the caller allocates the outputs (float64,
C-contiguous) and the kernel fills them; nothing else differs between the backends, so they
compute the same numbers up to the order of floating-point operations inside library calls
(the tests compare them to 1e-10).
"""

from __future__ import annotations

import sympy as sp
from sympy.printing.numpy import NumPyPrinter
from sympy.printing.pycode import PythonCodePrinter

from .ir import Finite, Kernel, Positive, Select, Wrap


def _pow(printer, expr: sp.Pow) -> str:
    """Small integer powers as products (no pow call), square roots as sqrt."""
    base, exp = expr.args
    b = printer.parenthesize(base, 100)
    if exp.is_Integer and 2 <= int(exp) <= 4:
        return "(" + "*".join([b] * int(exp)) + ")"
    if exp.is_Integer and -4 <= int(exp) <= -1:
        return "(1.0/(" + "*".join([b] * -int(exp)) + "))"
    if exp == sp.S.Half:
        return f"{printer._sqrt}({printer._print(base)})"
    if exp == -sp.S.Half:
        return f"(1.0/{printer._sqrt}({printer._print(base)}))"
    if exp.is_negative:  # 1/(x**p): a zero base gives inf in both backends (numba's ** raises there)
        return f"(1.0/({b}**({printer._print(-exp)})))"
    return f"({b}**({printer._print(exp)}))"  # the exponent parenthesised: x**(3/2), not (x**3)/2


def _float(value: float, module: str) -> str:
    if value != value:
        return f"{module}.nan"
    if value in (float("inf"), float("-inf")):
        return f"{'-' if value < 0 else ''}{module}.inf"
    return repr(value)


class NumPyArrayPrinter(NumPyPrinter):
    """Expressions over (N,) arrays (and shared scalars)."""

    _sqrt = "numpy.sqrt"

    def __init__(self):
        super().__init__({"fully_qualified_modules": True, "inline": True, "allow_unknown_functions": False})

    def _print_Float(self, expr) -> str:
        return _float(float(expr), "numpy")

    def _print_Pow(self, expr, rational=False) -> str:
        return _pow(self, expr)

    def _print_Select(self, expr: Select) -> str:
        c, a, b = (self._print(x) for x in expr.args)
        return f"numpy.where({c} != 0, {a}, {b})"

    def _print_Wrap(self, expr: Wrap) -> str:
        a = self._print(expr.args[0])
        return f"(numpy.pi - numpy.mod(numpy.pi - ({a}), 2.0*numpy.pi))"

    def _print_Positive(self, expr: Positive) -> str:
        return f"numpy.where(({self._print(expr.args[0])}) > 0, 1.0, 0.0)"

    def _print_Finite(self, expr: Finite) -> str:
        return f"numpy.where(numpy.isfinite({self._print(expr.args[0])}), 1.0, 0.0)"


class ScalarPrinter(PythonCodePrinter):
    """Expressions over floats with the math module (numba compiles them)."""

    _sqrt = "math.sqrt"

    def __init__(self):
        super().__init__({"fully_qualified_modules": True, "inline": True, "allow_unknown_functions": False})

    def _print_Float(self, expr) -> str:
        return _float(float(expr), "math")

    def _print_Pow(self, expr, rational=False) -> str:
        return _pow(self, expr)

    def _print_Select(self, expr: Select) -> str:
        c, a, b = (self._print(x) for x in expr.args)
        return f"(({a}) if ({c}) != 0.0 else ({b}))"

    def _print_Wrap(self, expr: Wrap) -> str:
        return f"_wrap({self._print(expr.args[0])})"

    def _print_Positive(self, expr: Positive) -> str:
        return f"(1.0 if ({self._print(expr.args[0])}) > 0.0 else 0.0)"

    def _print_Finite(self, expr: Finite) -> str:
        return f"(1.0 if math.isfinite({self._print(expr.args[0])}) else 0.0)"

    def _print_NaN(self, expr) -> str:
        return "math.nan"


def _arguments(kernel: Kernel) -> list[str]:
    return [i.name for i in kernel.inputs] + [o.name for o in kernel.outputs]


def _first_tracked(kernel: Kernel) -> str:
    for i in kernel.inputs:
        if i.kind in ("rows", "vector", "matrix"):
            return i.name
    raise ValueError(f"kernel {kernel.name}: no per-track input to take N from")


def _reads(kernel: Kernel, index: str, used: set[str]) -> tuple[list[str], list[str]]:
    """(shared reads, per-track reads) as assignment lines; *index* is the track subscript, or
    ":" for the array form, which first copies each per-track input into a transposed,
    contiguous (k, N) block (so that every entry is a contiguous (N,) row)."""
    shared, tracked, seen = [], [], set()
    for inp in kernel.inputs:
        entries = []
        for pos, sym in enumerate(inp.symbols):  # a symmetric matrix names (i, j) and (j, i) alike: read once
            if sym not in seen and str(sym) in used:
                seen.add(sym)
                entries.append((pos, sym))
        if not entries:
            continue
        if index == ":" and inp.kind in ("rows", "matrix"):
            width = inp.width * inp.width
            flat = inp.name if inp.kind == "rows" else f"{inp.name}.reshape({inp.name}.shape[0], {width})"
            tracked.append(f"_{inp.name}T = numpy.ascontiguousarray({flat}.T)")
            tracked += [f"{sym} = _{inp.name}T[{pos}]" for pos, sym in entries]
            continue
        for pos, sym in entries:
            if inp.kind == "vector":
                tracked.append(f"{sym} = {inp.name}[{index}]")
            elif inp.kind == "rows":
                tracked.append(f"{sym} = {inp.name}[{index}, {pos}]")
            elif inp.kind == "matrix":
                tracked.append(f"{sym} = {inp.name}[{index}, {pos // inp.width}, {pos % inp.width}]")
            elif inp.kind == "shared_rows":
                shared.append(f"{sym} = {inp.name}[{pos}]")
            else:
                shared.append(f"{sym} = {inp.name}[{pos // inp.width}, {pos % inp.width}]")
    return shared, tracked


def _used(kernel: Kernel) -> set:
    used = set()
    for _, e in kernel.statements:
        used |= e.free_symbols
    for o in kernel.outputs:
        for e in (*o.entries, *(o.otherwise or ()), *((o.when,) if o.when is not None else ())):
            used |= e.free_symbols
    return used


def _entry_writes(out, entries, index: str, fmt) -> list[str]:
    """Assignments of *entries* into output *out*; ``fmt(e)`` prints an entry."""
    lines = []
    if len(out.shape) == 0:
        return [f"{out.name}[{index}] = {fmt(entries[0])}"]
    if len(out.shape) == 1:
        return [f"{out.name}[{index}, {j}] = {fmt(e)}" for j, e in enumerate(entries)]
    rows, cols = out.shape
    for i in range(rows):
        for j in range(cols):
            if out.symmetric and j < i:
                continue
            value = fmt(entries[i * cols + j])
            lines.append(f"{out.name}[{index}, {i}, {j}] = {value}")
            if out.symmetric and j > i:  # the mirror: the scalar again, or (arrays) a copy of the entry written
                mirror = f"{out.name}[{index}, {i}, {j}]" if index == ":" else value
                lines.append(f"{out.name}[{index}, {j}, {i}] = {mirror}")
    return lines


def _writes(kernel: Kernel, index: str, printer) -> list[str]:
    """Every output: unconditional ones, then one if/else block per flag (scalar printers) or a
    ``where`` per entry (array printers, ``index == ":"``)."""
    lines = []
    for out in kernel.outputs:
        if out.when is None:
            lines += _entry_writes(out, out.entries, index, printer.doprint)
    flags = list(dict.fromkeys(o.when for o in kernel.outputs if o.when is not None))
    for flag in flags:
        outs = [o for o in kernel.outputs if o.when == flag]
        if index == ":":  # where the flag holds for every track (no dropouts), no where() at all
            lines.append(f"if numpy.all({printer.doprint(flag)} != 0):")
            for o in outs:
                lines += ["    " + ln for ln in _entry_writes(o, o.entries, index, printer.doprint)]
            lines.append("else:")
            for o in outs:
                pairs = list(zip(o.entries, o.otherwise, strict=True))
                lines += ["    " + ln for ln in _entry_writes(o, pairs, index,
                                                               lambda pr, f=flag: printer.doprint(Select(f, *pr)))]
            continue
        lines.append(f"if {printer.doprint(flag)} != 0.0:")
        for o in outs:
            lines += ["    " + ln for ln in _entry_writes(o, o.entries, index, printer.doprint)]
        lines.append("else:")
        for o in outs:
            lines += ["    " + ln for ln in _entry_writes(o, o.otherwise, index, printer.doprint)]
    return lines


def numpy_source(kernel: Kernel) -> str:
    """The kernel as NumPy code: every scalar is an (N,) array (shared inputs stay scalars)."""
    printer = NumPyArrayPrinter()
    used = {str(s) for s in _used(kernel)}
    shared, tracked = _reads(kernel, ":", used)
    lines = [f"def {kernel.name}({', '.join(_arguments(kernel))}):"]
    lines += ["    " + ln for ln in shared + tracked]
    lines += [f"    {s} = {printer.doprint(e)}" for s, e in kernel.statements]
    lines += ["    " + ln for ln in _writes(kernel, ":", printer)]
    if kernel.counted is not None:
        lines.append(f"    return int(numpy.count_nonzero(numpy.broadcast_to({printer.doprint(kernel.counted)}, "
                     f"{_first_tracked(kernel)}.shape[:1])))")
    return "\n".join(lines) + "\n"


_NUMBA_HEADER = '''import math


def _wrap(a):
    return math.pi - ((math.pi - a) % (2.0 * math.pi))
'''


def numba_source(kernel: Kernel) -> str:
    """The kernel as a per-track loop of scalar statements (it uses ``math`` and ``_wrap``, which
    :func:`numba_module` provides)."""
    printer = ScalarPrinter()
    used = {str(s) for s in _used(kernel)}
    shared, tracked = _reads(kernel, "_i", used)
    lines = [f"def {kernel.name}({', '.join(_arguments(kernel))}):"]
    lines += ["    " + ln for ln in shared]
    if kernel.counted is not None:
        lines.append("    _counted = 0")
    lines.append(f"    for _i in range({_first_tracked(kernel)}.shape[0]):")
    body = list(tracked)
    body += [f"{s} = {printer.doprint(e)}" for s, e in kernel.statements]
    body += _writes(kernel, "_i", printer)
    if kernel.counted is not None:
        body += [f"if ({printer.doprint(kernel.counted)}) != 0.0:", "    _counted += 1"]
    lines += ["        " + ln for ln in body]
    if kernel.counted is not None:
        lines.append("    return _counted")
    return "\n".join(lines) + "\n"


def numpy_module(kernels, head: str = "") -> str:
    """A module text defining every kernel in NumPy form."""
    return head + "import numpy\n\n\n" + "\n\n".join(numpy_source(k) for k in kernels)


def numba_module(kernels, head: str = "") -> str:
    """A module text defining ``_wrap`` and every kernel as a per-track loop (the caller jits
    ``_wrap`` first, then each kernel)."""
    return head + _NUMBA_HEADER + "\n\n" + "\n\n".join(numba_source(k) for k in kernels)


__all__ = ["numba_module", "numba_source", "numpy_module", "numpy_source"]
