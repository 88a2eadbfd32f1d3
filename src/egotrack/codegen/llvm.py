"""The kernel IR (:mod:`egotrack.codegen.ir`) printed as LLVM IR, and the numba intrinsic that
links it into a numba function: the compiled backend.

Why not numba source: numba compiles Python by inferring the type of, and lowering, every
operation in Python; a fused filter step of a few thousand scalar operations took it 6–9 s
(type inference and lowering, three quarters of it, grow with the statement count), and a
study compiles some thirty kernels. Printed here as LLVM instructions directly (one per
operation, with llvmlite's IR builder), the same statements go straight to LLVM's optimiser.
numba still provides the entry point: the generated module defines, per kernel, a one-line
function that calls :func:`linked`'s intrinsic (which checks the arrays' shapes and strides),
and numba compiles that with an explicit signature (dtype and dimensions, unboxing) and keeps it
in its on-disk cache as before.

Semantics are numba's with ``error_model="numpy"`` and ``fastmath={"contract"}`` (what the
per-track loop printer it replaces compiled to): IEEE division (x/0 = inf, 0/0 = nan),
``math`` functions from LLVM's intrinsics or the C library, Python's float modulo for the angle
wrap, and the "contract" flag (fused multiply-add) on every add, subtract and multiply. The
exceptions are sine and cosine: computed in vector arithmetic (Cephes' algorithm: within two
units in the last place of the C library's for |x| ≤ 1e8, relatively, zeros included, as the
tests measure; the C library's beyond).

The loop evaluates :data:`LANES` tracks at once, one per lane of LLVM vectors (SIMD across
tracks: the arithmetic of a WNJ step at N = 1000 about halves, model C's more with the vector
sine and cosine; docs/transitions.md has the measurements). Each track's numbers are the same
whatever its lane and whatever n: every lane runs the same instructions.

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
#: Tracks per pass of a kernel's loop, one per vector lane: 4 (256-bit vectors, what AVX2 and
#: Zen 4's units take in one operation) measured as fast as 8 on this project's machine, with
#: less code to compile (docs/transitions.md).
LANES = 4
#: Cephes' sine and cosine (``sin.c``): π/4 in three parts (Cody and Waite's reduction), and the
#: polynomials' coefficients on [-π/4, π/4], highest power first.
_PI_4 = (7.85398125648498535156e-1, 3.77489470793079817668e-8, 2.69515142907905952645e-15)
_SIN_COEFFICIENTS = (1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
                     -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1)
_COS_COEFFICIENTS = (-1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
                     2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2)
#: The largest |angle| the reduction is trusted with; beyond it, and for NaN and infinity, the C library's.
_SINCOS_RANGE = 1e8
#: A reduced angle below this times the multiple of π/4 taken off is next to a zero of sin or
#: cos: the C library's values there (the relative error stays below 6·10⁻¹⁷ above it).
_SINCOS_TINY = 1e-14
#: What LLVM computes on whole vectors; every other function is called once per lane.
_VECTOR_INTRINSICS = ("sqrt", "fabs", "floor", "ceil")

#: SymPy functions and the LLVM intrinsic (``llvm.<name>.f64``) or C library function they call
#: (sine and cosine: :meth:`_Emitter._sincos`).
_INTRINSICS = {sp.exp: "exp", sp.log: "log", sp.Abs: "fabs", sp.floor: "floor", sp.ceiling: "ceil"}
_LIBM = {sp.tan: "tan", sp.atan: "atan", sp.asin: "asin", sp.acos: "acos", sp.sinh: "sinh", sp.cosh: "cosh",
         sp.tanh: "tanh", sp.asinh: "asinh", sp.acosh: "acosh", sp.atanh: "atanh", sp.atan2: "atan2"}
#: Reciprocal trigonometric functions, as 1 / their reciprocal's function.
_RECIPROCAL = {sp.sec: sp.cos, sp.csc: sp.sin, sp.cot: sp.tan}
#: Comparisons (ordered: False where either side is NaN, as NumPy's; != is True there).
_COMPARISONS = {sp.StrictLessThan: "<", sp.LessThan: "<=", sp.StrictGreaterThan: ">", sp.GreaterThan: ">=",
                sp.Equality: "=="}


class _Emitter:
    """SymPy expressions to LLVM values of *lanes* tracks (vectors of doubles) at the builder's
    position, each subexpression once."""

    def __init__(self, builder: ir.IRBuilder, values: dict, lanes: int):
        self.b = builder
        self.values = values  # symbol or subexpression -> ir.Value
        self.module = builder.module
        self.lanes = lanes
        self.type = ir.VectorType(_D, lanes)

    def const(self, c: float) -> ir.Constant:
        return ir.Constant(self.type, [float(c)] * self.lanes)

    def splat(self, value: ir.Value) -> ir.Value:
        """A scalar *value* in every lane."""
        kind = ir.VectorType(value.type, self.lanes)
        first = self.b.insert_element(ir.Constant(kind, ir.Undefined), value, ir.Constant(_I64, 0))
        return self.b.shuffle_vector(first, ir.Constant(kind, ir.Undefined),
                                     ir.Constant(ir.VectorType(ir.IntType(32), self.lanes), [0] * self.lanes))

    def flag(self, c: bool) -> ir.Constant:
        return ir.Constant(ir.VectorType(ir.IntType(1), self.lanes), [int(c)] * self.lanes)

    def _call(self, name: str, *args: ir.Value, intrinsic: bool = True) -> ir.Value:
        """*name* on every lane: LLVM's vector intrinsic for what the vector units do (square root,
        magnitude, rounding), else one scalar call per lane: LLVM's scalar intrinsic
        ``llvm.<name>.f64`` if *intrinsic*, else the C library's function *name*."""
        b, module = self.b, self.module
        if name in _VECTOR_INTRINSICS:
            symbol = f"llvm.{name}.v{self.lanes}f64"
            fn = module.globals.get(symbol) or ir.Function(module, ir.FunctionType(self.type, [self.type]), symbol)
            return b.call(fn, list(args))
        return self._lanes(f"llvm.{name}.f64" if intrinsic else name, *args)

    def _lanes(self, symbol: str, *args: ir.Value) -> ir.Value:
        """The scalar function *symbol* called once per lane."""
        b = self.b
        fn = self.module.globals.get(symbol) or ir.Function(self.module, ir.FunctionType(_D, [_D] * len(args)),
                                                            symbol)
        out = ir.Constant(self.type, ir.Undefined)
        for lane in range(self.lanes):
            k = ir.Constant(_I64, lane)
            out = b.insert_element(out, b.call(fn, [b.extract_element(a, k) for a in args]), k)
        return out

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
            return self.const(expr)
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
            top = self._product(num) if num else self.const(1.0)
            return b.fdiv(top, self._product(den)) if den else top
        if expr.is_Pow:
            base, e = expr.args
            if e.is_Integer and 2 <= int(e) <= 4:
                return self._power(base, int(e))
            if e.is_Integer and -4 <= int(e) <= -1:
                return b.fdiv(self.const(1.0), self._power(base, -int(e)))
            if square_root(e) == 1:
                return self._call("sqrt", self.value(base))
            if square_root(e) == -1:
                return b.fdiv(self.const(1.0), self._call("sqrt", self.value(base)))
            if e.is_negative:  # 1/(x**p)
                return b.fdiv(self.const(1.0), self._pow(base, -e))
            return self._pow(base, e)
        if isinstance(expr, Select):
            c, x, y = (self.value(a) for a in expr.args)
            return b.select(b.fcmp_unordered("!=", c, self.const(0.0)), x, y)
        if isinstance(expr, Wrap):  # pi - ((pi - a) mod 2 pi), Python's float modulo (sign of the divisor)
            two_pi = self.const(2.0 * math.pi)
            r = b.frem(b.fsub(self.const(math.pi), self.value(expr.args[0]), flags=FASTMATH), two_pi)
            r = b.select(b.fcmp_ordered("<", r, self.const(0.0)), b.fadd(r, two_pi, flags=FASTMATH), r)
            return b.fsub(self.const(math.pi), r, flags=FASTMATH)
        if isinstance(expr, Positive):
            return b.select(b.fcmp_ordered(">", self.value(expr.args[0]), self.const(0.0)),
                            self.const(1.0), self.const(0.0))
        if isinstance(expr, Finite):
            magnitude = self._call("fabs", self.value(expr.args[0]))
            return b.select(b.fcmp_ordered("<", magnitude, self.const(math.inf)),
                            self.const(1.0), self.const(0.0))
        func = expr.func
        if func in (sp.sin, sp.cos):
            sine, cosine = self._sincos(expr.args[0])
            return sine if func is sp.sin else cosine
        if func in _INTRINSICS:
            return self._call(_INTRINSICS[func], self.value(expr.args[0]))
        if func in _LIBM:
            return self._call(_LIBM[func], *(self.value(a) for a in expr.args), intrinsic=False)
        if func in _RECIPROCAL:
            return b.fdiv(self.const(1.0), self.value(_RECIPROCAL[func](expr.args[0])))
        return self._piecewise(expr)

    def _piecewise(self, expr) -> ir.Value:
        """sign, Heaviside, Min, Max, Mod and Piecewise, with NumPy's handling of NaN."""
        b, zero, one = self.b, self.const(0.0), self.const(1.0)
        if isinstance(expr, sp.Piecewise):  # numpy.select(conditions, values, default=nan)
            out = self.const(math.nan)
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
                            b.select(b.fcmp_ordered("<", x, zero), self.const(-1.0), x))
        if isinstance(expr, sp.Heaviside):  # as SymPy prints it for NumPy: 0 below 0, H0 at 0, else 1 (NaN too)
            x, h0 = args[0], (args[1] if len(args) > 1 else self.const(0.5))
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
            return self.flag(bool(cond))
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

    def _sincos(self, angle) -> tuple[ir.Value, ir.Value]:
        """(sin, cos) of *angle* on every lane, one call of the module's :meth:`_sincos_function`
        (cached under both expressions)."""
        pair = self.b.call(self._sincos_function(), [self.value(angle)])
        sine, cosine = (self.b.extract_value(pair, k) for k in range(2))
        # unevaluated: an evaluated sin(angle) may simplify into another expression's key
        self.values[sp.sin(angle, evaluate=False)], self.values[sp.cos(angle, evaluate=False)] = sine, cosine
        return sine, cosine

    def _sincos_function(self) -> ir.Function:
        """The module's vector sine and cosine, x -> (sin x, cos x), out of line (one copy for every
        angle: inline, its 45 instructions per angle doubled the optimisation time of model C's step).

        Cephes' ``sin``/``cos``: the angle reduced to [-π/4, π/4] by Cody and Waite's three-part
        π/4, then its polynomials, in vector arithmetic (what the C library does once per lane).
        The C library's values (a branch taken only then) in the lanes with |x| >
        :data:`_SINCOS_RANGE`, where the reduction loses digits, NaN lanes, and those whose
        reduced angle is below :data:`_SINCOS_TINY` times the multiple of π/4 taken off (next to
        a zero of sin or cos, where the reduction's absolute error, about 6·10⁻³¹ per multiple,
        would be a relative one of more than one rounding)."""
        name = "egotrack_sincos"
        fn = self.module.globals.get(name)
        if fn is not None:
            return fn
        pair = ir.LiteralStructType([self.type, self.type])
        fn = ir.Function(self.module, ir.FunctionType(pair, [self.type]), name)
        fn.linkage = "internal"
        fn.attributes.add("noinline")
        b = ir.IRBuilder(fn.append_basic_block("entry"))
        em = _Emitter(b, {}, self.lanes)
        c, x = em.const, fn.args[0]
        ax = em._call("fabs", x)
        y = em._call("floor", b.fmul(ax, c(4 / math.pi), flags=FASTMATH))
        y = b.fadd(y, b.fsub(y, b.fmul(c(2.0), em._call("floor", b.fmul(y, c(0.5), flags=FASTMATH)),
                                       flags=FASTMATH), flags=FASTMATH), flags=FASTMATH)  # even: zeros at 0
        j = b.fsub(y, b.fmul(c(8.0), em._call("floor", b.fmul(y, c(0.125), flags=FASTMATH)), flags=FASTMATH),
                   flags=FASTMATH)  # octant: 0, 2, 4 or 6
        z = ax
        for part in _PI_4:
            z = b.fsub(z, b.fmul(y, c(part), flags=FASTMATH), flags=FASTMATH)
        zz = b.fmul(z, z, flags=FASTMATH)
        polys = []
        for coefficients in (_SIN_COEFFICIENTS, _COS_COEFFICIENTS):
            p = c(coefficients[0])
            for a in coefficients[1:]:
                p = b.fadd(b.fmul(p, zz, flags=FASTMATH), c(a), flags=FASTMATH)
            polys.append(p)
        ps = b.fadd(z, b.fmul(b.fmul(z, zz, flags=FASTMATH), polys[0], flags=FASTMATH), flags=FASTMATH)
        pc = b.fadd(b.fsub(c(1.0), b.fmul(c(0.5), zz, flags=FASTMATH), flags=FASTMATH),
                    b.fmul(b.fmul(zz, zz, flags=FASTMATH), polys[1], flags=FASTMATH), flags=FASTMATH)
        two, four, six = (b.fcmp_ordered("==", j, c(v)) for v in (2.0, 4.0, 6.0))
        swap = b.or_(two, six)
        sin_negative = b.xor(b.fcmp_ordered(">=", j, c(4.0)), b.fcmp_ordered("<", x, c(0.0)))
        sine = b.select(swap, pc, ps)
        sine = b.select(sin_negative, b.fneg(sine), sine)
        sine = b.select(b.fcmp_ordered("==", x, c(0.0)), x, sine)  # sin(-0) = -0
        cosine = b.select(swap, ps, pc)
        cosine = b.select(b.or_(two, four), b.fneg(cosine), cosine)
        fast = ir.Constant(pair, ir.Undefined)
        fast = b.insert_value(b.insert_value(fast, sine, 0), cosine, 1)
        far = b.or_(b.fcmp_unordered(">", ax, c(_SINCOS_RANGE)),  # or NaN
                    b.fcmp_ordered("<", em._call("fabs", z), b.fmul(y, c(_SINCOS_TINY), flags=FASTMATH)))
        lanes = ir.IntType(self.lanes)
        with b.if_then(b.icmp_unsigned("!=", b.bitcast(far, lanes), lanes(0)), likely=False):
            library = [b.select(far, em._lanes(f"llvm.{f}.f64", x), v) for f, v in (("sin", sine), ("cos", cosine))]
            b.ret(b.insert_value(b.insert_value(fast, library[0], 0), library[1], 1))
        b.ret(fast)
        return fn

    def _pow(self, base, e) -> ir.Value:
        return self._call("pow", self.value(base), self.value(e))


