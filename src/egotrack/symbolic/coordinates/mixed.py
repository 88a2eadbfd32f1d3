"""Mixed coordinates: relative position in the ego frame, the rest over ground (models B, C).

``Mixed`` (model B): ``(r (p_t - p_ego), r v_t, r a_t, ...)`` = R (xi_t - Pi xi_ego) with
Pi = diag(1, 1, 0, ...): velocities and accelerations are inertial, rotated into ego axes.

``MixedCTRA`` (model C): for a heading-type target (x, y, psi, rest...):
``(r (p_t - p_ego), psi_t - psi_ego, rest)`` = R~ (xi_t - Pi xi_ego), Pi = diag(1, 1, 1, 0, ...).
"""

from __future__ import annotations

import sympy as sp

from ..models.base import GlobalModel, Kinematics
from .base import CoordinateMap, rotation

_SUFFIX = ("", "_dot", "_ddot", "_dddot")


class Mixed(CoordinateMap):
    name = "mixed"
    description = ("needs a Cartesian target model (wna, wnj); "
                   "state: ego-frame position, over-ground derivatives in ego axes")

    def accepts(self, target: GlobalModel) -> bool:
        return target.layout.kind == "cartesian" and target.layout.order >= 1

    def state_names(self, target: GlobalModel) -> tuple[str, ...]:
        return tuple(a + _SUFFIX[k] for k in range(target.layout.order) for a in ("x", "y"))

    def forward(self, target: GlobalModel, xt: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        self.check(target)
        r = rotation(ego.axes_heading)
        blocks = [r * (sp.Matrix(xt[0:2]) - sp.Matrix(ego.position))]
        blocks += [r * sp.Matrix(xt[2 * j:2 * j + 2]) for j in range(1, target.layout.order)]
        return sp.Matrix.vstack(*blocks)

    def inverse(self, target: GlobalModel, xr: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        self.check(target)
        r_t = rotation(ego.axes_heading).T
        blocks = [r_t * sp.Matrix(xr[0:2]) + sp.Matrix(ego.position)]
        blocks += [r_t * sp.Matrix(xr[2 * j:2 * j + 2]) for j in range(1, target.layout.order)]
        return sp.Matrix.vstack(*blocks)


class MixedCTRA(CoordinateMap):
    name = "mixed_ctra"
    description = ("needs a heading-type target model (ctra, ctrv); "
                   "state: ego-frame position, relative heading, the rest over ground")

    def accepts(self, target: GlobalModel) -> bool:
        return target.layout.kind == "heading"

    def state_names(self, target: GlobalModel) -> tuple[str, ...]:
        return ("x_rel", "y_rel", "psi_rel", *target.state_names[3:])

    def forward(self, target: GlobalModel, xt: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        self.check(target)
        pos = rotation(ego.axes_heading) * (sp.Matrix(xt[0:2]) - sp.Matrix(ego.position))
        return sp.Matrix([*pos, xt[2] - ego.heading, *xt[3:]])

    def inverse(self, target: GlobalModel, xr: sp.Matrix, ego: Kinematics) -> sp.Matrix:
        self.check(target)
        pos = rotation(ego.axes_heading).T * sp.Matrix(xr[0:2]) + sp.Matrix(ego.position)
        return sp.Matrix([*pos, xr[2] + ego.heading, *xr[3:]])
