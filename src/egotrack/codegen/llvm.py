"""The kernel IR (:mod:`egotrack.codegen.ir`) printed as LLVM IR, and the numba intrinsic that
links it into a numba function: the compiled backend.

Why not numba source: numba compiles Python by inferring the type of, and lowering, every
operation in Python; a fused filter step of a few thousand scalar operations took it 6–9 s
(type inference and lowering, three quarters of it, grow with the statement count), and a
study compiles some thirty kernels. Printed here as LLVM instructions directly (one per
operation, with llvmlite's IR builder), the same statements go straight to LLVM's optimiser.
numba still provides the entry point: the generated module defines, per kernel, a one-line
function that calls :func:`linked`'s intrinsic, and numba compiles that with an explicit
signature (argument checks, unboxing) and keeps it in its on-disk cache as before.

Semantics are numba's with ``error_model="numpy"`` and ``fastmath={"contract"}`` (what the
per-track loop printer it replaces compiled to): IEEE division (x/0 = inf, 0/0 = nan),
``math`` functions from LLVM's intrinsics or the C library, Python's float modulo for the angle
wrap, and the "contract" flag (fused multiply-add) on every add, subtract and multiply.

The function printed has the signature ``i64 symbol(i64 n, i64 s0, ..., double* a0, double* a1,
...)``: ``n`` tracks; per per-track input, in order, its step in entries from one track to the
next (its width, or 0 for an input of one row that every track shares: one ego estimate for all
targets, read in place instead of copied N times); one pointer per input and output in the
kernel's order (C-contiguous float64 arrays). It returns the number of tracks whose counted
expression is nonzero (0 when the kernel counts nothing).
"""

from __future__ import annotations

import functools
import hashlib
import math

import llvmlite.ir as ir
import sympy as sp

from .ir import Finite, Kernel, Positive, Select, Wrap, read_entries
from .printers import arguments, square_root

_D = ir.DoubleType()
_I64 = ir.IntType(64)
_PTR = _D.as_pointer()
#: LLVM fast-math flags of every add, subtract and multiply: only "contract" (fused multiply-add,
#: one rounding instead of two; about 11 % off the WNJ step at N = 1000, bench/filter_step.py).
#: Never "nnan" or "ninf": the kernels test their results for finiteness. "reassoc" with "nsz" was
#: measured to fold those tests away (a NaN measurement was no longer refused), and "reassoc"
#: alone gave a few per cent more at the price of sums that depend on the compiler's order.
FASTMATH = ("contract",)

#: Each input kind's shape given its width: after the track axis for the per-track kinds
#: ((N,), (N, k), (N, k, k)), the whole array for the shared ones.
_SHAPES = {"vector": lambda w: (), "rows": lambda w: (w,), "matrix": lambda w: (w, w),
           "shared_rows": lambda w: (w,), "shared_matrix": lambda w: (w, w)}
_TRACKED = ("vector", "rows", "matrix")

#: SymPy functions and the LLVM intrinsic (``llvm.<name>.f64``) or C library function they call.
_INTRINSICS = {sp.sin: "sin", sp.cos: "cos", sp.exp: "exp", sp.log: "log", sp.Abs: "fabs", sp.floor: "floor",
               sp.ceiling: "ceil"}
_LIBM = {sp.tan: "tan", sp.atan: "atan", sp.asin: "asin", sp.acos: "acos", sp.sinh: "sinh", sp.cosh: "cosh",
         sp.tanh: "tanh", sp.asinh: "asinh", sp.acosh: "acosh", sp.atanh: "atanh", sp.atan2: "atan2"}
#: Reciprocal trigonometric functions, as 1 / their reciprocal's function.
_RECIPROCAL = {sp.sec: sp.cos, sp.csc: sp.sin, sp.cot: sp.tan}
#: Comparisons (ordered: False where either side is NaN, as NumPy's; != is True there).
_COMPARISONS = {sp.StrictLessThan: "<", sp.LessThan: "<=", sp.StrictGreaterThan: ">", sp.GreaterThan: ">=",
                sp.Equality: "=="}


