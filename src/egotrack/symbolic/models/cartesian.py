"""Cartesian white-noise kinematic chains: white-noise acceleration and white-noise jerk.

A chain of order K has K blocks of planar derivatives (position, velocity, ...) and the
K-th derivative driven by white noise held constant over a step (LiJilkov03). K = 2 is the
white-noise-acceleration (constant velocity) model, K = 3 the white-noise-jerk model of the
paper's models A and B. Their solutions are exact polynomials.
"""

from __future__ import annotations

import sympy as sp

from .base import GlobalModel, Kinematics, Layout

_DERIVATIVE_SUFFIX = ("", "_dot", "_ddot", "_dddot")


def _state_names(order: int) -> tuple[str, ...]:
    return tuple(axis + _DERIVATIVE_SUFFIX[k] for k in range(order) for axis in ("x", "y"))


def _field(order: int):
    def field(x: sp.Matrix, nu: sp.Matrix) -> sp.Matrix:
        return sp.Matrix([*x[2:], nu[0], nu[1]])

    return field


def _solution(order: int):
    def solution(x0: sp.Matrix, t: sp.Expr, nu: sp.Matrix) -> sp.Matrix:
        out = []
        for block in range(order):
            for axis in range(2):
                terms = [x0[2 * j + axis] * t ** (j - block) / sp.factorial(j - block) for j in range(block, order)]
                terms.append(nu[axis] * t ** (order - block) / sp.factorial(order - block))
                out.append(sp.Add(*terms))
        return sp.Matrix(out)

    return solution


def _kinematics(order: int):
    def kinematics(x: sp.Matrix) -> Kinematics:
        vx, vy = x[2], x[3]
        ax, ay = (x[4], x[5]) if order >= 3 else (sp.Integer(0), sp.Integer(0))
        # Heading of the velocity (a point mass has no other), and its rate.
        return Kinematics((x[0], x[1]), sp.atan2(vy, vx), (vx * ay - vy * ax) / (vx**2 + vy**2), (vx, vy), (ax, ay))

    return kinematics


def _from_motion(order: int):
    def from_motion(p: sp.Matrix, v: sp.Matrix) -> sp.Matrix:
        return sp.Matrix([*p, *v, *([sp.Integer(0)] * (2 * order - 4))])

    return from_motion


def cartesian_chain(order: int, name: str, noise: str, description: str) -> GlobalModel:
    """White-noise driven planar chain with ``order`` derivative blocks, noise ``<noise>_x/y``."""
    return GlobalModel(
        name=name,
        state_names=_state_names(order),
        noise_names=(f"{noise}_x", f"{noise}_y"),
        layout=Layout("cartesian", order),
        field_fn=_field(order),
        solution_fn=_solution(order),
        kinematics_fn=_kinematics(order),
        motion_fn=_from_motion(order),
        description=description,
    )


WHITE_NOISE_JERK = cartesian_chain(
    3, "wnj", "jerk", "white-noise jerk, state (x, y, x_dot, y_dot, x_ddot, y_ddot), noise (jerk_x, jerk_y)")
WHITE_NOISE_ACCELERATION = cartesian_chain(
    2, "wna", "acc", "white-noise acceleration (constant velocity), state (x, y, x_dot, y_dot), noise (acc_x, acc_y)")
