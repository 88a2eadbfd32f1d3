"""Measurement models: exteroceptive (relative position, radar) and proprioceptive (ego).

A :class:`Sensor` is ``z = h(x, aux) + w``, ``w ~ N(0, R)``, with ``x`` the filter's state and
``aux`` an optional second input (the ego state, for exteroceptive sensors whose output depends
on the ego's motion). Its functions are SymPy expressions compiled by ``egotrack.codegen``,
so ``h``, ``H = dh/dx`` and ``H_aux = dh/daux`` are exact and batched.

Exteroceptive sensors are written against the *relative kinematics* of a model (target position
relative to the ego, in ego axes, and target-minus-ego velocity over ground, in ego axes),
which :func:`relative_kinematics` derives from the map, so the same radar serves A, B and C:

* :func:`relative_position` — Cartesian (x, y) in ego axes (lidar/camera-like, the paper's);
* :func:`radar` — range, azimuth and range rate. The range rate is d|p|/dt; the frame's
  rotation term (-omega x p) is perpendicular to p and drops out, so it equals the projection of
  the over-ground velocity difference on the line of sight: it depends on the ego's speed in
  mixed coordinates (models B, C), which is why radar has an ego Jacobian ``H_aux``.

Proprioceptive sensors (:func:`proprioceptive`) act on the global CTRA ego state: yaw rate,
speed, longitudinal acceleration and lateral acceleration v * psi_dot, each optional.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from . import validation as check
from .codegen.generate import cached_functions, kernel
from .errors import InputError, ModelError
from .geometry import wrap_angle
from .symbolic.coordinates import rotation
from .symbolic.derive import DERIVATION_VERSION, RelativeDynamics, cached_matrices, tidy
from .symbolic.models import CTRA, GlobalModel


@dataclass(frozen=True)
class SensorSymbols:
    """h as SymPy expressions: ``h`` (m x 1) in the symbols ``state`` and ``aux``."""

    h: sp.Matrix
    state: tuple
    aux: tuple


@dataclass(frozen=True, eq=False)
class Sensor:
    """A compiled measurement model over batched states.

    Attributes: ``name``, ``component_names`` (m of them), ``R`` (m, m) the measurement noise
    covariance (symmetric positive definite, checked), ``n_state`` and ``n_aux`` (the widths of
    the state and of the second input, the ego state; 0 if none), ``angle_components`` (indices
    wrapped to (-pi, pi]), ``kernel`` (the generated function ``(x, aux) -> (h, H, H_aux)`` on
    arrays that are already validated: the filters' hot path) and ``state_space`` (the identity
    of the state space x lives in, :attr:`egotrack.RelativeModel.state_space` or
    :attr:`egotrack.compiled.GlobalTransition.state_space`; None: unchecked). Filters refuse a
    sensor whose state space is not theirs."""

    name: str
    component_names: tuple[str, ...]
    R: np.ndarray
    n_state: int
    n_aux: int
    angle_components: tuple[int, ...] = ()
    kernel: object = field(default=None, repr=False)
    state_space: str | None = None
    #: A hash of the sensor's definition (its measurement function and names).
    key: str = ""
    #: The measurement function h(x, aux) as SymPy expressions (for the fused filter kernels).
    symbolic: SensorSymbols | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        R = check.covariance(f"sensor {self.name!r}: R", self.R, len(self.component_names), 1, definite=True)[0]
        R = np.array(R, dtype=float)
        R.flags.writeable = False
        object.__setattr__(self, "R", R)

    @property
    def dim(self) -> int:
        return len(self.component_names)

    def _inputs(self, x, aux):
        xs = check.batch("x", x, self.n_state)
        if self.n_aux:
            if aux is None:
                raise InputError(f"sensor {self.name!r} needs the ego state (aux) as well")
            au = check.batch("x_ego", aux, self.n_aux, xs.shape[0])
        else:
            au = np.zeros((xs.shape[0], 0))
        return xs, au

    def evaluate(self, x, aux=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h, H, H_aux): the prediction (N, m) and Jacobians (N, m, n), (N, m, n_aux)."""
        return self.kernel(*self._inputs(x, aux))

    def h(self, x, aux=None) -> np.ndarray:
        return self.evaluate(x, aux)[0]

    def simulate(self, x, aux=None, rng: np.random.Generator | None = None) -> np.ndarray:
        """Measurements drawn from true states: h(x, aux) + N(0, R)."""
        rng = rng or np.random.default_rng()
        z = self.h(x, aux)
        z = z + rng.multivariate_normal(np.zeros(self.dim), self.R, size=z.shape[0])
        for i in self.angle_components:
            z[:, i] = wrap_angle(z[:, i])
        return z


def diagonal_covariance(name: str, sigmas: Sequence[float]) -> np.ndarray:
    """diag(sigmas^2) after checking that every standard deviation is finite and > 0."""
    if any(isinstance(v, bool | np.bool_) for v in (sigmas if isinstance(sigmas, list | tuple) else [sigmas])):
        raise InputError(f"{name}: noise standard deviations must be numbers, got {sigmas!r}")
    s = check.numbers(name, sigmas)
    if s.ndim != 1 or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise InputError(f"{name}: noise standard deviations must be finite and > 0, got {sigmas!r}")
    return np.diag(s**2)


