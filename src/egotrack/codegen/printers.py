"""The NumPy printer of the kernel IR (:mod:`egotrack.codegen.ir`): the statements as NumPy code
over structure-of-arrays (one (N,) array per scalar), the backend that needs no compiler. The
compiled backend prints the same IR as LLVM instructions (:mod:`egotrack.codegen.llvm`).

Both give ``<name>(<inputs>, <outputs>)``: the caller allocates the outputs (float64,
C-contiguous) and the kernel fills them; nothing else differs between the backends, so they
compute the same numbers up to the order of floating-point operations (fused multiply-adds in
the compiled form; the tests compare them to 1e-10).
"""

from __future__ import annotations

from sympy.printing.numpy import NumPyPrinter

from .ir import Finite, Kernel, Positive, Select, Wrap, read_entries


def square_root(exp) -> int:
    """1 for an exponent of 1/2, -1 for -1/2 (Rational or Float: SymPy's Float(0.5) != S.Half),
    else 0: the powers both printers compute as square roots."""
    if exp.is_Number and (exp.is_Rational or exp.is_Float) and abs(float(exp)) == 0.5:
        return 1 if exp > 0 else -1
    return 0


class NumPyArrayPrinter(NumPyPrinter):
    """Expressions over (N,) arrays (and shared scalars)."""

    def __init__(self):
        # order "none": terms and factors in SymPy's argument order, as the LLVM printer takes
        # them; sorting them for print was half of the printer's time
        super().__init__({"fully_qualified_modules": True, "inline": True, "allow_unknown_functions": False,
                          "order": "none"})

    def _print_Float(self, expr) -> str:
        value = float(expr)
        if value != value:
            return "numpy.nan"
        if value in (float("inf"), float("-inf")):
            return f"{'-' if value < 0 else ''}numpy.inf"
        return repr(value)

    def _print_Pow(self, expr, rational=False) -> str:
        """Small integer powers as products (no pow call), square roots as sqrt (the LLVM
        printer, :mod:`egotrack.codegen.llvm`, makes the same choices)."""
        base, exp = expr.args
        b = self.parenthesize(base, 100)
        if exp.is_Integer and 2 <= int(exp) <= 4:
            return "(" + "*".join([b] * int(exp)) + ")"
        if exp.is_Integer and -4 <= int(exp) <= -1:
            return "(1.0/(" + "*".join([b] * -int(exp)) + "))"
        if square_root(exp) == 1:
            return f"numpy.sqrt({self._print(base)})"
        if square_root(exp) == -1:
            return f"(1.0/numpy.sqrt({self._print(base)}))"
        if exp.is_negative:  # 1/(x**p): a zero base gives inf, as in the compiled form
            return f"(1.0/({b}**({self._print(-exp)})))"
        return f"({b}**({self._print(exp)}))"  # the exponent parenthesised: x**(3/2), not (x**3)/2

    def _print_Min(self, expr) -> str:  # SymPy's form needs functools; NumPy's NaN-propagating minimum
        return self._fold("numpy.minimum", expr.args)

    def _print_Max(self, expr) -> str:
        return self._fold("numpy.maximum", expr.args)

    def _print_And(self, expr) -> str:  # SymPy's logical_and.reduce of a tuple fails on (1,) and (N,) arrays
        return self._fold("numpy.logical_and", expr.args)

    def _print_Or(self, expr) -> str:
        return self._fold("numpy.logical_or", expr.args)

    def _fold(self, fn: str, args) -> str:
        out = self._print(args[0])
        for a in args[1:]:
            out = f"{fn}({out}, {self._print(a)})"
        return out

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


def arguments(kernel: Kernel) -> list[str]:
    """The kernel's parameters: its inputs' names, then its outputs'."""
    return [i.name for i in kernel.inputs] + [o.name for o in kernel.outputs]


