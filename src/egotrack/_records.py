"""Value equality for the library's dataclasses that hold arrays.

A dataclass's generated ``__eq__`` compares its fields as a tuple, which for NumPy arrays asks
for the truth value of an elementwise comparison and raises ``ValueError`` ("the truth value of
an array ... is ambiguous"). :class:`ArrayRecord` compares them by value instead: two records
are equal when they are of one class and every compared field is equal, arrays by shape and
entries (NaN equal to NaN, as in a filter's NaN NIS of a masked track), tuples, lists and dicts
item by item. Records hold mutable arrays, so they are not hashable.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


def same(a, b) -> bool:
    """Whether *a* and *b* are equal by value: arrays of one shape with equal entries (NaN equal
    to NaN), sequences and mappings item by item, anything else by ``==``."""
    if a is b:
        return True
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            return False
        nan = a.dtype.kind in "fc" and b.dtype.kind in "fc"
        return bool(np.array_equal(a, b, equal_nan=nan))
    if isinstance(a, (tuple, list)) or isinstance(b, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(map(same, a, b))
    if isinstance(a, dict) or isinstance(b, dict):
        return type(a) is type(b) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return bool(a == b)


class ArrayRecord:
    """Base of a dataclass with array fields (declare it ``@dataclass(eq=False)``): ``==`` by
    value over the fields that compare (:func:`same`), and no hash."""

    __slots__ = ()
    __hash__ = None  # type: ignore[assignment]

    def __eq__(self, other) -> bool:
        if other.__class__ is not self.__class__:
            return NotImplemented
        return all(same(getattr(self, f.name), getattr(other, f.name))
                   for f in dataclasses.fields(self) if f.compare)  # type: ignore[arg-type]


__all__ = ["ArrayRecord", "same"]