def _entries(out, entries) -> list:
    """The value of every entry of output *out* of one track, in order (symmetric: each pair's
    value computed once, written twice)."""
    cols = out.shape[1] if len(out.shape) == 2 else 1
    values = []
    for k, e in enumerate(entries):
        i, j = divmod(k, cols)
        values.append(entries[j * cols + i] if out.symmetric and j < i else e)  # below the diagonal: its mirror
    return values


def _per_lane(b: ir.IRBuilder, count: ir.Value, name: str, args: list, fill) -> None:
    """``for lane in range(count): name(lane, *args)`` (count >= 1) at the builder's position, the
    function *name* (internal, not inlined) written by ``fill(builder, lane, params)``. Its own
    function: the loop then holds one call, which LLVM's loop passes see through at once (their
    memory-dependence analysis of the copies inline took a fifth of a kernel's optimisation)."""
    module = b.module
    fn = ir.Function(module, ir.FunctionType(ir.VoidType(), [_I64] + [a.type for a in args]), name)
    fn.linkage = "internal"
    fn.attributes.add("noinline")
    inner = ir.IRBuilder(fn.append_basic_block("entry"))
    fill(inner, fn.args[0], fn.args[1:])
    inner.ret_void()
    before = b.block
    loop = b.append_basic_block(name)
    b.branch(loop)
    b.position_at_end(loop)
    lane = b.phi(_I64, name=f"{name}_lane")
    lane.add_incoming(ir.Constant(_I64, 0), before)
    b.call(fn, [lane, *args])
    following = b.add(lane, ir.Constant(_I64, 1))
    lane.add_incoming(following, loop)
    after = b.append_basic_block(f"{name}_done")
    b.cbranch(b.icmp_signed("<", following, count), loop, after)
    b.position_at_end(after)