def _reads(kernel: Kernel) -> tuple[list[str], list[str]]:
    """(shared reads, per-track reads) as assignment lines: each per-track input is first copied
    into a transposed, contiguous (k, N) block, so that every entry is a contiguous (N,) row."""
    shared, tracked = [], []
    for inp, entries in read_entries(kernel):
        if inp.kind in ("rows", "matrix"):
            width = inp.width * inp.width
            flat = inp.name if inp.kind == "rows" else f"{inp.name}.reshape({inp.name}.shape[0], {width})"
            tracked.append(f"_{inp.name}T = numpy.ascontiguousarray({flat}.T)")
            tracked += [f"{sym} = _{inp.name}T[{pos}]" for pos, sym in entries]
        elif inp.kind == "vector":
            tracked += [f"{sym} = {inp.name}" for _, sym in entries]
        elif inp.kind == "shared_rows":
            shared += [f"{sym} = {inp.name}[{pos}]" for pos, sym in entries]
        else:
            shared += [f"{sym} = {inp.name}[{pos // inp.width}, {pos % inp.width}]" for pos, sym in entries]
    return shared, tracked


def _entry_writes(out, entries, fmt) -> list[str]:
    """Assignments of *entries* into output *out*; ``fmt(e)`` prints an entry."""
    if len(out.shape) == 0:
        return [f"{out.name}[:] = {fmt(entries[0])}"]
    if len(out.shape) == 1:
        return [f"{out.name}[:, {j}] = {fmt(e)}" for j, e in enumerate(entries)]
    lines = []
    rows, cols = out.shape
    for i in range(rows):
        for j in range(cols):
            if out.symmetric and j < i:
                continue
            lines.append(f"{out.name}[:, {i}, {j}] = {fmt(entries[i * cols + j])}")
            if out.symmetric and j > i:  # the mirror: a copy of the entry written
                lines.append(f"{out.name}[:, {j}, {i}] = {out.name}[:, {i}, {j}]")
    return lines


def _writes(kernel: Kernel, printer) -> list[str]:
    """Every output: unconditional ones, then per flag the entries (where the flag holds for
    every track, no dropouts: no ``where`` at all) or a ``where`` per entry."""
    lines = []
    for out in kernel.outputs:
        if out.when is None:
            lines += _entry_writes(out, out.entries, printer.doprint)
    for flag in dict.fromkeys(o.when for o in kernel.outputs if o.when is not None):
        outs = [o for o in kernel.outputs if o.when == flag]
        lines.append(f"if numpy.all({printer.doprint(flag)} != 0):")
        for o in outs:
            lines += ["    " + ln for ln in _entry_writes(o, o.entries, printer.doprint)]
        lines.append("else:")
        for o in outs:
            pairs = list(zip(o.entries, o.otherwise, strict=True))
            lines += ["    " + ln for ln in _entry_writes(o, pairs, lambda pr, f=flag: printer.doprint(Select(f, *pr)))]
    return lines


def numpy_source(kernel: Kernel) -> str:
    """The kernel as NumPy code: every scalar is an (N,) array (shared inputs stay scalars)."""
    printer = NumPyArrayPrinter()
    shared, tracked = _reads(kernel)
    lines = [f"def {kernel.name}({', '.join(arguments(kernel))}):"]
    lines += ["    " + ln for ln in shared + tracked]
    lines += [f"    {s} = {printer.doprint(e)}" for s, e in kernel.statements]
    lines += ["    " + ln for ln in _writes(kernel, printer)]
    if kernel.counted is not None:  # over the first output's n tracks (an input may have one row for all)
        lines.append(f"    return int(numpy.count_nonzero(numpy.broadcast_to({printer.doprint(kernel.counted)}, "
                     f"{kernel.outputs[0].name}.shape[:1])))")
    return "\n".join(lines) + "\n"


def numpy_module(kernels, head: str = "") -> str:
    """A module text defining every kernel in NumPy form."""
    return head + "import numpy\n\n\n" + "\n\n".join(numpy_source(k) for k in kernels)


__all__ = ["arguments", "numpy_module", "numpy_source", "square_root"]
