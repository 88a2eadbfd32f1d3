"""The paper's printed relative vector fields, transcribed as SymPy expressions.

These are references to compare egotrack's derivation with; they are not used for
estimation. Symbols follow :class:`egotrack.derive.RelativeDynamics` (``psi_ego`` etc. are the
ego's values at the start of the step, ``t`` the time since then). The verdicts on where they
differ from the derivation are in ``docs/paper-discrepancies.md``.
"""

from __future__ import annotations

import sympy as sp

_R = {"real": True}
x, y, xd, yd, xdd, ydd = sp.symbols("x y x_dot y_dot x_ddot y_ddot", **_R)
x_rel, y_rel, psi_rel, psi_dot, v, a = sp.symbols("x_rel y_rel psi_rel psi_dot v a", **_R)
psi0, w0, v0, a0 = sp.symbols("psi_ego psi_dot_ego v_ego a_ego", **_R)
n_pe, n_ae = sp.symbols("nu_psi_ddot_ego nu_a_dot_ego", **_R)
n_jx, n_jy = sp.symbols("nu_jerk_x nu_jerk_y", **_R)
n_pt, n_at = sp.symbols("nu_psi_ddot nu_a_dot", **_R)
t = sp.Symbol("t", nonnegative=True)
_half = sp.Rational(1, 2)


def field_A() -> sp.Matrix:
    """eq_pure_relative_highest_derivative (model A, pure relative, white-noise jerk)."""
    th = w0 * t + psi0
    x3 = (-n_ae + 3 * w0 * ydd + _half * w0**2 * n_ae * t**2 + w0**2 * a0 * t
          - w0**3 * y + w0**2 * v0 + 2 * n_pe * w0 * t**3 * n_ae
          + 3 * n_pe * w0 * t**2 * a0 + 2 * n_pe * w0 * t * v0 + 3 * w0**2 * xd
          + sp.cos(th) * n_jy + sp.sin(th) * n_jx)
    y3 = (sp.Rational(1, 4) * n_pe * w0**2 * t**4 * n_ae + _half * n_pe * w0**2 * t**3 * a0
          + _half * n_pe * w0**2 * t**2 * v0 + w0**3 * x + 3 * w0**2 * yd
          - 2 * w0 * a0 - n_pe * v0 - 3 * w0 * xdd
          - 2 * w0 * n_ae * t - 3 * n_pe * n_ae * t**2 - 3 * n_pe * a0 * t
          + sp.cos(th) * n_jx - sp.sin(th) * n_jy)
    return sp.Matrix([xd, yd, xdd, ydd, x3, y3])


def field_B() -> sp.Matrix:
    """eq_mixed_white_noise_jerk_vector_field (model B, mixed, white-noise jerk)."""
    th = w0 * t + psi0
    return sp.Matrix([
        w0 * y + xd - v0 - _half * n_ae * t**2 - a0 * t,
        -w0 * x + yd - _half * n_pe * a0 * t**3 - _half * n_pe * v0 * t**2,
        yd * w0 + xdd,
        -xd * w0 + ydd,
        ydd * w0 + sp.cos(th) * n_jx + sp.sin(th) * n_jy,
        -xdd * w0 - sp.sin(th) * n_jx + sp.cos(th) * n_jy,
    ])


def field_C() -> sp.Matrix:
    """eq_CTRA_mixed_vector_field (model C, mixed CTRA)."""
    return sp.Matrix([
        y_rel * w0 + v * sp.cos(psi_rel + n_pe * t**2 / 2) - n_ae * t**2 / 2 - a0 * t - v0,
        -x_rel * w0 + v * sp.sin(psi_rel + n_pe * t**2 / 2) - n_pe * (t**3 * a0 + t**2 * v0) / 2,
        psi_dot - n_pe * t - w0,
        n_pt,
        a,
        n_at,
    ])


PRINTED_FIELDS = {"A": field_A, "B": field_B, "C": field_C}
