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
        """The linearisation of *f* in *state*, *ego* and *noise* (symbols) with step *dt*.

        The state and ego derivatives are taken of F at nu = 0 (the noise does not depend on them,
        so substituting first is exact, and the expression differentiated is smaller), and the
        second noise derivatives from the first ones, each pair once (symmetric): 15.0 s -> 5.6 s
        for the six relative models A, B, C in both variants, the same functions to within
        3e-15 relative at random points (measured 2026-12-20)."""
        state, ego, noise = tuple(state), tuple(ego), tuple(noise)
        zero = dict.fromkeys(noise, 0)
        n, q = len(state), len(noise)
        mean = f.xreplace(zero)
        g = f.jacobian(list(noise))  # dF/dnu at nu, for the second derivatives
        hess = sp.zeros(n, q * q)
        for k in range(n):
            for i in range(q):
                for j in range(i, q):
                    hess[k, i * q + j] = hess[k, j * q + i] = sp.diff(g[k, i], noise[j]).xreplace(zero)
        b = mean.jacobian(list(ego)) if ego else sp.zeros(n, 0)
        return cls(state, ego, noise, dt, f, mean, mean.jacobian(list(state)), b, g.xreplace(zero), hess)
