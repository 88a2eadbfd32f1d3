"""A compiled global model: its discrete-time-counterpart solution with Jacobians, batched.

Used by the ego estimator (CTRA in global coordinates) and by the simulator. The same code
generation path as the relative models (``egotrack.codegen``).
"""

from __future__ import annotations

import hashlib
from types import SimpleNamespace

import numpy as np
import sympy as sp

from .. import validation as check
from ..codegen.generate import cached_functions, default_backend, kernel
from ..symbolic.derive import DERIVATION_VERSION
from ..symbolic.models import GlobalModel, get_model, is_angle_name
from .linearization import Linearization


class GlobalTransition:
    """F(x, dt, nu) of a global model, and (F, A = dF/dx, G = dF/dnu) at nu = 0.

    ``state_space`` is the model's identity (:meth:`GlobalModel.key`); ``kernels`` holds the
    generated ``transition(x, dt, nu)`` and ``linearize(x, dt) -> (F, A, G)`` on already
    validated arrays (the filters' hot path, no checks)."""

    def __init__(self, model: GlobalModel | str = "ctra", backend: str | None = None):
        self.model = get_model(model)
        self.backend = backend or default_backend()
        self.state_names = self.model.state_names
        self.noise_names = self.model.noise_names
        self.n, self.n_noise = self.model.n_states, self.model.n_noises
        key = "global-" + hashlib.sha256((DERIVATION_VERSION + self.model.definition()).encode()).hexdigest()[:20]
        self.key = key
        self._linearization: Linearization | None = None
        fns = cached_functions(key, self._build, ("transition", "linearize"), backend=self.backend)
        self.kernels = SimpleNamespace(transition=fns["transition"], linearize=fns["linearize"])
        self.state_space = self.model.key()
        self.angle_indices = tuple(i for i, s in enumerate(self.state_names) if is_angle_name(s))

    def linearization(self) -> Linearization:
        """The symbolic solution and its derivatives (computed on first use)."""
        if self._linearization is None:
            x, nu = self.model.symbols()
            dt = sp.Symbol("dt", positive=True)
            self._linearization = Linearization.of(self.model.solution(x, dt, nu), x, (), nu, dt)
        return self._linearization

    def _build(self) -> list:
        lin = self.linearization()
        x, nu = list(lin.state), list(lin.noise)
        return [
            kernel("transition", [("x", x), ("dt", lin.dt), ("nu", nu)], [("F", lin.transition)]),
            kernel("linearize", [("x", x), ("dt", lin.dt)], [("F", lin.mean), ("A", lin.A), ("G", lin.G)]),
        ]

    def transition(self, x, dt, noise=None) -> np.ndarray:
        xs = check.batch("x", x, self.n)
        h = check.steps("dt", dt, xs.shape[0])
        nu = np.zeros((xs.shape[0], self.n_noise)) if noise is None else check.batch("noise", noise, self.n_noise,
                                                                                     xs.shape[0])
        return self.kernels.transition(xs, h, nu)[0]

    def linearize(self, x, dt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xs = check.batch("x", x, self.n)
        return self.kernels.linearize(xs, check.steps("dt", dt, xs.shape[0]))
