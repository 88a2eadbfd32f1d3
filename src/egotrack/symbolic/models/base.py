"""Global vehicle models: named states, named noise inputs, a symbolic vector field.

A :class:`GlobalModel` is the ``f`` of eq_target_vector_field: ``d/dt xi = f(xi, nu)`` in a
global (earth-fixed, "inertial") frame, together with

* its discrete-time-counterpart solution ``F(xi_0, t, nu)`` with the noise ``nu`` held constant
  over the step (eq_solution_CTRA for CTRA); models without one fall back to a truncated Lie
  series (exact for polynomial fields, see :func:`lie_series_solution`);
* its :class:`Kinematics`: planar position, heading, yaw rate, velocity and acceleration as
  functions of the state. The coordinate maps (``egotrack.symbolic.coordinates``) only see the ego through
  these, so any model with kinematics can play the ego.

Models are immutable and symbolic; nothing numeric happens here.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cache

import sympy as sp

from ...errors import ModelError

#: Names of the kinematic quantities of a vehicle, in the order of Kinematics.vector().
KINEMATIC_NAMES = ("px", "py", "heading", "yaw_rate", "vx", "vy", "ax", "ay", "axes_heading", "axes_rate")


@dataclass(frozen=True)
class Kinematics:
    """Planar kinematics of a vehicle, each entry a SymPy expression.

    ``heading`` is the angle of the body x axis against the global x axis, ``yaw_rate`` its
    time derivative; ``velocity`` and ``acceleration`` are over ground, in global axes.
    ``axes_heading`` and ``axes_rate`` are the heading and rotation rate of the axes that the
    relative coordinates are expressed in: the ego's own (the default, and what a model's
    kinematics return), or, in the paper's closed forms, axes turning at the constant initial
    yaw rate over a step (see ``egotrack.derive.Variant``).
    """

    position: tuple[sp.Expr, sp.Expr]
    heading: sp.Expr
    yaw_rate: sp.Expr
    velocity: tuple[sp.Expr, sp.Expr]
    acceleration: tuple[sp.Expr, sp.Expr]
    axes_heading: sp.Expr | None = None
    axes_rate: sp.Expr | None = None

    def __post_init__(self) -> None:
        if self.axes_heading is None:
            object.__setattr__(self, "axes_heading", self.heading)
        if self.axes_rate is None:
            object.__setattr__(self, "axes_rate", self.yaw_rate)

    def vector(self) -> sp.Matrix:
        """The quantities as a column, in the order of :data:`KINEMATIC_NAMES`."""
        return sp.Matrix([*self.position, self.heading, self.yaw_rate, *self.velocity, *self.acceleration,
                          self.axes_heading, self.axes_rate])

    @classmethod
    def from_vector(cls, v: Sequence[sp.Expr]) -> Kinematics:
        v = list(v)
        return cls((v[0], v[1]), v[2], v[3], (v[4], v[5]), (v[6], v[7]), *(v[8:10]))

    def with_axes(self, heading: sp.Expr, rate: sp.Expr) -> Kinematics:
        """The same kinematics expressed in other axes."""
        return Kinematics(self.position, self.heading, self.yaw_rate, self.velocity, self.acceleration, heading, rate)

    def derivative(self, order: int) -> tuple[sp.Expr, sp.Expr]:
        """Position (0), velocity (1) or acceleration (2) as a pair."""
        return (self.position, self.velocity, self.acceleration)[order]


def is_angle_name(name: str) -> bool:
    """Whether a state component is a heading angle (wrapped to (-pi, pi] by the filters):
    ``psi`` or ``psi_<suffix>`` (psi_rel, psi_ego, ...), but not its rates psi_dot, psi_ddot."""
    if name == "psi":
        return True
    return name.startswith("psi_") and not name.startswith(("psi_dot", "psi_ddot"))


Field = Callable[[sp.Matrix, sp.Matrix], sp.Matrix]
Solution = Callable[[sp.Matrix, sp.Symbol, sp.Matrix], sp.Matrix]
KinematicsFn = Callable[[sp.Matrix], Kinematics]
MotionFn = Callable[[sp.Matrix, sp.Matrix], sp.Matrix]


@dataclass(frozen=True)
class Layout:
    """How a model's state is laid out, which tells the coordinate maps what they can act on.

    ``kind == "cartesian"``: ``order`` blocks of (x, y) derivatives: position, velocity, ...
    ``kind == "heading"``: state starts with (x, y, psi); the rest is invariant under rotation.
    ``kind == "custom"``: anything else (only user-defined maps can act on it).
    """

    kind: str
    order: int = 0


@dataclass(frozen=True)
class GlobalModel:
    """A global vehicle model (eq_target_vector_field, eq_diff_eq_ego).

    The callables take SymPy column matrices, so the same definition serves as target (with
    target symbols) and as ego (with ego symbols). The first two states are always the planar
    position (x, y) in metres.
    """

    name: str
    state_names: tuple[str, ...]
    noise_names: tuple[str, ...]
    layout: Layout
    field_fn: Field
    solution_fn: Solution | None = None
    kinematics_fn: KinematicsFn | None = None
    #: The state of a vehicle at a position with a velocity over ground (both global axes) and
    #: every other component zero (no acceleration, no turning): how a track is started from
    #: a measured position and velocity (two-point initialisation). None: not defined.
    motion_fn: MotionFn | None = None
    #: Noise inputs that enter through an angle (psi_ddot); the paper's closed forms expand
    #: the solution to first order in these.
    angular_noise_names: tuple[str, ...] = ()
    description: str = ""
    latex_names: dict[str, str] = field(default_factory=dict, compare=False, hash=False)
    #: Order of the Lie series used when no closed-form solution is given.
    lie_order: int = 6

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_noises(self) -> int:
        return len(self.noise_names)

    def symbols(self, suffix: str = "") -> tuple[sp.Matrix, sp.Matrix]:
        """State and noise symbols named ``<name><suffix>`` and ``nu_<name><suffix>``."""
        xs = sp.Matrix([sp.Symbol(n + suffix, real=True) for n in self.state_names])
        nus = sp.Matrix([sp.Symbol("nu_" + n + suffix, real=True) for n in self.noise_names])
        return xs, nus

    def field(self, x: sp.Matrix, nu: sp.Matrix) -> sp.Matrix:
        """The vector field f(x, nu)."""
        out = sp.Matrix(self.field_fn(sp.Matrix(x), sp.Matrix(nu)))
        if out.shape != (self.n_states, 1):
            raise ModelError(f"model {self.name!r}: field has shape {out.shape}, expected ({self.n_states}, 1)")
        return out

    def solution(self, x0: sp.Matrix, t: sp.Expr, nu: sp.Matrix) -> sp.Matrix:
        """Discrete-time-counterpart solution F(x0, t, nu), noise constant over [0, t]."""
        if self.solution_fn is None:
            return lie_series_solution(self, sp.Matrix(x0), t, sp.Matrix(nu), self.lie_order)
        return sp.Matrix(self.solution_fn(sp.Matrix(x0), t, sp.Matrix(nu)))

    def kinematics(self, x: sp.Matrix) -> Kinematics:
        """Planar kinematics of the state x (needed to use this model as the ego)."""
        if self.kinematics_fn is None:
            raise ModelError(f"model {self.name!r} defines no kinematics, so it cannot be the ego")
        return self.kinematics_fn(sp.Matrix(x))

    def from_motion(self, position: sp.Matrix, velocity: sp.Matrix) -> sp.Matrix:
        """The state at *position* moving with *velocity* over ground, all else zero (see
        :attr:`motion_fn`)."""
        if self.motion_fn is None:
            raise ModelError(f"model {self.name!r} defines no state from position and velocity (motion_fn)")
        out = sp.Matrix(self.motion_fn(sp.Matrix(position), sp.Matrix(velocity)))
        if out.shape != (self.n_states, 1):
            raise ModelError(f"model {self.name!r}: motion_fn gives shape {out.shape}, expected ({self.n_states}, 1)")
        return out

    def definition(self) -> str:
        """A canonical text of the model (field, solution, kinematics) used as a cache key; made
        once per model (printing the expressions is a third of a warm start otherwise)."""
        text = self.__dict__.get("_definition_text")
        if text is None:
            text = self._definition()
            object.__setattr__(self, "_definition_text", text)  # a frozen dataclass: not a field, not compared
        return text

    def _definition(self) -> str:
        x, nu = self.symbols("__k")
        t = sp.Symbol("t__k", real=True)
        parts = [self.name, repr(self.state_names), repr(self.noise_names), repr(self.layout),
                 sp.srepr(self.field(x, nu)), sp.srepr(self.solution(x, t, nu)),
                 repr(self.angular_noise_names)]
        if self.kinematics_fn is not None:
            parts.append(sp.srepr(self.kinematics(x).vector()))
        if self.motion_fn is not None:
            p, v = sp.Matrix(sp.symbols("px__k py__k", real=True)), sp.Matrix(sp.symbols("vx__k vy__k", real=True))
            parts.append(sp.srepr(self.from_motion(p, v)))
        return "\n".join(parts)

    def key(self) -> str:
        """A short hash of :meth:`definition`: the identity of this model's state space."""
        return _model_key(self)

    @classmethod
    def from_expressions(
        cls,
        name: str,
        states: Sequence[sp.Symbol],
        noises: Sequence[sp.Symbol],
        field: Sequence[sp.Expr],
        *,
        layout: Layout | None = None,
        kinematics: Sequence[sp.Expr] | None = None,
        solution: Sequence[sp.Expr] | None = None,
        time: sp.Symbol | None = None,
        angular_noises: Sequence[sp.Symbol] = (),
        description: str = "",
        lie_order: int = 6,
        from_motion: MotionFn | None = None,
    ) -> GlobalModel:
        """Build a model from a user's own SymPy vector field.

        ``field`` is a list of expressions in ``states`` and ``noises``; ``kinematics`` (optional)
        the eight expressions of :data:`KINEMATIC_NAMES`; ``solution`` (optional) the closed-form
        state at ``time`` given the states as initial values. Without a solution a Lie series of
        order ``lie_order`` is used.
        """
        states, noises = tuple(states), tuple(noises)
        field_m = sp.Matrix(list(field))
        if field_m.shape != (len(states), 1):
            raise ModelError(f"model {name!r}: {len(field_m)} field components for {len(states)} states")
        free = field_m.free_symbols - set(states) - set(noises)
        if free:
            raise ModelError(f"model {name!r}: field uses symbols that are neither states nor noises: "
                             f"{sorted(map(str, free))}")

        def _sub(exprs: sp.Matrix, x: sp.Matrix, nu: sp.Matrix, extra: dict | None = None) -> sp.Matrix:
            mapping = dict(zip(states, x, strict=True)) | dict(zip(noises, nu, strict=True)) | (extra or {})
            return exprs.xreplace(mapping)

        kin_m = sp.Matrix(list(kinematics)) if kinematics is not None else None
        sol_m = sp.Matrix(list(solution)) if solution is not None else None
        if sol_m is not None and time is None:
            raise ModelError(f"model {name!r}: a solution needs the time symbol it is written in")
        return cls(
            name=name,
            state_names=tuple(str(s) for s in states),
            noise_names=tuple(str(s) for s in noises),
            layout=layout or Layout("custom"),
            field_fn=lambda x, nu: _sub(field_m, x, nu),
            solution_fn=None if sol_m is None else (lambda x0, t, nu: _sub(sol_m, x0, nu, {time: t})),
            kinematics_fn=None if kin_m is None else (
                lambda x: Kinematics.from_vector(_sub(kin_m, x, sp.zeros(len(noises), 1)))),
            angular_noise_names=tuple(str(s) for s in angular_noises),
            description=description,
            lie_order=lie_order,
            motion_fn=from_motion,
        )


@cache
def _model_key(model: GlobalModel) -> str:
    return hashlib.sha256(model.definition().encode()).hexdigest()[:20]


def lie_series_solution(model: GlobalModel, x0: sp.Matrix, t: sp.Expr, nu: sp.Matrix, order: int) -> sp.Matrix:
    """Truncated Lie series x(t) = sum_k t^k/k! L_f^k x, noise constant.

    Exact when the field is nilpotent (polynomial chains such as white-noise jerk); otherwise
    the error is O(t^(order+1)).
    """
    xs, nus = model.symbols("__lie")
    f = model.field(xs, nus)
    term = sp.Matrix(xs)
    total = sp.Matrix(xs)
    for k in range(1, order + 1):
        term = term.jacobian(xs) * f
        if term.is_zero_matrix:
            break
        total += term * t**k / sp.factorial(k)
    mapping = dict(zip(xs, x0, strict=True)) | dict(zip(nus, nu, strict=True))
    return total.xreplace(mapping)