class _Emitter:
    """SymPy expressions to LLVM values at the builder's position, each subexpression once."""

    def __init__(self, builder: ir.IRBuilder, values: dict):
        self.b = builder
        self.values = values  # symbol or subexpression -> ir.Value
        self.module = builder.module

    def _call(self, name: str, *args: ir.Value, intrinsic: bool = True) -> ir.Value:
        if intrinsic:
            fn = self.module.declare_intrinsic(f"llvm.{name}", [_D])
        else:
            fn = self.module.globals.get(name) or ir.Function(self.module, ir.FunctionType(_D, [_D] * len(args)), name)
        return self.b.call(fn, list(args))

    def value(self, expr) -> ir.Value:
        got = self.values.get(expr)
        if got is None:
            got = self.values[expr] = self._emit(expr)
        return got

    def _product(self, factors) -> ir.Value:
        out = None
        for f in factors:
            v = self.value(f)
            out = v if out is None else self.b.fmul(out, v, flags=FASTMATH)
        return out

    def _power(self, base, e: int) -> ir.Value:
        return self._product([base] * e)

    def _emit(self, expr) -> ir.Value:
        b = self.b
        if expr.is_Number or expr.is_NumberSymbol:
            return ir.Constant(_D, float(expr))
        if expr.is_Symbol:
            raise KeyError(f"symbol {expr} is neither an input nor an earlier statement")
        if expr.is_Add:
            terms = list(expr.args)
            out = self.value(terms[0])
            for t in terms[1:]:
                coeff, rest = t.as_coeff_Mul()
                if coeff.is_negative:  # a - b, not a + (-1*b)
                    out = b.fsub(out, self.value(-coeff * rest), flags=FASTMATH)
                else:
                    out = b.fadd(out, self.value(t), flags=FASTMATH)
            return out
        if expr.is_Mul:
            coeff, rest = expr.as_coeff_Mul()
            if coeff == -1:
                return b.fneg(self.value(rest))
            num, den = [], []
            for f in sp.Mul.make_args(expr):
                if f.is_Pow and f.exp.is_Rational and f.exp.is_negative:  # as SymPy's printers do
                    den.append(sp.Pow(f.base, -f.exp))
                else:
                    num.append(f)
            top = self._product(num) if num else ir.Constant(_D, 1.0)
            return b.fdiv(top, self._product(den)) if den else top
        if expr.is_Pow:
            base, e = expr.args
            if e.is_Integer and 2 <= int(e) <= 4:
                return self._power(base, int(e))
            if e.is_Integer and -4 <= int(e) <= -1:
                return b.fdiv(ir.Constant(_D, 1.0), self._power(base, -int(e)))
            if square_root(e) == 1:
                return self._call("sqrt", self.value(base))
            if square_root(e) == -1:
                return b.fdiv(ir.Constant(_D, 1.0), self._call("sqrt", self.value(base)))
            if e.is_negative:  # 1/(x**p)
                return b.fdiv(ir.Constant(_D, 1.0), self._pow(base, -e))
            return self._pow(base, e)
        if isinstance(expr, Select):
            c, x, y = (self.value(a) for a in expr.args)
            return b.select(b.fcmp_unordered("!=", c, ir.Constant(_D, 0.0)), x, y)
        if isinstance(expr, Wrap):  # pi - ((pi - a) mod 2 pi), Python's float modulo (sign of the divisor)
            two_pi = ir.Constant(_D, 2.0 * math.pi)
            r = b.frem(b.fsub(ir.Constant(_D, math.pi), self.value(expr.args[0]), flags=FASTMATH), two_pi)
            r = b.select(b.fcmp_ordered("<", r, ir.Constant(_D, 0.0)), b.fadd(r, two_pi, flags=FASTMATH), r)
            return b.fsub(ir.Constant(_D, math.pi), r, flags=FASTMATH)
        if isinstance(expr, Positive):
            return b.select(b.fcmp_ordered(">", self.value(expr.args[0]), ir.Constant(_D, 0.0)),
                            ir.Constant(_D, 1.0), ir.Constant(_D, 0.0))
        if isinstance(expr, Finite):
            magnitude = self._call("fabs", self.value(expr.args[0]))
            return b.select(b.fcmp_ordered("<", magnitude, ir.Constant(_D, math.inf)),
                            ir.Constant(_D, 1.0), ir.Constant(_D, 0.0))
        func = expr.func
        if func in _INTRINSICS:
            return self._call(_INTRINSICS[func], self.value(expr.args[0]))
        if func in _LIBM:
            return self._call(_LIBM[func], *(self.value(a) for a in expr.args), intrinsic=False)
        if func in _RECIPROCAL:
            return b.fdiv(ir.Constant(_D, 1.0), self.value(_RECIPROCAL[func](expr.args[0])))
        return self._piecewise(expr)

    def _piecewise(self, expr) -> ir.Value:
        """sign, Heaviside, Min, Max, Mod and Piecewise, with NumPy's handling of NaN."""
        b, zero, one = self.b, ir.Constant(_D, 0.0), ir.Constant(_D, 1.0)
        if isinstance(expr, sp.Piecewise):  # numpy.select(conditions, values, default=nan)
            out = ir.Constant(_D, math.nan)
            for value, cond in reversed(expr.args):
                out = b.select(self._condition(cond), self.value(value), out)
            return out
        if not isinstance(expr, (sp.sign, sp.Heaviside, sp.Min, sp.Max, sp.Mod)):
            raise NotImplementedError(f"the LLVM printer has no form for {expr.func.__name__} (in {expr}); the "
                                      "NumPy backend (backend='numpy' or EGOTRACK_BACKEND=numpy) runs it without "
                                      "compiling")
        args = [self.value(a) for a in expr.args]
        if isinstance(expr, sp.sign):  # 1, -1, the argument itself at +-0 and NaN
            x = args[0]
            return b.select(b.fcmp_ordered(">", x, zero), one,
                            b.select(b.fcmp_ordered("<", x, zero), ir.Constant(_D, -1.0), x))
        if isinstance(expr, sp.Heaviside):  # as SymPy prints it for NumPy: 0 below 0, H0 at 0, else 1 (NaN too)
            x, h0 = args[0], (args[1] if len(args) > 1 else ir.Constant(_D, 0.5))
            return b.select(b.fcmp_ordered("<", x, zero), zero, b.select(b.fcmp_ordered("==", x, zero), h0, one))
        if isinstance(expr, (sp.Min, sp.Max)):  # numpy.minimum / maximum: a NaN argument gives NaN
            out = args[0]
            for y in args[1:]:
                pick = b.fcmp_ordered("<" if isinstance(expr, sp.Min) else ">", out, y)
                out = b.select(b.fcmp_unordered("uno", out, out), out, b.select(pick, out, y))
            return out
        x, y = args  # Mod: Python's (and numpy.mod's) sign of the divisor
        r = b.frem(x, y)
        wrong = b.and_(b.fcmp_ordered("!=", r, zero), b.xor(b.fcmp_ordered("<", r, zero), b.fcmp_ordered("<", y, zero)))
        return b.select(wrong, b.fadd(r, y, flags=FASTMATH), r)

    def _condition(self, cond) -> ir.Value:
        """A SymPy boolean as an i1."""
        b = self.b
        if cond is sp.true or cond is sp.false:
            return ir.Constant(ir.IntType(1), int(bool(cond)))
        if type(cond) in _COMPARISONS:
            return b.fcmp_ordered(_COMPARISONS[type(cond)], self.value(cond.lhs), self.value(cond.rhs))
        if isinstance(cond, sp.Unequality):
            return b.fcmp_unordered("!=", self.value(cond.lhs), self.value(cond.rhs))
        if isinstance(cond, sp.Not):
            return b.not_(self._condition(cond.args[0]))
        combine = {sp.And: b.and_, sp.Or: b.or_}.get(type(cond))
        if combine is None:
            raise NotImplementedError(f"the LLVM printer has no form for the condition {cond}")
        return functools.reduce(combine, (self._condition(c) for c in cond.args))

    def _pow(self, base, e) -> ir.Value:
        fn = self.module.declare_intrinsic("llvm.pow", [_D])
        return self.b.call(fn, [self.value(base), self.value(e)])