def _slot(b: ir.IRBuilder, buffer: ir.Value, k: int, lane: ir.Value | None = None) -> ir.Value:
    """Entry *k*'s vector in a staging buffer (``k * LANES`` onwards), or its element of *lane*."""
    at = ir.Constant(_I64, k * LANES)
    if lane is None:
        return b.bitcast(b.gep(buffer, [at]), ir.VectorType(_D, LANES).as_pointer())
    return b.gep(buffer, [b.add(at, lane)])


def kernel_ir(kernel: Kernel, symbol: str) -> str:
    """The LLVM IR text of *kernel* as the function *symbol* (module docstring).

    The loop takes :data:`LANES` tracks at a time, one vector lane each: their entries are copied
    into a staging buffer (lane by lane), read from it as vectors, every statement is evaluated
    once for all lanes, and the results go back through a second buffer to the outputs, lane by
    lane for the tracks before n. Lanes past the last track hold whatever the buffer had (zeros,
    or an earlier block's tracks) and are neither written nor counted."""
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
    reads = read_entries(kernel)
    per_track = [(inp, entries) for inp, entries in reads if inp.kind in _TRACKED]
    n_in = sum(len(entries) for _, entries in per_track)

    entry = fn.append_basic_block("entry")
    b = ir.IRBuilder(entry)
    em = _Emitter(b, {}, LANES)

    staged_in = b.alloca(_D, size=ir.Constant(_I64, max(n_in, 1) * LANES), name="staged_in")
    staged_in.align = 64
    for k in range(n_in):  # zeros in the lanes no track fills
        b.store(em.const(0.0), _slot(b, staged_in, k), align=8)
    shared = {}
    for inp, entries in reads:  # shared inputs: read once, one value in every lane
        if inp.kind not in _TRACKED:
            for pos, sym in entries:
                shared[sym] = em.splat(b.load(b.gep(by_input[inp.name], [ir.Constant(_I64, pos)])))
    cond, body, done = (fn.append_basic_block(name) for name in ("cond", "body", "done"))
    b.branch(cond)

    b.position_at_end(cond)
    i = b.phi(_I64, name="i")
    counted = b.phi(_I64, name="counted")
    i.add_incoming(ir.Constant(_I64, 0), entry)
    counted.add_incoming(ir.Constant(_I64, 0), entry)
    b.cbranch(b.icmp_signed("<", i, n), body, done)

    b.position_at_end(body)
    left = b.sub(n, i)
    filled = b.select(b.icmp_signed("<", left, ir.Constant(_I64, LANES)), left, ir.Constant(_I64, LANES))
    tracked_steps = [steps[inp.name] for inp, _ in per_track]
    tracked_pointers = [by_input[inp.name] for inp, _ in per_track]

    def stage_in(h: ir.IRBuilder, lane, params):  # every read before any write (outputs must not alias
        # inputs: a one-row input, step 0, is read again by every track)
        start, *rest = params
        strides, sources, buffer = rest[:len(per_track)], rest[len(per_track):-1], rest[-1]
        t, k = h.add(start, lane), 0
        for (_, entries), stride, source in zip(per_track, strides, sources, strict=True):
            base = h.mul(t, stride)
            for pos, _ in entries:
                h.store(h.load(h.gep(source, [h.add(base, ir.Constant(_I64, pos))])), _slot(h, buffer, k, lane))
                k += 1

    if per_track:
        _per_lane(b, filled, "stage_in", [i, *tracked_steps, *tracked_pointers, staged_in], stage_in)
    em.values = track = dict(shared)
    k = 0
    for _, entries in per_track:
        for _, sym in entries:
            track[sym] = b.load(_slot(b, staged_in, k), align=8)
            k += 1
    for sym, expr in kernel.statements:
        track[sym] = em.value(expr)

    zero = em.const(0.0)
    results: dict = {}  # LLVM value -> its slot in the output buffer (a symmetric pair's value once)
    writes = []  # (pointer, entries per track, slot of each entry)
    for out, ptr in zip(kernel.outputs, out_pointers, strict=True):
        values = [em.value(e) for e in _entries(out, out.entries)]
        if out.when is not None:
            use = b.fcmp_unordered("!=", em.value(out.when), zero)
            values = [b.select(use, v, em.value(e)) for v, e in zip(values, _entries(out, out.otherwise),
                                                                   strict=True)]
        writes.append((ptr, math.prod(out.shape), [results.setdefault(v, len(results)) for v in values]))
    at_entry = ir.IRBuilder(entry)  # an alloca in the loop would grow the stack every pass
    at_entry.position_before(entry.terminator)
    staged_out = at_entry.alloca(_D, size=ir.Constant(_I64, max(len(results), 1) * LANES), name="staged_out")
    staged_out.align = 64
    for v, k in results.items():
        b.store(v, _slot(b, staged_out, k), align=8)
    total = counted
    if kernel.counted is not None:  # the lanes before n whose counted expression is nonzero
        valid = b.icmp_signed("<", ir.Constant(ir.VectorType(_I64, LANES), list(range(LANES))), em.splat(filled))
        nonzero = b.and_(b.fcmp_unordered("!=", em.value(kernel.counted), zero), valid)
        for j in range(LANES):
            total = b.add(total, b.zext(b.extract_element(nonzero, ir.Constant(_I64, j)), _I64))

    def stage_out(h: ir.IRBuilder, lane, params):
        start, *targets, buffer = params
        t = h.add(start, lane)
        for (_, size, slots), target in zip(writes, targets, strict=True):
            first = h.mul(t, ir.Constant(_I64, size))
            for k, at in enumerate(slots):
                h.store(h.load(_slot(h, buffer, at, lane)), h.gep(target, [h.add(first, ir.Constant(_I64, k))]))

    _per_lane(b, filled, "stage_out", [i, *(ptr for ptr, _, _ in writes), staged_out], stage_out)
    i.add_incoming(b.add(i, ir.Constant(_I64, LANES)), b.block)
    counted.add_incoming(total, b.block)
    b.branch(cond)

    b.position_at_end(done)
    b.ret(counted)
    return str(module)