def compile_sensor(name: str, names: Sequence[str], exprs: Sequence[sp.Expr], state: Sequence[sp.Symbol],
                   aux: Sequence[sp.Symbol], R: np.ndarray, angle_components: Sequence[int] = (),
                   key_extra: str = "", state_space: str | None = None) -> Sensor:
    """Compile ``h(state, aux)`` into a :class:`Sensor` (cached on disk by its definition).
    ``state_space`` is the identity of the state space (see :class:`Sensor`); filters refuse a
    mismatch."""
    z = sp.Matrix(list(exprs))
    if z.shape[0] != len(names) or R.shape != (len(names), len(names)):
        raise ModelError(f"sensor {name!r}: {z.shape[0]} outputs, {len(names)} names, R of shape {R.shape}")
    state, aux = list(state), list(aux)
    text = "\n".join([DERIVATION_VERSION, name, repr(tuple(names)), sp.srepr(z), repr(state), repr(aux), key_extra])
    key = "sensor-" + hashlib.sha256(text.encode()).hexdigest()[:20]

    def build() -> list:
        outputs = [("z", z), ("H", z.jacobian(state)),
                   ("Haux", z.jacobian(aux) if aux else sp.zeros(z.shape[0], 0))]
        return [kernel("sensor", [("x", state), ("aux", aux)], outputs)]

    fn = cached_functions(key, build, ("sensor",))["sensor"]
    return Sensor(name, tuple(names), R, len(state), len(aux), tuple(angle_components), fn, state_space,
                  key=key, symbolic=SensorSymbols(z, tuple(state), tuple(aux)))


_KINEMATICS: dict[str, tuple[sp.Matrix, sp.Matrix]] = {}


def relative_kinematics(dyn: RelativeDynamics) -> tuple[sp.Matrix, sp.Matrix]:
    """Target position relative to the ego and target-minus-ego velocity over ground, both in
    ego axes, as expressions in the relative state and the ego state (memoised per model, and
    cached on disk beside the model's fields: :func:`~egotrack.symbolic.derive.cached_matrices`)."""
    key = dyn.key()
    if key not in _KINEMATICS:
        if dyn.target.kinematics_fn is None:
            raise ModelError(f"target model {dyn.target.name!r} defines no kinematics")
        m = cached_matrices(key + "-kinematics", lambda: dict(zip(("p", "dv"), _relative_kinematics(dyn), strict=True)),
                            {"p": 2, "dv": 2})
        _KINEMATICS[key] = m["p"], m["dv"]
    return _KINEMATICS[key]


def _relative_kinematics(dyn: RelativeDynamics) -> tuple[sp.Matrix, sp.Matrix]:
    ego0 = sp.Matrix([0, 0, *dyn.ego_state[2:]])
    kin_e = dyn.ego.kinematics(ego0)
    xt = dyn.coordinates.inverse(dyn.target, dyn.state, kin_e)
    kin_t = dyn.target.kinematics(xt)
    r = rotation(kin_e.heading)
    p = (r * (sp.Matrix(kin_t.position) - sp.Matrix(kin_e.position))).applyfunc(tidy)
    dv = (r * (sp.Matrix(kin_t.velocity) - sp.Matrix(kin_e.velocity))).applyfunc(tidy)
    return p, dv


def _model_dynamics(model) -> RelativeDynamics:
    dyn = getattr(model, "dynamics", model)
    if not isinstance(dyn, RelativeDynamics):
        raise InputError(f"expected a RelativeModel or RelativeDynamics, got {type(model).__name__}")
    return dyn


def relative_position(model, sigma: float | Sequence[float] = 0.5) -> Sensor:
    """The relative Cartesian position (x, y) in ego axes: the paper's exteroceptive measurement.

    Parameters
    ----------
    model : RelativeModel or RelativeDynamics
        The model whose state the sensor reads (h is derived from its map, so one sensor
        definition serves A, B, C and user models).
    sigma : float or sequence of two floats
        The noise standard deviation (m) of x and y, or one value for both.

    Returns
    -------
    Sensor
        m = 2, R = diag(sigma²); the filters refuse it for another model.

    Raises
    ------
    InputError
        If sigma is not one or two finite values > 0, or *model* is not a relative model.

    Examples
    --------
    >>> import numpy as np, egotrack as et
    >>> s = et.sensors.relative_position(et.relative_model("C"), 0.3)
    >>> s.component_names, s.R.diagonal().tolist()
    (('x', 'y'), [0.09, 0.09])
    >>> s.h(np.array([[20.0, 1.5, 0.0, 0.0, 10.0, 0.0]])).tolist()
    [[20.0, 1.5]]
    """
    dyn = _model_dynamics(model)
    sig = [sigma] * 2 if np.ndim(sigma) == 0 else list(sigma)  # (checked by diagonal_covariance)
    if len(sig) != 2:
        raise InputError(f"sigma: expected one value or two (x, y), got {len(sig)}")
    p, _ = relative_kinematics(dyn)
    return compile_sensor("relative_position", ("x", "y"), list(p), dyn.state, [], diagonal_covariance("sigma", sig),
                          key_extra=dyn.key(), state_space=dyn.state_space)