def _stores(b: ir.IRBuilder, em: _Emitter, pointer: ir.Value, offset: ir.Value, out, entries) -> list:
    """(pointer, value) of every entry of output *out* for one track (symmetric: each pair's
    value computed once, written twice); values are emitted now, stores later."""
    writes = []
    shape = out.shape
    cols = shape[1] if len(shape) == 2 else 1
    for k, e in enumerate(entries):
        i, j = divmod(k, cols)
        if out.symmetric and j < i:
            e = entries[j * cols + i]
        writes.append((b.gep(pointer, [b.add(offset, ir.Constant(_I64, k))]), em.value(e)))
    return writes


def kernel_ir(kernel: Kernel, symbol: str) -> str:
    """The LLVM IR text of *kernel* as the function *symbol* (module docstring)."""
    module = ir.Module(name=symbol)
    n_args = len(kernel.inputs) + len(kernel.outputs)
    tracked = [inp.name for inp in kernel.inputs if inp.kind in _TRACKED]
    fn = ir.Function(module, ir.FunctionType(_I64, [_I64] * (1 + len(tracked)) + [_PTR] * n_args), name=symbol)
    # weak_odr, not linkonce_odr: LLVM's linker drops a link-once definition nothing references yet
    # (the calling function is added after it), and a weak one may exist in several compiled
    # functions (the symbol names the text's hash, so every definition is the same)
    fn.linkage = "weak_odr"
    fn.attributes.add("noinline")  # one copy, called once per kernel call (inlined, LLVM kept a second)
    n, *rest = fn.args
    steps = dict(zip(tracked, rest, strict=False))  # each per-track input's entries per track: its width, or 0
    pointers = rest[len(tracked):]
    by_input = dict(zip((i.name for i in kernel.inputs), pointers, strict=False))
    out_pointers = pointers[len(kernel.inputs):]
    entry, cond, body, done = (fn.append_basic_block(s) for s in ("entry", "cond", "body", "done"))

    b = ir.IRBuilder(entry)
    index, counted = b.alloca(_I64, name="i"), b.alloca(_I64, name="counted")
    b.store(ir.Constant(_I64, 0), index)
    b.store(ir.Constant(_I64, 0), counted)
    reads = read_entries(kernel)
    values: dict = {}
    for inp, entries in reads:  # shared inputs: read once
        if inp.kind not in _TRACKED:
            for pos, sym in entries:
                values[sym] = b.load(b.gep(by_input[inp.name], [ir.Constant(_I64, pos)]))
    b.branch(cond)

    b.position_at_end(cond)
    i = b.load(index)
    b.cbranch(b.icmp_signed("<", i, n), body, done)

    b.position_at_end(body)
    track = dict(values)
    em = _Emitter(b, track)
    for inp, entries in reads:  # this track's inputs, every read before any write (outputs must not alias
        # inputs: a one-row input, step 0, is read again by every track)
        if inp.kind in _TRACKED:
            base = b.mul(i, steps[inp.name])
            for pos, sym in entries:
                track[sym] = b.load(b.gep(by_input[inp.name], [b.add(base, ir.Constant(_I64, pos))]))
    for sym, expr in kernel.statements:
        track[sym] = em.value(expr)

    def offset(out):
        return b.mul(i, ir.Constant(_I64, math.prod(out.shape)))

    outs = list(zip(kernel.outputs, out_pointers, strict=True))
    for out, ptr in outs:
        if out.when is None:
            for p, v in _stores(b, em, ptr, offset(out), out, out.entries):
                b.store(v, p)
    for flag in dict.fromkeys(o.when for o in kernel.outputs if o.when is not None):
        group = [(o, p) for o, p in outs if o.when == flag]
        yes = [w for o, p in group for w in _stores(b, em, p, offset(o), o, o.entries)]
        no = [w for o, p in group for w in _stores(b, em, p, offset(o), o, o.otherwise)]
        test = b.fcmp_unordered("!=", em.value(flag), ir.Constant(_D, 0.0))
        with b.if_else(test) as (then, otherwise):
            with then:
                for p, v in yes:
                    b.store(v, p)
            with otherwise:
                for p, v in no:
                    b.store(v, p)
    if kernel.counted is not None:
        nonzero = b.fcmp_unordered("!=", em.value(kernel.counted), ir.Constant(_D, 0.0))
        b.store(b.add(b.load(counted), b.zext(nonzero, _I64)), counted)
    b.store(b.add(i, ir.Constant(_I64, 1)), index)
    b.branch(cond)

    b.position_at_end(done)
    b.ret(b.load(counted))
    return str(module)