def kernel_symbol(kernel: Kernel) -> tuple[str, str]:
    """(symbol, IR text) of *kernel*: the symbol is the kernel's name and the hash of its IR, so
    that two different bodies never share one (the definitions are weak: see :func:`kernel_ir`)."""
    draft = kernel_ir(kernel, "egotrack_kernel")
    symbol = f"egotrack_{kernel.name}_{hashlib.sha256(draft.encode()).hexdigest()[:16]}"
    return symbol, draft.replace('"egotrack_kernel"', f'"{symbol}"')  # llvmlite quotes every name


def linked(symbol: str, text: str, dims: tuple[tuple[int, ...], ...]):
    """A numba intrinsic of ``len(dims)`` array arguments that calls the LLVM function *symbol*
    (IR *text*, linked into the calling function's code library) on them. *dims* gives each
    argument's shape: a length, ``N_TRACKS`` (n, an output's) or ``N_OR_ONE`` (n, or one row for
    every track: a per-track input's). ``n`` is the length of the first output; each per-track
    input gets the step 0 where it has one row (shared by every track), else its entries per
    track. The intrinsic returns the function's count (int64; 0 for a kernel that counts
    nothing), or -1 without calling it where an array has the wrong shape or is not packed: each
    dimension longer than one must have the stride of a C-order float64 array, unless the array
    has no entries (NumPy calls both contiguous, whatever their strides).

    The tests are made here, in IR: the LLVM function indexes with the declared widths and n (a
    wrong shape would read or write past an array), and the numba function is called past numba's
    type dispatch (a C-layout signature makes numba trust the strides it is handed). Written as
    comparisons in the numba function, the stride tests alone added 0.3–0.4 s to compiling model
    C's radar step."""
    import llvmlite.binding as llvm
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    arity = len(dims)
    tracked = [(k, math.prod(shape[1:])) for k, shape in enumerate(dims) if shape[:1] == (N_OR_ONE,)]
    first_output = next(k for k, shape in enumerate(dims) if shape[:1] == (N_TRACKS,))

    def codegen(context, builder, signature, args):
        module = llvm.parse_assembly(text)
        module.triple, module.data_layout = builder.module.triple, builder.module.data_layout
        context.active_code_library.add_llvm_module(module)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(_I64, [_I64] * (1 + len(tracked))
                                                                            + [_PTR] * arity), symbol)
        views = [context.make_array(t)(context, builder, a) for t, a in zip(signature.args, args, strict=True)]
        one, zero = ir.Constant(_I64, 1), ir.Constant(_I64, 0)
        n = builder.extract_value(views[first_output].shape, 0)
        ok = ir.Constant(ir.IntType(1), 1)
        for view, shape in zip(views, dims, strict=True):
            empty, packed = ir.Constant(ir.IntType(1), 0), ir.Constant(ir.IntType(1), 1)
            for d, size in enumerate(shape):
                length = builder.extract_value(view.shape, d)
                if size == N_OR_ONE:
                    right = builder.or_(builder.icmp_signed("==", length, n), builder.icmp_signed("==", length, one))
                else:
                    right = builder.icmp_signed("==", length, n if size == N_TRACKS else ir.Constant(_I64, size))
                ok = builder.and_(ok, right)
                stride = ir.Constant(_I64, 8 * math.prod(shape[d + 1:]))  # later dimensions are lengths
                empty = builder.or_(empty, builder.icmp_signed("==", length, zero))
                packed = builder.and_(packed, builder.or_(builder.icmp_signed("<=", length, one), builder.icmp_signed(
                    "==", builder.extract_value(view.strides, d), stride)))
            ok = builder.and_(ok, builder.or_(empty, packed))
        steps = [builder.select(builder.icmp_signed("==", builder.extract_value(views[k].shape, 0), one), zero,
                                ir.Constant(_I64, width)) for k, width in tracked]
        with builder.if_else(ok) as (right, wrong):
            with right:
                count = builder.call(fn, [n, *steps, *(v.data for v in views)])
                right_block = builder.block
            with wrong:
                wrong_block = builder.block
        result = builder.phi(_I64)
        result.add_incoming(count, right_block)
        result.add_incoming(ir.Constant(_I64, -1), wrong_block)
        return result

    def typer(typingctx, *arrays):
        return types.int64(*arrays), codegen

    # numba's intrinsics take named parameters only (no *args): a typing function of this arity
    params = ", ".join(f"a{k}" for k in range(arity))
    namespace = {"typer": typer}
    exec(f"def {symbol}(typingctx, {params}):\n    return typer(typingctx, {params})\n", namespace)
    return intrinsic(namespace[symbol])


