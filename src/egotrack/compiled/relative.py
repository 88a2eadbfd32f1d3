"""The compiled relative model: the object the filters use.

``relative_model("A")`` (or ``relative_model(target=..., ego=..., coordinates=...)``) derives the
discrete transition F_rel of eq_discrete_time_solution (``egotrack.derive``), differentiates it
symbolically into A_k, B_k, G_k, generates batched NumPy code (``egotrack.codegen``) and caches
that code on disk. Every method takes a leading batch axis N; one target is N = 1.

Input noise and process noise (section "Solution"):
``Q_input = B_k P_ego B_k^T`` and ``Q_process = G_k V G_k^T``, with V the covariance of the
noise vector (target noises, then ego noises), held constant over the step in global axes.
"""

from __future__ import annotations

from functools import cache
from types import SimpleNamespace

import numpy as np
import sympy as sp

from .. import validation as check
from ..codegen.generate import cached_functions, default_backend, kernel
from ..errors import InputError
from ..symbolic.derive import RelativeDynamics, Variant, derive, get_variant
from ..symbolic.models import is_angle_name
from .linearization import Linearization


def _build(dyn: RelativeDynamics, lin: Linearization) -> list:
    inputs = [("xr", list(dyn.state)), ("xe", list(dyn.ego_state)), ("dt", dyn.dt)]
    parts = [
        kernel("transition", [*inputs, ("nu", list(dyn.noise))], [("F", lin.transition)]),
        kernel("mean", inputs, [("F", lin.mean)]),
        kernel("linearize", inputs, [("F", lin.mean), ("A", lin.A), ("B", lin.B), ("G", lin.G)]),
        kernel("noise_hessian", inputs, [("H", lin.hessian)]),
    ]
    # The coordinate map itself (eq_general_relative_state), at the ego's actual pose.
    xt = dyn.target_state
    kin = dyn.ego.kinematics(dyn.ego_state)
    parts += [
        kernel("to_relative", [("xt", list(xt)), ("xe", list(dyn.ego_state))],
               [("m", dyn.coordinates.forward(dyn.target, xt, kin))]),
        kernel("to_global", [("xr", list(dyn.state)), ("xe", list(dyn.ego_state))],
               [("minv", dyn.coordinates.inverse(dyn.target, dyn.state, kin))]),
    ]
    if dyn.target.motion_fn is not None:  # starting a track from position and velocity (two-point)
        p, vr, x_rel, M, _ = dyn.state_from_motion()
        parts.append(kernel("from_motion", [("p", list(p)), ("vr", list(vr)), ("xe", list(dyn.ego_state))],
                            [("x", x_rel), ("J", x_rel.jacobian(sp.Matrix.vstack(p, vr))), ("M", M)]))
    return parts


def _motion_components(dyn: RelativeDynamics) -> tuple[int, ...]:
    """Indices of the target state that the target model's ``from_motion`` determines."""
    if dyn.target.motion_fn is None:
        return ()
    p, v = sp.Matrix(sp.symbols("p_x p_y", real=True)), sp.Matrix(sp.symbols("v_x v_y", real=True))
    return tuple(i for i, e in enumerate(dyn.target.from_motion(p, v)) if e.free_symbols)


_KERNELS = ("transition", "mean", "linearize", "noise_hessian", "to_relative", "to_global")


def checked_model(value, name: str = "model") -> RelativeModel:
    """*value* if it is a :class:`RelativeModel`, else an :class:`InputError` naming *name*."""
    if not isinstance(value, RelativeModel):
        raise InputError(f"{name}: expected a RelativeModel (egotrack.relative_model(...)), got "
                         f"{type(value).__name__}")
    return value


