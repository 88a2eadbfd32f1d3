"""One extended Kalman filter for every model, batched over N tracks.

:class:`ExtendedKalmanFilter` is model-free: a *process* supplies the predicted mean, the state
Jacobian and the predicted noise covariance; a :class:`~egotrack.sensors.Sensor` supplies the
measurement prediction and its Jacobians. Two processes exist:

* :class:`RelativeProcess` — a compiled relative model (A, B, C, ...) with the ego estimate as
  input: Q = B_k P_ego B_k^T (input noise) + G_k V G_k^T (process noise);
* :class:`GlobalProcess` — a compiled global model (the ego's CTRA): Q = G_k V G_k^T.

The filter never mutates its inputs and validates everything it is given; a rejected call
leaves every track as it was.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import validation as check
from ..compiled.global_model import GlobalTransition
from ..compiled.relative import RelativeModel
from ..errors import InputError
from ..sensors import Sensor
from .core import Gaussian, Update, predict, update


@dataclass(frozen=True)
class MeasurementPrediction:
    """What a sensor is expected to see: ``z`` (N, m), its innovation covariance ``S`` (N, m, m)
    and the measurement Jacobian ``H`` (N, m, n)."""

    z: np.ndarray
    S: np.ndarray
    H: np.ndarray


@dataclass(frozen=True)
class RelativeProcess:
    """Relative target dynamics with ego input noise (eq_discrete_time_solution)."""

    model: RelativeModel
    V: np.ndarray  # (n_noise, n_noise): target noises, then ego noises
    input_noise: bool = True  # False drops B P_ego B^T (to show what it does)
    #: Add the second-order noise terms: mean + 1/2 sum_ij d2F/dnu_i dnu_j V_ij and covariance
    #: + 1/2 tr(H_k V H_l V). Pure relative coordinates need them: the centrifugal term -omega^2 p
    #: is quadratic in the ego's yaw-rate change nu_psi_ddot dt over the step.
    second_order: bool = False
    #: Further process noise added to Q after each step: a function ``(x, x_ego, dt) -> (N, n, n)``
    #: of the (validated) state, ego state and steps, e.g. a white perturbation of global state
    #: components mapped into relative coordinates. None: nothing added.
    extra_noise: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "V", check.covariance("V", self.V, self.model.n_noise, 1)[0].copy())

    @property
    def n(self) -> int:
        return self.model.n

    @property
    def angle_indices(self) -> tuple[int, ...]:
        return self.model.angle_indices

    @property
    def state_space(self) -> str:
        return self.model.state_space

    @property
    def backend(self) -> str:
        return self.model.backend

    def terms(self, x: np.ndarray, dt: np.ndarray, x_ego=None, P_ego=None):
        if x_ego is None or P_ego is None:
            raise InputError("a relative model needs the ego estimate: x_ego and P_ego")
        n = x.shape[0]
        xe = check.batch("x_ego", x_ego, self.model.n_ego, n)
        pe = check.covariance("P_ego", P_ego, self.model.n_ego, n)
        F, A, B, G = self.model.kernels.linearize(x, xe, dt)  # x and dt were validated by the filter
        Q = G @ self.V @ np.swapaxes(G, 1, 2)
        if self.input_noise:
            Q = Q + B @ pe @ np.swapaxes(B, 1, 2)
        if self.second_order:
            hess = self.model.kernels.noise_hessian(x, xe, dt)[0].reshape(n, self.n, self.model.n_noise,
                                                                         self.model.n_noise)  # validated above
            F = F + 0.5 * np.einsum("nkij,ij->nk", hess, self.V)
            hv = np.einsum("nkij,jl->nkil", hess, self.V)
            Q = Q + 0.5 * np.einsum("nkij,nlji->nkl", hv, hv)
        if self.extra_noise is not None:
            Q = Q + self.extra_noise(x, xe, dt)
        return F, A, Q


@dataclass(frozen=True)
class GlobalProcess:
    """A global model (the ego's CTRA) with process noise only."""

    transition: GlobalTransition
    V: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "V", check.covariance("V", self.V, self.transition.n_noise, 1)[0].copy())

    @property
    def n(self) -> int:
        return self.transition.n

    @property
    def angle_indices(self) -> tuple[int, ...]:
        return self.transition.angle_indices

    @property
    def state_space(self) -> str:
        return self.transition.state_space

    @property
    def backend(self) -> str:
        return self.transition.backend

    def terms(self, x: np.ndarray, dt: np.ndarray, x_ego=None, P_ego=None):
        F, A, G = self.transition.kernels.linearize(x, dt)  # x and dt were validated by the filter
        return F, A, G @ self.V @ np.swapaxes(G, 1, 2)