#: The shape codes of :func:`linked`: the track count n, and n or one row for every track.
N_TRACKS, N_OR_ONE = -1, -2


def _shapes(kernel: Kernel) -> list[tuple[str, tuple]]:
    """Each argument's expected shape, ``"n"`` the track count (the first output's length; a per-track
    input may instead have one row, see :func:`_dims`)."""
    return ([(i.name, ("n",) * (i.kind in _TRACKED) + _SHAPES[i.kind](i.width)) for i in kernel.inputs]
            + [(o.name, ("n", *o.shape)) for o in kernel.outputs])


def _dims(kernel: Kernel, shapes: list[tuple[str, tuple]]) -> tuple[tuple[int, ...], ...]:
    """:func:`linked`'s shape codes: outputs have the first output's n rows; a per-track input n,
    or one row that every track shares."""
    tracked = {i.name for i in kernel.inputs if i.kind in _TRACKED}
    return tuple(tuple((N_OR_ONE if name in tracked else N_TRACKS) if size == "n" else size for size in shape)
                 for name, shape in shapes)


def numba_module(kernels, head: str = "") -> str:
    """A module text defining every kernel as a numba-compilable function of its arrays (inputs,
    then outputs) that calls the kernel's LLVM IR (:func:`linked`, which checks their shapes and
    strides first) and raises ValueError where they are wrong; the caller jits each with its
    signature (dtype, dimensions, C layout)."""
    lines = [head + "from egotrack.codegen.llvm import linked", ""]
    for k in kernels:
        symbol, text = kernel_symbol(k)
        params = ", ".join(arguments(k))
        shapes = _shapes(k)
        call = f"linked({symbol!r}, {text!r}, {_dims(k, shapes)})"
        message = f"{k.name}: expected C-contiguous arrays of shapes " + ", ".join(
            f"{name} {tuple(shape)}".replace("'", "") for name, shape in shapes) + \
            " (n tracks; an input may have one row for all)"
        lines += ["", f"_{k.name}_ir = {call}", "", "", f"def {k.name}({params}):",
                  f"    count = _{k.name}_ir({params})",
                  "    if count < 0:", f"        raise ValueError({message!r})"]
        lines += ["    return count"] if k.counted is not None else []
    return "\n".join(lines) + "\n"


__all__ = ["FASTMATH", "kernel_ir", "kernel_symbol", "linked", "numba_module"]
