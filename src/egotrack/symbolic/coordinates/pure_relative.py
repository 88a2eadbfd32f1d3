"""Pure relative (ego-fixed, body) coordinates of model A (app_rotations).

For a Cartesian target of K derivative blocks (position, velocity, acceleration, ...), with
Delta_j the j-th derivative of (target - ego) over ground, the relative state is

    rel_i = sum_{j <= i} binom(i, j) r^{(i-j)} Delta_j,

the i-th time derivative of ``r(theta) (p_t - p_ego)`` seen from the ego: for K = 3 this is
the paper's matrix M = [[r, 0, 0], [r_dot, r, 0], [r_ddot, 2 r_dot, r]]. The derivatives of the
rotation are taken at the ego's current yaw rate omega, ``r^{(k)} = omega^k d^k r / d theta^k``
(so ``r_ddot = -omega^2 r``): the frame's angular acceleration is not part of the map. In CTRA
it is the white noise psi_ddot, held constant over one step and redrawn at the next; putting
it into m would make the relative state jump at every step boundary. The chain rule in
``egotrack.derive`` still accounts for the yaw rate changing during the step.
"""

from __future__ import annotations

import sympy as sp

from ..models.base import GlobalModel, Kinematics
from .base import CoordinateMap, rotation

_SUFFIX = ("", "_dot", "_ddot", "_dddot")


def _rotation_derivatives(theta: sp.Expr, omega: sp.Expr, order: int) -> list[sp.Matrix]:
    th = sp.Dummy("theta", real=True)
    r = rotation(th)
    out = []
    for k in range(order):
        out.append((omega**k * sp.diff(r, th, k)).xreplace({th: theta}))
    return out


class PureRelative(CoordinateMap):
    name = "pure_relative"
    description = "needs a Cartesian target model (wna, wnj); state: ego-frame position and its derivatives"

    def accepts(self, target: GlobalModel) -> bool:
        return target.layout.kind == "cartesian" and 1 <= target.layout.order <= 3

    def state_names(self, target: GlobalModel) -> tuple[str, ...]:
        return tuple(a + _SUFFIX[k] for k in range(target.layout.order) for a in ("x", "y"))

    def forward(self, target: GlobalModel, xt: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        self.check(target)
        order = target.layout.order
        rs = _rotation_derivatives(ego.axes_heading, ego.axes_rate, order)
        deltas = [sp.Matrix(xt[2 * j:2 * j + 2]) - sp.Matrix(ego.derivative(j)) for j in range(order)]
        blocks = [sp.Add(*[sp.binomial(i, j) * rs[i - j] * deltas[j] for j in range(i + 1)], evaluate=True)
                  if i else rs[0] * deltas[0] for i in range(order)]
        return sp.Matrix.vstack(*blocks)

    def inverse(self, target: GlobalModel, xr: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        self.check(target)
        order = target.layout.order
        rs = _rotation_derivatives(ego.axes_heading, ego.axes_rate, order)
        r_t = rs[0].T
        deltas: list[sp.Matrix] = []
        for i in range(order):
            rest = sp.Matrix(xr[2 * i:2 * i + 2])
            for j in range(i):
                rest -= sp.binomial(i, j) * rs[i - j] * deltas[j]
            deltas.append(r_t * rest)
        return sp.Matrix.vstack(*[deltas[j] + sp.Matrix(ego.derivative(j)) for j in range(order)])
