"""The intermediate representation every generated kernel is made of: one list of scalar
assignments over named per-track inputs, printed by :mod:`egotrack.codegen.printers` (NumPy) and
:mod:`egotrack.codegen.llvm` (LLVM IR, the compiled backend).

A :class:`Kernel` has

* inputs — arrays with a leading track axis N (``rows``: (N, k); ``vector``: (N,);
  ``matrix``: (N, k, k)) or shared by every track (``shared_rows``: (k,), ``shared_matrix``:
  (k, k)); each entry is a SymPy symbol the statements use (:meth:`KernelBuilder.input`);
* statements — ``(symbol, expression)`` pairs in order, every expression a scalar of earlier
  symbols and inputs (no loops, no arrays);
* outputs — arrays of shape (N, ...) whose entries are symbols or numbers, symmetric outputs
  written once per pair;
* optionally a counted expression: the kernel then returns how many tracks it is nonzero for
  (the filters' status: the caller learns in the return value whether anything failed).

Expressions may use, besides SymPy's elementary functions, the few functions below, which each
printer maps to its own scalar or array form: :class:`Select` (``a if c else b``),
:class:`Wrap` (an angle to (-pi, pi]), :class:`Positive` (1.0 if x > 0 else 0.0) and
:class:`Finite` (1.0 if x is finite else 0.0). One IR and two printers mean one set of numbers:
the NumPy printer vectorises each statement over the track axis (structure of arrays), the LLVM
printer loops over tracks.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import sympy as sp


class Select(sp.Function):
    """``Select(c, a, b)``: a where c != 0, else b (c is a 0/1 flag or a mask)."""

    nargs = 3

    @classmethod
    def eval(cls, c, a, b):
        if c.is_Number:
            return a if c != 0 else b
        if a == b:
            return a
        return None


class Wrap(sp.Function):
    """An angle wrapped to (-pi, pi] (egotrack.geometry.wrap_angle)."""

    nargs = 1


class Positive(sp.Function):
    """1.0 where the argument is > 0 (and not NaN), else 0.0."""

    nargs = 1


class Finite(sp.Function):
    """1.0 where the argument is finite, else 0.0."""

    nargs = 1


INPUT_KINDS = ("rows", "vector", "matrix", "shared_rows", "shared_matrix")


@dataclass(frozen=True)
class Input:
    """An input array: its name, kind, width k and the symbols of its entries (row-major; a
    symmetric matrix may reuse the symbol of (i, j) for (j, i))."""

    name: str
    kind: str
    width: int
    symbols: tuple

    def entry(self, i: int, j: int | None = None) -> sp.Symbol:
        return self.symbols[i if j is None else i * self.width + j]


@dataclass(frozen=True)
class Output:
    """An output array: name, shape after the track axis, and its entries (row-major) as
    symbols or numbers; ``symmetric`` (for (k, k)) means entry (i, j) is (j, i) mirrored and only
    i <= j is computed. With ``when`` (a flag symbol), the entries are written where the flag is
    not 0 and ``otherwise`` (the same shape) elsewhere (a select per entry in both printers)."""

    name: str
    shape: tuple[int, ...]
    entries: tuple
    symmetric: bool = False
    when: sp.Symbol | None = None
    otherwise: tuple | None = None


@dataclass
class Kernel:
    """A named kernel: inputs, statements, outputs (see the module docstring)."""

    name: str
    inputs: list[Input] = field(default_factory=list)
    statements: list[tuple[sp.Symbol, sp.Expr]] = field(default_factory=list)
    outputs: list[Output] = field(default_factory=list)
    #: The kernel returns the number of tracks for which this expression is nonzero (None: nothing).
    counted: sp.Expr | None = None

    def size(self) -> int:
        return len(self.statements)


class KernelBuilder:
    """Builds a :class:`Kernel` statement by statement.

    ``let(expr)`` returns a symbol bound to *expr* (or *expr* itself when it is a number or a
    symbol: nothing to compute), so that matrix algebra written with SymPy matrices of such
    symbols keeps its structural zeros and ones and never repeats a computation."""

    def __init__(self, name: str):
        self.kernel = Kernel(name)
        self._count = 0
        self._names: set[str] = set()

    # -- inputs ---------------------------------------------------------------------------

    def input(self, name: str, kind: str, width: int = 1, *, symmetric: bool = False) -> Input:
        """Declare an input; returns it (its ``symbols`` are what statements use)."""
        if kind not in INPUT_KINDS:
            raise ValueError(f"input kind {kind!r}: expected one of {INPUT_KINDS}")
        if name in self._names:
            raise ValueError(f"input {name!r} declared twice")
        self._names.add(name)
        if kind == "vector":
            syms = (sp.Symbol(f"{name}_v", real=True),)
        elif kind in ("rows", "shared_rows"):
            syms = tuple(sp.Symbol(f"{name}_{j}", real=True) for j in range(width))
        else:
            syms = tuple(sp.Symbol(f"{name}_{min(i, j)}_{max(i, j)}" if symmetric else f"{name}_{i}_{j}", real=True)
                         for i in range(width) for j in range(width))
        inp = Input(name, kind, width, syms)
        self.kernel.inputs.append(inp)
        return inp

    def input_matrix(self, inp: Input) -> sp.Matrix:
        """A (k, k) input as a SymPy matrix of its symbols."""
        return sp.Matrix(inp.width, inp.width, list(inp.symbols))

    # -- statements -----------------------------------------------------------------------

    def let(self, expr, prefix: str = "t") -> sp.Expr:
        """Bind *expr* to a fresh symbol (numbers and symbols are returned unchanged)."""
        expr = sp.sympify(expr)
        if expr.is_Number or expr.is_Symbol:
            return expr
        self._count += 1
        sym = sp.Symbol(f"_{prefix}{self._count}", real=True)
        self.kernel.statements.append((sym, expr))
        return sym

    def let_matrix(self, m: sp.Matrix, prefix: str, *, symmetric: bool = False) -> sp.Matrix:
        """Bind every entry of *m* (for a symmetric one the upper triangle, mirrored)."""
        rows, cols = m.shape
        out = sp.zeros(rows, cols)
        for i in range(rows):
            for j in range(cols):
                if symmetric and j < i:
                    out[i, j] = out[j, i]
                else:
                    out[i, j] = self.let(m[i, j], prefix)
        return out

    def cse(self, exprs: Sequence[sp.Expr], prefix: str) -> list[sp.Expr]:
        """Common-subexpression elimination over *exprs* together: the shared parts become
        statements; returns the reduced expressions (not yet bound)."""
        replacements, reduced = sp.cse(list(exprs), symbols=sp.numbered_symbols(f"_{prefix}c"), order="none")
        rename = {}
        for s, e in replacements:
            sym = self.let(e.xreplace(rename), prefix)
            rename[s] = sym
        return [e.xreplace(rename) for e in reduced]

    def output(self, name: str, entries: Iterable, shape: tuple[int, ...], *, symmetric: bool = False,
               when: sp.Symbol | None = None, otherwise: Iterable | None = None) -> None:
        alt = None if otherwise is None else tuple(sp.sympify(e) for e in otherwise)
        self.kernel.outputs.append(Output(name, shape, tuple(sp.sympify(e) for e in entries), symmetric, when, alt))

    def output_matrix(self, name: str, m: sp.Matrix, *, symmetric: bool = False, when: sp.Symbol | None = None,
                      otherwise: sp.Matrix | None = None) -> None:
        self.output(name, list(m), m.shape, symmetric=symmetric, when=when,
                    otherwise=None if otherwise is None else list(otherwise))

    def count(self, expr) -> None:
        """Make the kernel return the number of tracks for which *expr* is nonzero."""
        self.kernel.counted = sp.sympify(expr)

    def build(self) -> Kernel:
        used = used_symbols(self.kernel)
        known = {s for inp in self.kernel.inputs for s in inp.symbols} | {s for s, _ in self.kernel.statements}
        unknown = used - known
        if unknown:
            raise ValueError(f"kernel {self.kernel.name}: expressions use symbols that are not inputs: "
                             f"{sorted(map(str, unknown))[:10]}")
        return self.kernel


def used_symbols(kernel: Kernel) -> set[sp.Symbol]:
    """Every symbol the kernel's statements, outputs and count use."""
    used = set() if kernel.counted is None else set(kernel.counted.free_symbols)
    for _, e in kernel.statements:
        used |= e.free_symbols
    for o in kernel.outputs:
        for e in (*o.entries, *(o.otherwise or ()), *((o.when,) if o.when is not None else ())):
            used |= e.free_symbols
    return used


def read_entries(kernel: Kernel) -> list[tuple[Input, list[tuple[int, sp.Symbol]]]]:
    """Per input, the (position, symbol) of each entry the kernel uses, each symbol once (a
    symmetric matrix names (i, j) and (j, i) alike: read at its first position)."""
    used = used_symbols(kernel)
    seen, reads = set(), []
    for inp in kernel.inputs:
        entries = []
        for pos, sym in enumerate(inp.symbols):
            if sym not in seen and sym in used:
                seen.add(sym)
                entries.append((pos, sym))
        if entries:
            reads.append((inp, entries))
    return reads


__all__ = ["Finite", "Input", "Kernel", "KernelBuilder", "Output", "Positive", "Select", "Wrap",
           "read_entries", "used_symbols"]
