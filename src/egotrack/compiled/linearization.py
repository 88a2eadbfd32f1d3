"""The symbolic linearisation of a discrete transition, shared by the compiled models' functions
and the fused filter kernels (:mod:`egotrack.filters.kernels`)."""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp


@dataclass(frozen=True)
class Linearization:
    """F(x, x_ego, dt, nu) of eq_discrete_time_solution and its derivatives at nu = 0.

    ``state``, ``ego``, ``noise`` are the symbols (``ego`` empty for a global model), ``dt`` the
    step; ``transition`` is F with the noise, ``mean`` F at nu = 0, ``A = dF/dx``,
    ``B = dF/dx_ego`` (n x 0 for a global model), ``G = dF/dnu`` and ``hessian`` the second noise
    derivatives d^2 F_k / d nu_i d nu_j as an (n, q*q) matrix, all at nu = 0."""

    state: tuple
    ego: tuple
    noise: tuple
    dt: sp.Symbol
    transition: sp.Matrix
    mean: sp.Matrix
    A: sp.Matrix
    B: sp.Matrix
    G: sp.Matrix
    hessian: sp.Matrix

    @classmethod
    def of(cls, f: sp.Matrix, state, ego, noise, dt) -> Linearization:
        state, ego, noise = tuple(state), tuple(ego), tuple(noise)
        zero = dict.fromkeys(noise, 0)
        q = len(noise)
        hess = sp.Matrix(len(state), q * q, lambda k, ij: sp.diff(f[k], noise[ij // q], noise[ij % q]))
        b = f.jacobian(list(ego)).xreplace(zero) if ego else sp.zeros(len(state), 0)
        return cls(state, ego, noise, dt, f, f.xreplace(zero), f.jacobian(list(state)).xreplace(zero), b,
                   f.jacobian(list(noise)).xreplace(zero), hess.xreplace(zero))