def kernel_symbol(kernel: Kernel) -> tuple[str, str]:
    """(symbol, IR text) of *kernel*: the symbol is the kernel's name and the hash of its IR, so
    that two different bodies never share one (the definitions are weak: see :func:`kernel_ir`)."""
    draft = kernel_ir(kernel, "egotrack_kernel")
    symbol = f"egotrack_{kernel.name}_{hashlib.sha256(draft.encode()).hexdigest()[:16]}"
    return symbol, draft.replace('"egotrack_kernel"', f'"{symbol}"')  # llvmlite quotes every name


def linked(symbol: str, text: str, arity: int, tracked: tuple[tuple[int, int], ...], first_output: int,
           counts: bool):
    """A numba intrinsic of *arity* array arguments that calls the LLVM function *symbol* (IR
    *text*, linked into the calling function's code library) on them, with ``n`` the length of
    argument *first_output* and, per (argument, entries per track) in *tracked*, the step 0 where
    that argument has one row (shared by every track), else its entries per track; it returns the
    count (int64) if *counts*, else nothing."""
    import llvmlite.binding as llvm
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    def codegen(context, builder, signature, args):
        module = llvm.parse_assembly(text)
        module.triple, module.data_layout = builder.module.triple, builder.module.data_layout
        context.active_code_library.add_llvm_module(module)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_I64, [_I64] * (1 + len(tracked))
                                                                            + [_PTR] * arity), symbol)
        views = [context.make_array(t)(context, builder, a) for t, a in zip(signature.args, args, strict=True)]
        one, zero = ir.Constant(_I64, 1), ir.Constant(_I64, 0)
        steps = [builder.select(builder.icmp_signed("==", builder.extract_value(views[k].shape, 0), one), zero,
                                ir.Constant(_I64, width)) for k, width in tracked]
        count = builder.call(fn, [builder.extract_value(views[first_output].shape, 0), *steps,
                                  *(v.data for v in views)])
        return count if counts else context.get_dummy_value()

    def typer(typingctx, *arrays):
        return (types.int64 if counts else types.none)(*arrays), codegen

    # numba's intrinsics take named parameters only (no *args): a typing function of this arity
    params = ", ".join(f"a{k}" for k in range(arity))
    namespace = {"typer": typer}
    exec(f"def {symbol}(typingctx, {params}):\n    return typer(typingctx, {params})\n", namespace)
    return intrinsic(namespace[symbol])