class RelativeModel:
    """Discrete relative target dynamics with Jacobians and noise covariances, batched.

    Attributes: ``state_names`` (relative state), ``ego_state_names`` (global ego state),
    ``noise_names`` (target noises, then ego noises), ``n``, ``n_ego``, ``n_noise``,
    ``state_space`` (the identity of the relative state space, shared by its variants),
    ``kernels`` (the generated functions on already validated arrays: ``linearize(xr, xe, dt)
    -> (F, A, B, G)``, ``noise_hessian``, ``mean``, ``transition``, ``to_relative``,
    ``to_global`` and, where the target model defines ``from_motion``, ``from_motion(p, vr, xe)
    -> (x, J, M)``; the filters' hot path, no checks).
    """

    def __init__(self, dynamics: RelativeDynamics, variant: str | Variant = "exact", backend: str | None = None):
        self.dynamics = dynamics
        self.variant = get_variant(variant)
        self.name = dynamics.name
        self.backend = backend or default_backend()
        self._linearization: Linearization | None = None
        names = _KERNELS + (("from_motion",) if dynamics.target.motion_fn is not None else ())
        fns = cached_functions(dynamics.key(self.variant), lambda: _build(dynamics, self.linearization()), names,
                               backend=self.backend)
        self.kernels = SimpleNamespace(**{n: fns[n] for n in names})
        #: Indices of the target state that ``from_motion`` determines (empty if not defined).
        self.motion_components = _motion_components(dynamics)
        self.state_space = dynamics.state_space
        self.target_state_names = tuple(dynamics.target.state_names)
        self.state_names = tuple(dynamics.state_names)
        self.ego_state_names = tuple(dynamics.ego_state_names)
        self.noise_names = tuple(dynamics.noise_names)
        self.n, self.n_ego, self.n_noise = len(self.state_names), len(self.ego_state_names), len(self.noise_names)
        #: Indices of angle components of the relative state (wrapped to (-pi, pi] by filters).
        self.angle_indices = tuple(i for i, s in enumerate(self.state_names) if is_angle_name(s))

    def linearization(self) -> Linearization:
        """The symbolic transition and its derivatives (computed on first use: seconds for the
        larger models; only code generation needs it, a warm cache never does)."""
        if self._linearization is None:
            self._linearization = Linearization.of(self.dynamics.transition(self.variant), self.dynamics.state,
                                                   self.dynamics.ego_state, self.dynamics.noise, self.dynamics.dt)
        return self._linearization

    def __repr__(self) -> str:
        return f"RelativeModel({self.name!r}, variant={self.variant.name!r}, state={self.state_names})"

    def _args(self, x_rel, x_ego, dt):
        xr = check.batch("x_rel", x_rel, self.n)
        xe = check.ego_rows("x_ego", x_ego, self.n_ego, xr.shape[0])
        return xr, xe, check.steps("dt", dt, xr.shape[0])

    def transition(self, x_rel, x_ego, dt, noise=None) -> np.ndarray:
        """The discrete relative transition F_rel of eq_discrete_time_solution.

        Parameters
        ----------
        x_rel : array_like, shape (N, n)
            Relative states (``state_names``).
        x_ego : array_like, shape (N, n_ego) or (n_ego,)
            The ego's global states at the start of the step (``ego_state_names``): one per
            track, or one for every track.
        dt : float or array_like of shape (N,)
            The step (s), in (0, 1000].
        noise : array_like, shape (N, n_noise), optional
            The noise, held constant over the step (target noises, then ego noises); None: zero.

        Returns
        -------
        numpy.ndarray
            (N, n) relative states at the end of the step.

        Raises
        ------
        InputError
            For a wrong shape, a non-finite entry (the track named) or a bad step.

        Examples
        --------
        >>> import numpy as np, egotrack as et
        >>> m = et.relative_model("C")
        >>> ego = np.array([[0.0, 0.0, 0.0, 0.0, 10.0, 0.0]])       # 10 m/s straight ahead
        >>> target = np.array([[20.0, 0.0, 0.0, 0.0, 12.0, 0.0]])    # 12 m/s, same heading
        >>> m.transition(target, ego, 1.0).round(6).tolist()          # 2 m further ahead after 1 s
        [[22.0, 0.0, 0.0, 0.0, 12.0, 0.0]]
        """
        xr, xe, h = self._args(x_rel, x_ego, dt)
        if noise is None:
            return self.kernels.mean(xr, xe, h)[0]
        nu = check.batch("noise", noise, self.n_noise, xr.shape[0])
        return self.kernels.transition(xr, xe, h, nu)[0]

    def linearize(self, x_rel, x_ego, dt) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The predicted mean and the Jacobians A_k, B_k, G_k (section "Solution") in one pass.

        Parameters
        ----------
        x_rel, x_ego, dt
            As for :meth:`transition`.

        Returns
        -------
        tuple of numpy.ndarray
            F (N, n) at zero noise, A = ∂F/∂x_rel (N, n, n), B = ∂F/∂x_ego (N, n, n_ego),
            G = ∂F/∂ν (N, n, n_noise).

        Raises
        ------
        InputError
            As :meth:`transition`.
        """
        return self.kernels.linearize(*self._args(x_rel, x_ego, dt))

    def jacobians(self, x_rel, x_ego, dt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A_k (N, n, n), B_k (N, n, n_ego), G_k (N, n, n_noise) at zero noise."""
        return self.linearize(x_rel, x_ego, dt)[1:]

    def noise_hessian(self, x_rel, x_ego, dt) -> np.ndarray:
        """d^2 F / d nu_i d nu_j at zero noise, shape (N, n, n_noise, n_noise): the second-order
        noise terms that a first-order EKF leaves out (see RelativeProcess.second_order)."""
        xr, xe, h = self._args(x_rel, x_ego, dt)
        return self.kernels.noise_hessian(xr, xe, h)[0].reshape(xr.shape[0], self.n, self.n_noise, self.n_noise)

    def noise_covariances(self, x_rel, x_ego, dt, P_ego, V) -> tuple[np.ndarray, np.ndarray]:
        """The input and process noise covariances of section "Solution".

        Parameters
        ----------
        x_rel, x_ego, dt
            As for :meth:`transition`.
        P_ego : array_like
            The ego estimate's covariance, (n_ego, n_ego) or (N, n_ego, n_ego).
        V : array_like
            The noise covariance, (n_noise, n_noise) or (N, n_noise, n_noise).

        Returns
        -------
        tuple of numpy.ndarray
            Q_input = B P_ego Bᵀ and Q_process = G V Gᵀ, each (N, n, n).

        Raises
        ------
        InputError
            As :meth:`transition`, or if P_ego or V is not symmetric positive semi-definite.
        """
        xr, xe, h = self._args(x_rel, x_ego, dt)
        n = xr.shape[0]
        p_ego = check.covariance("P_ego", P_ego, self.n_ego, n)
        v = check.covariance("V", V, self.n_noise, n)
        _, _, b, g = self.kernels.linearize(xr, xe, h)
        return b @ p_ego @ np.swapaxes(b, 1, 2), g @ v @ np.swapaxes(g, 1, 2)

    def to_relative(self, x_target, x_ego) -> np.ndarray:
        """The coordinate map m(ξ_t, ξ_ego) of eq_general_relative_state.

        Parameters
        ----------
        x_target : array_like, shape (N, n_target)
            Global target states in the target model's own coordinates (``target_state_names``).
        x_ego : array_like, shape (N, n_ego) or (n_ego,)
            The ego's global states.

        Returns
        -------
        numpy.ndarray
            (N, n) relative states.

        Raises
        ------
        InputError
            For a wrong shape or a non-finite entry.
        """
        xt = check.batch("x_target", x_target, len(self.target_state_names))
        return self.kernels.to_relative(xt, check.ego_rows("x_ego", x_ego, self.n_ego, xt.shape[0]))[0]

    def to_global(self, x_rel, x_ego) -> np.ndarray:
        """The inverse map m⁻¹(ξ_rel, ξ_ego): relative states to global target states.

        Parameters
        ----------
        x_rel : array_like, shape (N, n)
            Relative states.
        x_ego : array_like, shape (N, n_ego) or (n_ego,)
            The ego's global states.

        Returns
        -------
        numpy.ndarray
            (N, n_target) global target states.

        Raises
        ------
        InputError
            For a wrong shape or a non-finite entry.
        """
        xr = check.batch("x_rel", x_rel, self.n)
        return self.kernels.to_global(xr, check.ego_rows("x_ego", x_ego, self.n_ego, xr.shape[0]))[0]

    def index(self, name: str) -> int:
        """Position of the relative state component *name*."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise InputError(f"no state {name!r}; states: {', '.join(self.state_names)}") from None


def relative_model(model: str | None = None, *, target=None, ego=None, coordinates=None,
                   variant: str | Variant = "exact", backend: str | None = None) -> RelativeModel:
    """A compiled relative model: derived (eq_cont_dynamics_general), discretised
    (eq_discrete_time_solution), differentiated and compiled, cached on disk.

    Parameters
    ----------
    model : str, optional
        One of the paper's models: ``"A"`` (white-noise jerk, pure relative), ``"B"`` (white-noise
        jerk, mixed) or ``"C"`` (CTRA, mixed CTRA coordinates).
    target, ego, coordinates : str or object, optional
        Instead of *model*: a global target model (``"wnj"``, ``"wna"``, ``"ctra"``, ``"ctrv"``
        or a :class:`~egotrack.GlobalModel`), an ego model (default ``"ctra"``) and a coordinate
        map (``"pure_relative"``, ``"mixed"``, ``"mixed_ctra"`` or a
        :class:`~egotrack.CoordinateMap`).
    variant : str
        ``"exact"`` (default: axes follow the ego's actual rotation) or ``"paper"`` (the paper's
        closed forms), see :class:`egotrack.symbolic.derive.Variant`.
    backend : str, optional
        ``"numba"`` (the default, or ``$EGOTRACK_BACKEND``) or ``"numpy"``.

    Returns
    -------
    RelativeModel
        Models named by strings are built once per process (they are immutable).

    Raises
    ------
    UnknownNameError
        For an unknown model, map, variant or backend name (the valid ones listed).
    ModelError
        For a combination the map cannot act on (e.g. a CTRA target in Cartesian coordinates).

    Examples
    --------
    >>> import egotrack as et
    >>> m = et.relative_model("C")
    >>> m.state_names
    ('x_rel', 'y_rel', 'psi_rel', 'psi_dot', 'v', 'a')
    >>> et.relative_model(target="ctrv", coordinates="mixed_ctra").n
    5
    """
    args = (model, target, ego, coordinates, variant, backend or default_backend())
    if all(a is None or isinstance(a, str) for a in args):
        return _named_model(*args)
    return RelativeModel(derive(model, target=target, ego=ego, coordinates=coordinates), variant, args[-1])


@cache
def _named_model(model, target, ego, coordinates, variant, backend) -> RelativeModel:
    return RelativeModel(derive(model, target=target, ego=ego, coordinates=coordinates), variant, backend)


__all__ = ["RelativeModel", "checked_model", "relative_model"]
