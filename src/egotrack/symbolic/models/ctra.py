"""Constant turn rate and acceleration (CTRA) and constant turn rate and velocity (CTRV).

CTRA (app_CTRA_model, eq_diff_eq_ego): state (x, y, psi, psi_dot, v, a), noise
(psi_ddot, a_dot), ``d/dt = (v cos psi, v sin psi, psi_dot, nu_psi_ddot, a, nu_a_dot)``.
CTRV drops the acceleration: state (x, y, psi, psi_dot, v), noise (psi_ddot, v_dot).

Discrete-time counterpart (eq_solution_CTRA), noise held constant over [0, t]:
heading, yaw rate, speed and acceleration are polynomials in t, and the position is

    p(t) = p0 + int_0^t v(s) (cos psi(s), sin psi(s)) ds,
    psi(s) = psi0 + psi_dot0 s + nu_psi_ddot s^2 / 2,   v(s) = v0 + a0 s + nu_a_dot s^2 / 2.

The paper notes that this integral contains Fresnel integrals and has a removable singularity
at psi_dot = 0. egotrack evaluates it with Gauss-Legendre quadrature on [0, t] instead: the
integrand is entire, so the rule converges geometrically and has no singularity at all. The
error of the n-point rule is bounded by

    |E| <= t^(2n+1) (n!)^4 / ((2n+1) ((2n)!)^3) * max |d^(2n)/ds^(2n) integrand|
         ~ |v| t (Omega t)^(2n) (n!)^4 / ((2n+1) ((2n)!)^3),   Omega = max |d psi / ds|,

which for n = 8 is below 1e-18 |v| t for Omega t <= 2 rad and below 1e-13 |v| t for
Omega t <= 4 rad (40 ms steps at 2 rad/s have Omega t = 0.08). The quadrature is a finite sum
of SymPy terms, so it differentiates symbolically and compiles like everything else.
:func:`closed_form_displacement` gives the textbook closed form (no psi_ddot noise) with
its Taylor branch near psi_dot = 0, used by the tests as an independent reference.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from .base import GlobalModel, Kinematics, Layout

#: Number of Gauss-Legendre nodes of the position integral (see the module docstring).
QUADRATURE_NODES = 8


def _gauss_legendre_unit(n: int) -> list[tuple[sp.Float, sp.Float]]:
    """Nodes and weights of the n-point Gauss-Legendre rule on [0, 1] as SymPy floats."""
    nodes, weights = np.polynomial.legendre.leggauss(n)
    return [(sp.Float(repr(float((x + 1.0) / 2.0)), 17), sp.Float(repr(float(w / 2.0)), 17))
            for x, w in zip(nodes, weights, strict=True)]


_RULE = _gauss_legendre_unit(QUADRATURE_NODES)


def _displacement(psi0, psi_dot0, psi_ddot, v0, a0, a_dot, t) -> tuple[sp.Expr, sp.Expr]:
    """int_0^t v(s) (cos psi(s), sin psi(s)) ds by Gauss-Legendre quadrature (symbolic sum)."""
    dx, dy = [], []
    for node, weight in _RULE:
        s = node * t
        heading = psi0 + psi_dot0 * s + psi_ddot * s**2 / 2
        speed = v0 + a0 * s + a_dot * s**2 / 2
        dx.append(weight * speed * sp.cos(heading))
        dy.append(weight * speed * sp.sin(heading))
    return t * sp.Add(*dx), t * sp.Add(*dy)


def _ctra_field(x: sp.Matrix, nu: sp.Matrix) -> sp.Matrix:
    _, _, psi, psi_dot, v, a = x
    return sp.Matrix([v * sp.cos(psi), v * sp.sin(psi), psi_dot, nu[0], a, nu[1]])


def _ctra_solution(x0: sp.Matrix, t: sp.Expr, nu: sp.Matrix) -> sp.Matrix:
    px, py, psi, psi_dot, v, a = x0
    dx, dy = _displacement(psi, psi_dot, nu[0], v, a, nu[1], t)
    return sp.Matrix([
        px + dx,
        py + dy,
        psi + psi_dot * t + nu[0] * t**2 / 2,
        psi_dot + nu[0] * t,
        v + a * t + nu[1] * t**2 / 2,
        a + nu[1] * t,
    ])


def _ctra_kinematics(x: sp.Matrix) -> Kinematics:
    px, py, psi, psi_dot, v, a = x
    c, s = sp.cos(psi), sp.sin(psi)
    return Kinematics((px, py), psi, psi_dot, (v * c, v * s), (a * c - v * psi_dot * s, a * s + v * psi_dot * c))


def _ctrv_field(x: sp.Matrix, nu: sp.Matrix) -> sp.Matrix:
    _, _, psi, psi_dot, v = x
    return sp.Matrix([v * sp.cos(psi), v * sp.sin(psi), psi_dot, nu[0], nu[1]])


def _ctrv_solution(x0: sp.Matrix, t: sp.Expr, nu: sp.Matrix) -> sp.Matrix:
    px, py, psi, psi_dot, v = x0
    dx, dy = _displacement(psi, psi_dot, nu[0], v, nu[1], 0, t)
    return sp.Matrix([px + dx, py + dy, psi + psi_dot * t + nu[0] * t**2 / 2, psi_dot + nu[0] * t, v + nu[1] * t])


def _ctrv_kinematics(x: sp.Matrix) -> Kinematics:
    return _ctra_kinematics(sp.Matrix([*x, sp.Integer(0)]))


def _heading_from_motion(extra: int):
    """(x, y, psi, psi_dot = 0, v, zeros...): heading and speed of the velocity over ground."""
    def from_motion(p: sp.Matrix, vel: sp.Matrix) -> sp.Matrix:
        vx, vy = vel
        return sp.Matrix([*p, sp.atan2(vy, vx), 0, sp.sqrt(vx**2 + vy**2), *([sp.Integer(0)] * extra)])

    return from_motion


CTRA = GlobalModel(
    name="ctra",
    state_names=("x", "y", "psi", "psi_dot", "v", "a"),
    noise_names=("psi_ddot", "a_dot"),
    layout=Layout("heading"),
    field_fn=_ctra_field,
    solution_fn=_ctra_solution,
    kinematics_fn=_ctra_kinematics,
    motion_fn=_heading_from_motion(1),
    angular_noise_names=("psi_ddot",),
    description="constant turn rate and acceleration, state (x, y, psi, psi_dot, v, a), noise (psi_ddot, a_dot)",
)

CTRV = GlobalModel(
    name="ctrv",
    state_names=("x", "y", "psi", "psi_dot", "v"),
    noise_names=("psi_ddot", "v_dot"),
    layout=Layout("heading"),
    field_fn=_ctrv_field,
    solution_fn=_ctrv_solution,
    kinematics_fn=_ctrv_kinematics,
    motion_fn=_heading_from_motion(0),
    angular_noise_names=("psi_ddot",),
    description="constant turn rate and velocity (CTRA with a = 0), state (x, y, psi, psi_dot, v), "
                "noise (psi_ddot, v_dot)",
)


def ctra_to_cartesian(x: sp.Matrix) -> sp.Matrix:
    """CTRA state -> (x, y, x_dot, y_dot, x_ddot, y_ddot) over ground: the ego of models A and B."""
    k = _ctra_kinematics(sp.Matrix(x))
    return sp.Matrix([*k.position, *k.velocity, *k.acceleration])


def closed_form_displacement(psi, psi_dot, v, a, t, *, taylor_below: float = 0.05, taylor_order: int = 9):
    """Closed-form CTRA displacement (no psi_ddot noise) in NumPy, a reference for tests.

    ``int_0^t (v + a s)(cos, sin)(psi + w s) ds`` is, for w != 0,
    ``((v + a t) sin(psi + w t) - v sin psi)/w + a (cos(psi + w t) - cos psi)/w^2`` (x) and
    ``-((v + a t) cos(psi + w t) - v cos psi)/w + a (sin(psi + w t) - sin psi)/w^2`` (y).
    Both are bounded at w = 0 but lose about eps / (w t)^2 of relative precision to
    cancellation there (the paper's "inessential singularity"). For |w t| < ``taylor_below``
    the Taylor series in w is used instead, ``sum_k w^k/k! cos^(k)(psi) int (v + a s) s^k ds``
    up to ``taylor_order`` (error below (w t)^(order+1)/(order+1)! |v t|).
    """
    psi, w, v, a, t = np.broadcast_arrays(*(np.asarray(q, dtype=float) for q in (psi, psi_dot, v, a, t)))
    small = np.abs(w * t) < taylor_below
    ws = np.where(small, 1.0, w)
    p1 = psi + ws * t
    dx = ((v + a * t) * np.sin(p1) - v * np.sin(psi)) / ws + a * (np.cos(p1) - np.cos(psi)) / ws**2
    dy = (-(v + a * t) * np.cos(p1) + v * np.cos(psi)) / ws + a * (np.sin(p1) - np.sin(psi)) / ws**2
    tx, ty = np.zeros_like(dx), np.zeros_like(dy)
    fact = 1.0
    for k in range(taylor_order + 1):
        fact *= max(k, 1)
        moment = v * t ** (k + 1) / (k + 1) + a * t ** (k + 2) / (k + 2)
        coef = w**k / fact * moment
        tx += coef * np.cos(psi + k * np.pi / 2)
        ty += coef * np.sin(psi + k * np.pi / 2)
    return np.where(small, tx, dx), np.where(small, ty, dy)