def _shapes(kernel: Kernel) -> list[tuple[str, tuple]]:
    """Each argument's expected shape, ``"n"`` the track count (the first output's length; a per-track
    input may instead have one row, see :func:`_shape_tests`)."""
    return ([(i.name, ("n",) * (i.kind in _TRACKED) + _SHAPES[i.kind](i.width)) for i in kernel.inputs]
            + [(o.name, ("n", *o.shape)) for o in kernel.outputs])


def _shape_tests(kernel: Kernel, shapes: list[tuple[str, tuple]]) -> str:
    """The test (Python source) that an argument's shape is wrong: outputs have the first output's
    n rows; a per-track input n, or one row that every track shares."""
    first = kernel.outputs[0].name
    tracked = {i.name for i in kernel.inputs if i.kind in _TRACKED}
    tests = []
    for name, shape in shapes:
        for d, size in enumerate(shape):
            if (name, d) == (first, 0):
                continue  # it is n
            if name in tracked and d == 0:
                tests.append(f"({name}.shape[0] != n and {name}.shape[0] != 1)")
            else:
                tests.append(f"{name}.shape[{d}] != {size}")
    return " or ".join(tests) or "False"


def numba_module(kernels, head: str = "") -> str:
    """A module text defining every kernel as a numba-compilable function of its arrays (inputs,
    then outputs): it checks their shapes (the LLVM function indexes with the declared widths and
    N, so a wrong shape would read or write past an array) and calls the kernel's LLVM IR
    (:func:`linked`); the caller jits each with its signature (dtype, dimensions, layout)."""
    lines = [head + "from egotrack.codegen.llvm import linked", ""]
    for k in kernels:
        symbol, text = kernel_symbol(k)
        counts = k.counted is not None
        params = ", ".join(arguments(k))
        tracked = tuple((j, math.prod(_SHAPES[inp.kind](inp.width))) for j, inp in enumerate(k.inputs)
                        if inp.kind in _TRACKED)
        call = f"linked({symbol!r}, {text!r}, {len(arguments(k))}, {tracked}, {len(k.inputs)}, {counts})"
        shapes = _shapes(k)
        first = k.outputs[0].name  # whose length n is
        tests = _shape_tests(k, shapes)
        message = f"{k.name}: expected arrays of shapes " + ", ".join(
            f"{name} {tuple(shape)}".replace("'", "") for name, shape in shapes) + \
            " (n tracks; an input may have one row for all)"
        body = f"{'return ' if counts else ''}_{k.name}_ir({params})"
        lines += ["", f"_{k.name}_ir = {call}", "", "", f"def {k.name}({params}):",
                  f"    n = {first}.shape[0]",
                  f"    if {tests}:", f"        raise ValueError({message!r})", f"    {body}"]
    return "\n".join(lines) + "\n"


__all__ = ["FASTMATH", "kernel_ir", "kernel_symbol", "linked", "numba_module"]