class ExtendedKalmanFilter:
    """Batched EKF over any process and any sensor (see the module docstring)."""

    def __init__(self, process: RelativeProcess | GlobalProcess):
        self.process = process
        self.n = process.n
        self.angle_indices = tuple(process.angle_indices)
        #: The backend of the process's generated code; the numba backend also runs these
        #: equations as Numba kernels (``filters/_numba_core.py``).
        self.backend = process.backend

    def check_state(self, state: Gaussian) -> Gaussian:
        if state.checked and state.x.shape[1:] == (self.n,):
            return state
        x = check.batch("state.x", state.x, self.n)
        P = check.covariance("state.P", state.P, self.n, x.shape[0])
        return Gaussian(x, P)

    def predict(self, state: Gaussian, dt, x_ego=None, P_ego=None) -> Gaussian:
        """Time update over per-track steps ``dt`` (scalar or (N,), seconds, > 0)."""
        state = self.check_state(state)
        h = check.steps("dt", dt, state.n_tracks)
        F, A, Q = self.process.terms(state.x, h, x_ego, P_ego)
        return predict(F, A, state.P, Q, self.angle_indices, self.backend)

    def _check_sensor(self, sensor: Sensor) -> None:
        if not isinstance(sensor, Sensor) or sensor.n_state != self.n:
            raise InputError(f"sensor: expected a Sensor on this filter's {self.n}-component state, got "
                             f"{getattr(sensor, 'name', type(sensor).__name__)!r} on {getattr(sensor, 'n_state', '?')}")
        if sensor.state_space is not None and sensor.state_space != self.process.state_space:
            raise InputError(f"sensor: {sensor.name!r} was built for another model than this filter's "
                             f"(state space {sensor.state_space}, the filter's {self.process.state_space})")

    def _measurement(self, state: Gaussian, sensor: Sensor, x_ego, P_ego):
        """(z_pred, H, R_eff) on a validated state: R_eff adds H_ego P_ego H_egoᵀ for sensors
        that depend on the ego state."""
        n = state.n_tracks
        if sensor.n_aux:
            z_pred, H, H_aux = sensor.evaluate(state.x, x_ego)
        else:  # the state was validated by the caller
            z_pred, H, H_aux = sensor.kernel(state.x, np.zeros((n, 0)))
        R = np.broadcast_to(sensor.R, (n, sensor.dim, sensor.dim))
        if sensor.n_aux and P_ego is not None:
            pe = check.covariance("P_ego", P_ego, sensor.n_aux, n)
            R = R + H_aux @ pe @ np.swapaxes(H_aux, 1, 2)
        return z_pred, H, R

    def predict_measurement(self, state: Gaussian, sensor: Sensor, x_ego=None, P_ego=None) -> MeasurementPrediction:
        """The predicted measurement of every track and its innovation covariance (for gating).

        Parameters
        ----------
        state : Gaussian
            The (predicted) estimate, N tracks.
        sensor : Sensor
            A sensor built for this filter's model.
        x_ego, P_ego : array_like, optional
            The ego state (N, n_ego) and its covariance, for sensors that depend on the ego.

        Returns
        -------
        MeasurementPrediction
            ``z`` (N, m) = h(x), ``S`` (N, m, m) = H P Hᵀ + R (+ the ego's part), ``H`` (N, m, n).

        Raises
        ------
        InputError
            If the sensor belongs to another model or an argument is malformed.
        """
        self._check_sensor(sensor)
        state = self.check_state(state)
        z_pred, H, R = self._measurement(state, sensor, x_ego, P_ego)
        S = H @ state.P @ np.swapaxes(H, 1, 2) + R
        return MeasurementPrediction(z_pred, 0.5 * (S + np.swapaxes(S, 1, 2)), H)

    def update(self, state: Gaussian, z, sensor: Sensor, x_ego=None, P_ego=None, mask=None) -> Update:
        """Measurement update; ``mask`` (N,) bool marks tracks that have a measurement (default
        all). Non-finite measurements are allowed only where the mask is False. If the sensor
        depends on the ego state, pass ``x_ego``; with ``P_ego`` its uncertainty is added to R."""
        self._check_sensor(sensor)
        state = self.check_state(state)
        n = state.n_tracks
        m = np.ones(n, dtype=bool) if mask is None else np.asarray(mask)
        if m.shape != (n,) or m.dtype != bool:
            raise InputError(f"mask: expected a boolean array of shape ({n},), got {m.dtype} {m.shape}")
        z_arr = np.asarray(z, dtype=float)
        if z_arr.ndim != 2 or z_arr.shape != (n, sensor.dim):
            raise InputError(f"z: expected shape ({n}, {sensor.dim}), got {z_arr.shape}")
        if not np.all(np.isfinite(z_arr[m])):
            bad = int(np.flatnonzero(~np.all(np.isfinite(z_arr), axis=1) & m)[0])
            raise InputError(f"z: non-finite measurement for track {bad}; mark it missing with mask")
        z_arr = np.where(m[:, None], z_arr, 0.0)
        z_pred, H, R = self._measurement(state, sensor, x_ego, P_ego)
        return update(state, z_arr, z_pred, H, R, m, sensor.angle_components, self.angle_indices, self.backend)


def relative_ekf(model: RelativeModel, V, *, input_noise: bool = True, second_order: bool = False
                 ) -> ExtendedKalmanFilter:
    """EKF for a compiled relative model with noise covariance V (target noises, ego noises)."""
    return ExtendedKalmanFilter(RelativeProcess(model, np.asarray(V, dtype=float), input_noise, second_order))


def global_ekf(model="ctra", V=None, backend: str | None = None) -> ExtendedKalmanFilter:
    """EKF for a global model (the ego estimator's CTRA); V is the model's noise covariance."""
    transition = GlobalTransition(model, backend)
    v = np.eye(transition.n_noise) if V is None else np.asarray(V, dtype=float)
    return ExtendedKalmanFilter(GlobalProcess(transition, v))


__all__ = ["ExtendedKalmanFilter", "GlobalProcess", "MeasurementPrediction", "RelativeProcess", "Update", "global_ekf",
           "relative_ekf"]
