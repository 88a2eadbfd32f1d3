"""SymPy expressions as text and back, without evaluating the text.

:func:`dumps` writes ``sympy.srepr`` (the constructor form, e.g. ``Add(Symbol('x', real=True),
Integer(1))``); :func:`loads` reads it back by walking its Python syntax tree and calling only
SymPy's own constructors from a fixed list (numbers, symbols, ``Add``/``Mul``/``Pow``, the
constants and SymPy's named functions such as ``sin`` or ``atan2``) with literal arguments.
Powers and functions are rebuilt unevaluated: their stored arguments are the original tree's, so
it comes back equal, and nothing stored is computed. Nothing in the text is executed, unlike
``sympify``/``parse_expr``, which ``eval`` it: a cache file that was tampered with can at worst
fail to parse (:class:`~egotrack.errors.ModelError`), never run code.

>>> import sympy as sp
>>> from egotrack.symbolic.serialize import dumps, loads
>>> x = sp.Symbol("x", real=True)
>>> loads(dumps(sp.sin(x) ** 2 + sp.Rational(1, 3))) == sp.sin(x) ** 2 + sp.Rational(1, 3)
True
"""

from __future__ import annotations

import ast

import sympy as sp

from ..errors import ModelError

try:  # the assumption names SymPy knows (private, so with a fallback to the common ones)
    from sympy.core.assumptions import _assume_defined
except ImportError:  # pragma: no cover
    _assume_defined = frozenset({"real", "positive", "negative", "nonnegative", "nonpositive", "nonzero", "zero",
                                 "integer", "rational", "finite", "commutative", "complex", "extended_real"})

_CORE = {"Add": sp.Add, "Mul": sp.Mul, "Pow": sp.Pow, "Symbol": sp.Symbol, "Integer": sp.Integer,
         "Rational": sp.Rational, "Float": sp.Float}
#: The keyword arguments srepr writes: a symbol's assumptions, a float's precision (name -> type).
_KEYWORDS = {sp.Symbol: dict.fromkeys(_assume_defined, bool), sp.Float: {"precision": int}}
#: Larger integer exponents are refused (Mul could otherwise combine them into an enormous number).
_MAX_INTEGER_EXPONENT = 64
_CONSTANTS = {"pi": sp.pi, "E": sp.E, "I": sp.I, "oo": sp.oo, "zoo": sp.zoo, "nan": sp.nan}


def _function(name: str):
    """SymPy's named function *name* (a subclass of sympy.Function), else None."""
    obj = getattr(sp, name, None)
    return obj if isinstance(obj, type) and issubclass(obj, sp.Function) and obj is not sp.Function else None


def dumps(expr: sp.Basic) -> str:
    """The constructor form of *expr* (``sympy.srepr``), which :func:`loads` reads back."""
    return sp.srepr(expr)


def loads(text: str) -> sp.Expr:
    """The expression written by :func:`dumps`, rebuilt from the syntax tree of *text*.

    Raises
    ------
    ModelError
        If *text* is not such a form: other syntax, an unknown name, a non-literal argument.
    """
    try:
        tree = ast.parse(text, mode="eval")
        return _build(tree.body)
    except (SyntaxError, RecursionError, MemoryError, TypeError, ValueError, AttributeError) as exc:
        raise ModelError(f"not a stored SymPy expression ({type(exc).__name__}: {exc})") from None


def _literal(node: ast.expr) -> object:
    if isinstance(node, ast.Constant) and isinstance(node.value, bool | int | str):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant) \
            and type(node.operand.value) is int:
        return -node.operand.value
    return _build(node)


def _build(node: ast.expr) -> sp.Basic:
    if isinstance(node, ast.Name):
        if node.id in _CONSTANTS:
            return _CONSTANTS[node.id]
        raise ValueError(f"unknown name {node.id!r}")
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)):
        raise ValueError(f"unexpected syntax {type(node).__name__} at column {getattr(node, 'col_offset', '?')}")
    ctor = _CORE.get(node.func.id) or _function(node.func.id)
    if ctor is None:
        raise ValueError(f"unknown constructor {node.func.id!r}")
    args = [_literal(a) for a in node.args]
    kwargs = {}
    allowed = _KEYWORDS.get(ctor, {})
    for kw in node.keywords:
        value = kw.value.value if isinstance(kw.value, ast.Constant) else None
        if kw.arg not in allowed or type(value) is not allowed[kw.arg]:
            raise ValueError(f"{node.func.id}: unexpected keyword argument {kw.arg}={ast.unparse(kw.value)}")
        kwargs[kw.arg] = value
    if ctor in (sp.Symbol, sp.Integer, sp.Rational, sp.Float):
        if not all(isinstance(a, int | str) and not isinstance(a, bool) for a in args):
            raise ValueError(f"{node.func.id}: arguments must be literal numbers or strings")
        return ctor(*args, **kwargs)
    if kwargs or not all(isinstance(a, sp.Basic) for a in args):
        raise ValueError(f"{node.func.id}: arguments must be expressions")
    if ctor is sp.Add or ctor is sp.Mul:  # evaluated: srepr prints the terms in printing order,
        return ctor(*args)                # evaluation restores SymPy's internal order
    if ctor is sp.Pow and len(args) == 2 and args[1].is_Integer and abs(int(args[1])) > _MAX_INTEGER_EXPONENT:
        raise ValueError(f"Pow: integer exponent {args[1]} is larger than any derived expression has")
    # powers and functions unevaluated: their arguments are stored in order already, so this is the
    # same tree, and nothing stored is computed (a forged factorial(Integer(10**9)) stays a tree)
    return ctor(*args, evaluate=False)
