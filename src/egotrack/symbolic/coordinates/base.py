"""Coordinate maps m (eq_general_relative_state): global target state + ego -> relative state.

A map sees the ego only through its :class:`~egotrack.models.Kinematics` (position, heading,
yaw rate, velocity, acceleration), so one map serves every ego model. It must be invertible in
the target state for fixed ego kinematics; :meth:`CoordinateMap.inverse` is that inverse.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import sympy as sp

from ...errors import ModelError
from ..models.base import GlobalModel, Kinematics


def rotation(theta: sp.Expr) -> sp.Matrix:
    """The 2-D rotation r of eq_2d_rotation: global axes -> axes of a frame at heading theta."""
    c, s = sp.cos(theta), sp.sin(theta)
    return sp.Matrix([[c, s], [-s, c]])


class CoordinateMap(ABC):
    """A coordinate map m(xi_t, ego) and its inverse in xi_t."""

    name: str
    description: str

    @abstractmethod
    def accepts(self, target: GlobalModel) -> bool:
        """Whether the map can act on states of *target*."""

    @abstractmethod
    def state_names(self, target: GlobalModel) -> tuple[str, ...]:
        """Names of the relative state components."""

    @abstractmethod
    def forward(self, target: GlobalModel, xt: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        """xi_rel = m(xi_t, ego)."""

    @abstractmethod
    def inverse(self, target: GlobalModel, xr: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        """xi_t = m^-1(xi_rel, ego)."""

    def check(self, target: GlobalModel) -> None:
        if not self.accepts(target):
            raise ModelError(
                f"coordinate map {self.name!r} cannot act on target model {target.name!r} "
                f"(layout {target.layout.kind}); {self.description}")

    def definition(self, target: GlobalModel) -> str:
        """Canonical text of the map for *target* (a cache key); made once per map and target."""
        memo, key = self.__dict__.setdefault("_definitions", {}), target.definition()
        if key not in memo:
            memo[key] = self._definition(target)
        return memo[key]

    def _definition(self, target: GlobalModel) -> str:
        xt, _ = target.symbols("__m")
        xr = sp.Matrix([sp.Symbol(n + "__r", real=True) for n in self.state_names(target)])
        kin = Kinematics.from_vector([sp.Symbol(f"k{i}__m", real=True) for i in range(10)])
        return "\n".join([self.name, repr(self.state_names(target)),
                          sp.srepr(self.forward(target, xt, kin)), sp.srepr(self.inverse(target, xr, kin))])


class FunctionMap(CoordinateMap):
    """A user-defined coordinate map from two Python callables over SymPy matrices.

    ``forward(xt, ego)`` and ``inverse(xr, ego)`` receive the target state (or relative state)
    as a column and the ego :class:`Kinematics`; ``names`` are the relative state names.
    """

    def __init__(self, name: str, names: Sequence[str],
                 forward: Callable[[sp.Matrix, Kinematics], sp.Matrix],
                 inverse: Callable[[sp.Matrix, Kinematics], sp.Matrix],
                 accepts: Callable[[GlobalModel], bool] | None = None, description: str = "user-defined map"):
        self.name, self.description = name, description
        self._names, self._forward, self._inverse = tuple(names), forward, inverse
        self._accepts = accepts or (lambda target: target.n_states == len(self._names))

    def accepts(self, target: GlobalModel) -> bool:
        return self._accepts(target)

    def state_names(self, target: GlobalModel) -> tuple[str, ...]:
        return self._names

    def forward(self, target: GlobalModel, xt: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        return sp.Matrix(self._forward(sp.Matrix(xt), ego))

    def inverse(self, target: GlobalModel, xr: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        return sp.Matrix(self._inverse(sp.Matrix(xr), ego))