def radar(model, sigma_range: float = 0.5, sigma_azimuth: float = 0.01,
          sigma_range_rate: float | None = 0.2) -> Sensor:
    """A radar: range, azimuth and range rate, with the ego's own motion in the range rate.

    The range rate is d|p|/dt, the projection of the target-minus-ego velocity over ground on the
    line of sight (the frame's rotation term is perpendicular to p), so in mixed coordinates it
    depends on the ego's speed: the sensor takes the ego state as a second input, and its ego
    Jacobian adds H_ego P_ego H_egoᵀ to R when the filter is given P_ego.

    Parameters
    ----------
    model : RelativeModel or RelativeDynamics
        The model whose state the sensor reads.
    sigma_range : float
        Range noise (m).
    sigma_azimuth : float
        Azimuth noise (rad; the azimuth is measured from the ego's x axis, left positive, and
        wrapped to (-pi, pi]).
    sigma_range_rate : float or None
        Range-rate noise (m/s); None leaves the channel out.

    Returns
    -------
    Sensor
        m = 3 (or 2), with ``n_aux = n_ego``.

    Raises
    ------
    InputError
        If a noise level is not finite and > 0, or *model* is not a relative model.

    Examples
    --------
    >>> import numpy as np, egotrack as et
    >>> s = et.sensors.radar(et.relative_model("C"))
    >>> x = np.array([[30.0, 0.0, 0.0, 0.0, 10.0, 0.0]])      # 30 m ahead at 10 m/s
    >>> ego = np.array([[0.0, 0.0, 0.0, 0.0, 15.0, 0.0]])     # the ego at 15 m/s
    >>> s.h(x, ego).round(6).tolist()                          # closing at 5 m/s
    [[30.0, 0.0, -5.0]]
    """
    dyn = _model_dynamics(model)
    p, dv = relative_kinematics(dyn)
    rho = sp.sqrt(p[0] ** 2 + p[1] ** 2)
    names, exprs, sig = ["range", "azimuth"], [rho, sp.atan2(p[1], p[0])], [sigma_range, sigma_azimuth]
    if sigma_range_rate is not None:
        names.append("range_rate")
        exprs.append((p[0] * dv[0] + p[1] * dv[1]) / rho)
        sig.append(sigma_range_rate)
    label = ", ".join(f"sigma_{c}" for c in names)  # (the parameters' names, for a refusal)
    return compile_sensor("radar", names, exprs, dyn.state, dyn.ego_state, diagonal_covariance(label, sig),
                          angle_components=(1,), key_extra=dyn.key(), state_space=dyn.state_space)


#: Proprioceptive quantities of a CTRA ego state (x, y, psi, psi_dot, v, a).
PROPRIOCEPTIVE = ("yaw_rate", "speed", "longitudinal_acceleration", "lateral_acceleration")


def proprioceptive(yaw_rate: float | None = 0.01, speed: float | None = 0.1,
                   longitudinal_acceleration: float | None = 0.1, lateral_acceleration: float | None = 0.1,
                   ego: GlobalModel = CTRA) -> Sensor:
    """The ego's proprioceptive sensors (vehicle stability control) on its CTRA state.

    Parameters
    ----------
    yaw_rate, speed, longitudinal_acceleration, lateral_acceleration : float or None
        The noise standard deviation of each channel (rad/s, m/s, m/s², m/s²; lateral
        acceleration = v ψ̇), or None to leave the channel out.
    ego : GlobalModel
        The ego model (CTRA).

    Returns
    -------
    Sensor
        The channels in the order above (those given), for the ego estimator.

    Raises
    ------
    InputError
        If no channel is on or a noise level is not finite and > 0.
    ModelError
        If *ego* is not CTRA.
    """
    if ego.name != "ctra":
        raise ModelError("proprioceptive sensors are defined for the CTRA ego state")
    x, _ = ego.symbols("_ego")
    _, _, _, w, v, a = x
    channels = {"yaw_rate": w, "speed": v, "longitudinal_acceleration": a, "lateral_acceleration": v * w}
    sig = {"yaw_rate": yaw_rate, "speed": speed, "longitudinal_acceleration": longitudinal_acceleration,
           "lateral_acceleration": lateral_acceleration}
    used = [c for c in PROPRIOCEPTIVE if sig[c] is not None]
    if not used:
        raise InputError("proprioceptive: at least one channel is needed")
    return compile_sensor("proprioceptive", used, [channels[c] for c in used], list(x), [],
                          diagonal_covariance(", ".join(used), [sig[c] for c in used]), state_space=ego.key())
