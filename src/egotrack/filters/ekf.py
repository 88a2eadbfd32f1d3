"""One extended Kalman filter for every model, batched over N tracks, run by fused compiled kernels.

:class:`ExtendedKalmanFilter` is model-free: a *process* supplies the time update, a
:class:`~egotrack.sensors.Sensor` the measurement. Two processes exist:

* :class:`RelativeProcess` — a compiled relative model (A, B, C, ...) with the ego estimate as
  input: Q = B_k P_ego B_k^T (input noise) + G_k V G_k^T (process noise);
* :class:`GlobalProcess` — a compiled global model (the ego's CTRA, the joint baseline):
  Q = G_k V G_k^T.

Each (process, sensor) pair runs as generated kernels (:mod:`egotrack.filters.kernels`): a
predict, an update and a fused ``step`` (predict + update in one call). The filter checks what a
caller hands in once per call (shapes, finiteness, and a Cholesky for the covariances a user
gives) and never re-checks the estimates it produced itself (:attr:`Gaussian.checked`). A
rejected call leaves every track as it was; a track whose result would not be finite (or whose S
is not positive definite) is left at its prior, reported in :attr:`Update.status` and by a
:class:`FilterWarning`. The same equations as stacked NumPy products, the readable reference, are
``filters/core.py`` with :meth:`RelativeProcess.terms` (:func:`reference_step`).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np

from .. import validation as check
from .._records import ArrayRecord
from ..codegen.generate import entry_point, track_rows
from ..compiled.global_model import GlobalTransition
from ..compiled.relative import RelativeModel, checked_model
from ..errors import InputError
from ..sensors import Sensor
from . import kernels
from .core import Gaussian, History, Update, _update_result, frozen, predict, produced, update


class FilterWarning(UserWarning):
    """Some tracks could not be updated (non-finite result, S not positive definite) and were left
    at their prior; the message lists them with the reason."""


@dataclass(frozen=True, eq=False)
class MeasurementPrediction(ArrayRecord):
    """What a sensor is expected to see: ``z`` (N, m), its innovation covariance ``S`` (N, m, m)
    and the measurement Jacobian ``H`` (N, m, n)."""

    z: np.ndarray
    S: np.ndarray
    H: np.ndarray


@dataclass(frozen=True, eq=False)
class RelativeProcess(ArrayRecord):
    """Relative target dynamics with ego input noise (eq_discrete_time_solution).

    Attributes: ``model`` (a RelativeModel), ``V`` (n_noise, n_noise) the noise covariance
    (target noises, then ego noises), ``input_noise`` (False drops B P_ego Bᵀ, to show what it
    does), ``second_order`` (adds the second-order noise terms: mean + ½ Σ_ij ∂²F/∂ν_i∂ν_j V_ij and
    covariance + ½ tr(H_k V H_l V); pure relative coordinates need them: the centrifugal term
    −ω² p is quadratic in the ego's yaw-rate change ν_ψ̈ Δt over the step), ``extra_noise``
    (further process noise added after each step: a function ``(x, x_ego, dt) -> (N, n, n)``
    of the validated state, ego state and steps, e.g. a white perturbation of global state
    components mapped into relative coordinates; None: nothing added)."""

    model: RelativeModel
    V: np.ndarray
    input_noise: bool = True
    second_order: bool = False
    extra_noise: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None
    _spec: list = field(default_factory=list, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        checked_model(self.model)
        object.__setattr__(self, "V", check.covariance("V", self.V, self.model.n_noise, 1)[0].copy())

    @property
    def n(self) -> int:
        return self.model.n

    @property
    def n_ego(self) -> int:
        return self.model.n_ego

    @property
    def angle_indices(self) -> tuple[int, ...]:
        return self.model.angle_indices

    @property
    def state_space(self) -> str:
        return self.model.state_space

    @property
    def backend(self) -> str:
        return self.model.backend

    def spec(self) -> kernels.ProcessSpec:
        """What the fused kernels need of this process (built once)."""
        if not self._spec:
            m = self.model
            self._spec.append(kernels.ProcessSpec(
                key=m.dynamics.key(m.variant), n=m.n, n_ego=m.n_ego, n_noise=m.n_noise, angles=m.angle_indices,
                linearization=m.linearization, input_noise=self.input_noise, second_order=self.second_order,
                extra_noise=self.extra_noise is not None))
        return self._spec[0]

    def check_ego(self, x_ego, P_ego, n: int) -> tuple[np.ndarray, np.ndarray]:
        """x_ego (N, n_ego) and P_ego (N, n_ego, n_ego) (or one (n_ego, n_ego) for all), checked;
        or the ego estimate as a Gaussian in ``x_ego`` (``P_ego`` None), taken as it is when a
        filter produced it (or ``Gaussian.validated()`` checked it); a Gaussian of another state
        space than the ego model's (a target's estimate: model A's has six components too) is
        refused."""
        space = getattr(x_ego, "state_space", None)
        if space is not None and space != self._ego_space:
            raise InputError(f"x_ego: an estimate in state space {space}, not the ego model's ({self._ego_space}): "
                             "a target's estimate handed as the ego?")
        return ego_arrays(x_ego, P_ego, self.model.n_ego, n)

    @cached_property
    def _ego_space(self) -> str:
        """The ego model's state space (computed once: it hashes the model's definition)."""
        return self.model.dynamics.ego.key()

    def terms(self, x: np.ndarray, dt: np.ndarray, x_ego=None, P_ego=None):
        """The reference time update's (F, A, Q) on a validated state: the stacked-matrix form of
        what the fused kernels compute (tests compare the two)."""
        n = x.shape[0]
        xe, pe = self.check_ego(x_ego, P_ego, n)
        F, A, B, G = self.model.kernels.linearize(x, xe, dt)
        Q = G @ self.V @ np.swapaxes(G, 1, 2)
        if self.input_noise:
            Q = Q + B @ pe @ np.swapaxes(B, 1, 2)
        if self.second_order:
            hess = self.model.kernels.noise_hessian(x, xe, dt)[0].reshape(n, self.n, self.model.n_noise,
                                                                         self.model.n_noise)
            F = F + 0.5 * np.einsum("nkij,ij->nk", hess, self.V)
            hv = np.einsum("nkij,jl->nkil", hess, self.V)
            Q = Q + 0.5 * np.einsum("nkij,nlji->nkl", hv, hv)
        if self.extra_noise is not None:
            Q = Q + self.extra_noise(x, xe, dt)
        return F, A, Q


@dataclass(frozen=True, eq=False)
class GlobalProcess(ArrayRecord):
    """A global model (the ego's CTRA, the joint baseline) with process noise only."""

    transition: GlobalTransition
    V: np.ndarray
    _spec: list = field(default_factory=list, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "V", check.covariance("V", self.V, self.transition.n_noise, 1)[0].copy())

    @property
    def n(self) -> int:
        return self.transition.n

    n_ego = 0
    extra_noise = None

    @property
    def angle_indices(self) -> tuple[int, ...]:
        return self.transition.angle_indices

    @property
    def state_space(self) -> str:
        return self.transition.state_space

    @property
    def backend(self) -> str:
        return self.transition.backend

    def spec(self) -> kernels.ProcessSpec:
        if not self._spec:
            t = self.transition
            self._spec.append(kernels.ProcessSpec(key=t.key, n=t.n, n_ego=0, n_noise=t.n_noise, angles=t.angle_indices,
                                            linearization=t.linearization))
        return self._spec[0]

    def check_ego(self, x_ego, P_ego, n: int) -> tuple[None, None]:
        """A global model's time update has no ego input: an ego handed to it is refused (the
        caller meant a relative model, or the ego of a sensor: ``update``/``step`` take that)."""
        if x_ego is None and P_ego is None:  # (every step of a global model: the common case first)
            return None, None
        for name, value in (("x_ego", x_ego), ("P_ego", P_ego)):
            if value is not None:
                raise InputError(f"{name}: a global model's time update does not use the ego estimate (a relative "
                                 "model's filter does; a sensor that depends on the ego takes it in update or step)")
        return None, None

    def terms(self, x: np.ndarray, dt: np.ndarray, x_ego=None, P_ego=None):
        """The reference time update's (F, A, Q) on a validated state."""
        F, A, G = self.transition.kernels.linearize(x, dt)
        return F, A, G @ self.V @ np.swapaxes(G, 1, 2)


#: Native float64 (tested by identity first: a third of the cost of ==).
_FLOAT64 = np.dtype(np.float64)


class _EveryTrack(NamedTuple):
    """Read-only arrays of n tracks for the common call (no mask: every track measured, every
    track through): the mask, it as floats for the kernels, and the zero status codes."""

    mask: np.ndarray
    floats: np.ndarray
    codes: np.ndarray


def _c(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def refuse_lone_covariance(x_ego, P_ego, names: tuple[str, str] = ("x_ego_z", "P_ego_z"),
                           what: str = "the ego at the measurement as both, or neither (then x_ego and P_ego are "
                                       "used)") -> None:
    """An ego estimate is its mean and covariance, or neither: a covariance alone would be
    dropped. *names* are the arguments' (default: a step's ego at the measurement), *what* how
    to give them."""
    if P_ego is not None and x_ego is None:
        raise InputError(f"{names[1]}: given without {names[0]}; give {what}")


def ego_arrays(x_ego, P_ego, n_ego: int, n: int, *, need_covariance: bool = True,
               names: tuple[str, str] = ("x_ego", "P_ego")):
    """(x_ego, P_ego) checked: arrays, or one Gaussian (the ego estimate) in *x_ego*; *names*:
    the arguments' names in the messages."""
    xn, pn = names
    if isinstance(x_ego, Gaussian):
        if P_ego is not None:
            raise InputError(f"{xn}: give the ego estimate as a Gaussian or as {xn} and {pn}, not both")
        if x_ego.checked and x_ego.x.shape == (n, n_ego) and x_ego.P.shape == (n, n_ego, n_ego):
            return x_ego.x, x_ego.P
        return check.batch(xn, x_ego.x, n_ego, n), check.covariance(pn, x_ego.P, n_ego, n)
    if x_ego is None or (P_ego is None and need_covariance):
        raise InputError(f"a relative model needs the ego estimate: {xn} and {pn} (or a Gaussian in {xn})")
    xe = check.ego_rows(xn, x_ego, n_ego, n)  # (N, n_ego), or one (n_ego,) for every track, as P_ego may be
    return xe, None if P_ego is None else check.covariance(pn, P_ego, n_ego, n)


class ExtendedKalmanFilter:
    """Batched EKF over any process and any sensor (see the module docstring).

    Parameters
    ----------
    process : RelativeProcess or GlobalProcess
        The time update (its model's backend, numba or numpy, runs the kernels).

    Examples
    --------
    >>> import numpy as np, egotrack as et
    >>> from egotrack.filters import relative_ekf, initialize_paper
    >>> m = et.relative_model("C")
    >>> ekf = relative_ekf(m, np.diag([1.0, 25.0, 1.0, 25.0]))
    >>> sensor = et.sensors.relative_position(m, 0.5)
    >>> start = initialize_paper(m, [[20.0, 1.5]], sensor.R)
    >>> ego = np.array([[0.0, 0.0, 0.0, 0.05, 15.0, 0.0]])
    >>> up = ekf.step(start, 0.04, [[20.3, 1.6]], sensor, ego, np.eye(6) * 1e-4)
    >>> up.state.x.shape, bool(np.isfinite(up.nis[0]))
    ((1, 6), True)
    """

    def __init__(self, process: RelativeProcess | GlobalProcess):
        self.process = process
        self.n = process.n
        #: Width of the ego state the filter takes (0 for a global model).
        self.n_ego = process.n_ego
        self.angle_indices = tuple(process.angle_indices)
        #: The backend of the process's generated code, which also runs the fused kernels.
        self.backend = process.backend
        self._V = _c(process.V)
        self._pairs: dict = {}
        self._every: dict[int, _EveryTrack] = {}
        self._last_dt: tuple | None = None
        self._fns: dict = {}
        self._accepted: Sensor | None = None
        #: The state space of the process's model: its estimates carry it, and one of another
        #: space is refused.
        self.state_space = process.state_space
        model = getattr(process, "model", None) or process.transition.model
        self._model_name = repr(model.name)

    # -- checks at the boundary -------------------------------------------------------------

    def check_state(self, state: Gaussian) -> Gaussian:
        """*state* itself if the filter produced it; else its x and P checked (shape, finite,
        symmetric positive semi-definite P). A state marked checked still has its arrays' types,
        dtypes, shapes and C order confirmed (cheaply: the kernels take them past numba's type
        dispatch); a checked state of other arrays (a broadcast that ``validated`` kept) is checked
        again, as a user's."""
        space = getattr(state, "state_space", None)
        if space is not self.state_space and space is not None and space != self.state_space:
            raise InputError(f"state: an estimate in another model's state space (state space {space}), made by a "
                             f"filter or initialisation of another model; this filter's model is {self._model_name} "
                             f"(state space {self.state_space})")
        try:
            checked = state.checked
        except AttributeError:  # (not a Gaussian: None, an (x, P) tuple)
            checked = False
        if checked:
            x, P = state.x, state.P
            # float64 as the filter's own arrays are: the one dtype object, or an equal one on a
            # read-only array (numba functions loaded from its disk cache return arrays with a dtype
            # object of their own, e.g. the IMM's mixed estimates, which the filter freezes; so does
            # an unpickled estimate, frozen on unpickling). P read-only as the filter left it: a
            # covariance made writable again and changed in place is validated (x needs no such
            # test: a non-finite mean is the kernels' status, and any finite one is a state)
            if type(x) is np.ndarray and type(P) is np.ndarray \
                    and (x.dtype is _FLOAT64 or (x.dtype == _FLOAT64 and not x.flags.writeable)) \
                    and (P.dtype is _FLOAT64 or P.dtype == _FLOAT64) and not P.flags.writeable \
                    and x.ndim == 2 and x.shape[1] == self.n and P.shape == (x.shape[0], self.n, self.n) \
                    and x.flags.c_contiguous and P.flags.c_contiguous:  # what the kernels read in place
                return state
        if not isinstance(state, Gaussian):
            raise InputError(f"state: expected a Gaussian, got {type(state).__name__}")
        x = check.batch("state.x", state.x, self.n)
        P = check.covariance("state.P", state.P, self.n, x.shape[0])
        return Gaussian(x, P, state_space=self.state_space)

    def _check_sensor(self, sensor: Sensor) -> None:
        if sensor is self._accepted:
            return
        if not isinstance(sensor, Sensor) or sensor.n_state != self.n:
            raise InputError(f"sensor: expected a Sensor on this filter's {self.n}-component state, got "
                             f"{getattr(sensor, 'name', type(sensor).__name__)!r} on {getattr(sensor, 'n_state', '?')}")
        if sensor.state_space is not None and sensor.state_space != self.process.state_space:
            raise InputError(f"sensor: {sensor.name!r} was built for another model than this filter's "
                             f"(state space {sensor.state_space}, the filter's {self.process.state_space})")
        self._accepted = sensor

    def _check_measurements(self, z, mask, sensor: Sensor, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(z, mask) with shapes and types checked; finiteness where the mask is on is checked by
        the kernels (status 4), and masked entries may be anything (the kernels ignore them)."""
        if type(z) is np.ndarray and z.dtype is _FLOAT64:
            z_arr = z
        else:
            try:
                z_arr = check.real("z", z)
            except check.NotNumbersError:
                raise InputError(f"z: expected an array of numbers of shape ({n}, {sensor.dim})") from None
        if z_arr.shape != (n, sensor.dim):
            raise InputError(f"z: expected shape ({n}, {sensor.dim}), got {z_arr.shape}")
        if mask is None:
            return z_arr, self._all_tracks(n).mask
        m = np.asarray(mask)
        if m.shape != (n,) or m.dtype != bool:
            raise InputError(f"mask: expected a boolean array of shape ({n},), got {m.dtype} {m.shape}")
        return z_arr, m  # finiteness where the mask is on: checked by the kernels (status 4)

    def _steps(self, dt, n: int) -> np.ndarray:
        """check.steps, with the last scalar step's (N,) array reused (read-only)."""
        last = self._last_dt
        if last is not None and last[0] == n and type(dt) is float and last[1] == dt:
            return last[2]
        h = check.steps("dt", dt, n)
        if type(dt) is float:
            h.flags.writeable = False
            self._last_dt = (n, dt, h)
        return h

    def _all_tracks(self, n: int) -> _EveryTrack:
        """The read-only arrays of a call in which every one of n tracks has a measurement and
        goes through (cached per n: the common case costs one dict lookup)."""
        every = self._every.get(n)
        if every is None:
            every = _EveryTrack(np.ones(n, dtype=bool), np.ones(n), np.zeros(n, dtype=np.int8))
            for a in every:
                a.setflags(write=False)
            if len(self._every) < 64:
                self._every[n] = every
        return every

    def _check_sensor_ego(self, sensor: Sensor, x_ego_z, P_ego_z, n: int, names=("x_ego", "P_ego")):
        if not sensor.n_aux:
            return None, None
        if x_ego_z is None:
            raise InputError(f"sensor {sensor.name!r} needs the ego state at the measurement ({names[0]})")
        return ego_arrays(x_ego_z, P_ego_z, sensor.n_aux, n, need_covariance=False, names=names)

    def _extra(self, x, xe, h):
        q = self.process.extra_noise(x, xe, h)
        return check.covariance("extra_noise", q, self.n, x.shape[0])

    # -- kernels ----------------------------------------------------------------------------

    def _predict_kernel(self):
        key = None
        if key not in self._pairs:
            self._pairs[key] = entry_point(kernels.predict_kernels(self.process.spec(), self.backend)["predict"])
        return self._pairs[key]

    @staticmethod
    def _sensor_spec(sensor: Sensor, aux_cov: bool) -> kernels.SensorSpec:
        if sensor.symbolic is None:
            raise InputError(f"sensor {sensor.name!r} carries no symbolic measurement function (build it with "
                             "egotrack.sensors.compile_sensor)")
        return kernels.SensorSpec(sensor.key, sensor.dim, sensor.n_aux, tuple(sensor.angle_components), sensor,
                                  aux_cov)

    def _pair_kernels(self, sensor: Sensor, aux_cov: bool) -> dict:
        # the sensor's key is its measurement function's: two sensors of one h may wrap different angles
        key = (sensor.key, tuple(sensor.angle_components), aux_cov)
        if key not in self._pairs:
            self._pairs[key] = kernels.pair_kernels(self.process.spec(), self._sensor_spec(sensor, aux_cov),
                                                    self.backend)
        return self._pairs[key]

    def _time_inputs(self, state: Gaussian, h, xe, pe) -> list:
        args = [state.x, state.P, h] if state.checked else [track_rows(state.x), track_rows(state.P), h]
        if self.process.n_ego:
            args.append(track_rows(xe))
            if self.process.input_noise:
                args.append(track_rows(pe))
        args.append(self._V)
        if self.process.extra_noise is not None:
            args.append(track_rows(self._extra(state.x, xe, h)))
        return args

    @staticmethod
    def _aux_inputs(sensor: Sensor, xu, pu) -> list:
        """The ego state at the measurement (and its covariance) for a sensor that sees the ego."""
        if not sensor.n_aux:
            return []
        return [track_rows(xu)] if pu is None else [track_rows(xu), track_rows(pu)]

    def _measurement_inputs(self, sensor: Sensor, z, mask_floats, xu, pu) -> list:
        # R: float64, C-contiguous (the Sensor made it so)
        return [_c(z), mask_floats, *self._aux_inputs(sensor, xu, pu), sensor.R]

    def _failed(self, prior: Gaussian, x, P, status, z=None, mask=None) -> np.ndarray:
        """After a kernel reported tracks it could not update (status != 0): refuse the call for a
        non-finite measurement (*z* where *mask*; also where the prediction is not finite, whose
        status the kernels report first), put the estimate the call began with where the
        prediction is not finite, warn which tracks kept their prior and why; returns the status
        codes (int8)."""
        refused = status == kernels.NON_FINITE_MEASUREMENT
        if z is not None:
            refused |= (status != 0) & mask & ~np.isfinite(z).all(axis=1)
        if np.any(refused):
            raise InputError(f"z: non-finite measurement for track {int(np.flatnonzero(refused)[0])}; mark it "
                             "missing with mask")
        bad = status != 0
        # the kernels already give the update's prior (the prediction) for S or the update
        # failing; a prediction that is not finite falls back to the estimate the call began with
        lost = status == kernels.NON_FINITE_PREDICTION
        x[lost], P[lost] = prior.x[lost], prior.P[lost]
        idx = np.flatnonzero(bad)
        reasons = "; ".join(f"track {int(i)}: {kernels.STATUS_REASONS[int(status[i])]}" for i in idx[:10])
        warnings.warn(FilterWarning(f"{idx.size} track(s) left at their prior ({reasons}"
                                    f"{'; ...' if idx.size > 10 else ''})"), stacklevel=4)
        return status.astype(np.int8)

    def _run_predict(self, state: Gaussian, h, xe, pe) -> Gaussian:
        n = state.n_tracks
        x, P, status = np.empty((n, self.n)), np.empty((n, self.n, self.n)), np.empty(n)
        if self._predict_kernel()(*self._time_inputs(state, h, xe, pe), x, P, status):  # tracks that failed
            self._failed(state, x, P, status)
        return frozen(x, P, self.state_space)

    def _run_pair(self, which: str, state: Gaussian, sensor: Sensor, z, m, xu, pu, time_args=None) -> Update:
        """One update or step kernel over every track, and its results (the per-call path: one
        dict lookup for the kernel; the result objects built directly where every track went
        through, the common case)."""
        key = (sensor, pu is not None, which)
        fn = self._fns.get(key)
        if fn is None:
            fn = self._fns[key] = entry_point(self._pair_kernels(sensor, pu is not None)[which])  # our arrays only
        n, mdim, nx = state.x.shape[0], sensor.dim, self.n
        x, P, innov, S = np.empty((n, nx)), np.empty((n, nx, nx)), np.empty((n, mdim)), np.empty((n, mdim, mdim))
        nis, ll, status = np.empty(n), np.empty(n), np.empty(n)
        if time_args is None:
            time_args = [state.x, state.P] if state.checked else [track_rows(state.x), track_rows(state.P)]
        every = self._every.get(n)
        shared = every is not None and m is every.mask  # no mask given: the cached read-only arrays
        floats = every.floats if shared else m.astype(float)
        if sensor.n_aux:
            failed = fn(*time_args, *self._measurement_inputs(sensor, z, floats, xu, pu), x, P, innov, S, nis, ll,
                        status)
        else:  # the common case, without building the argument list
            failed = fn(*time_args, z if z.flags.c_contiguous else _c(z), floats, sensor.R, x, P, innov, S, nis, ll,
                        status)
        if failed:  # the kernels return the number of tracks whose status is not 0
            codes = self._failed(state, x, P, status, z, m)
        else:
            codes = every.codes if every is not None else self._all_tracks(n).codes
        # a mask the caller gave is copied (the caller may reuse it)
        return _update_result(frozen(x, P, self.state_space), innov, S, nis, ll, m if shared else np.array(m), codes)

    # -- the public steps -------------------------------------------------------------------

    def predict(self, state: Gaussian, dt, x_ego=None, P_ego=None) -> Gaussian:
        """Time update of every track (eq_discrete_time_solution; section "Solution").

        Parameters
        ----------
        state : Gaussian
            The estimate, N tracks.
        dt : float or array_like of shape (N,)
            The step of each track (s), in (0, 1000].
        x_ego, P_ego : array_like, optional
            The ego estimate at the start of the step, (N, n_ego) and (N, n_ego, n_ego), or one
            for every track, (n_ego,) and (n_ego, n_ego) (relative models need them).

        Returns
        -------
        Gaussian
            The prediction (read-only arrays, marked checked).

        Raises
        ------
        InputError
            For a malformed or non-finite argument (the first bad track named); nothing changes.
        """
        state = self.check_state(state)
        h = self._steps(dt, state.n_tracks)
        xe, pe = self.process.check_ego(x_ego, P_ego, state.n_tracks)
        return self._run_predict(state, h, xe, pe)

    def update(self, state: Gaussian, z, sensor: Sensor, x_ego=None, P_ego=None, mask=None) -> Update:
        """Measurement update (Joseph form) of every track with a measurement.

        Parameters
        ----------
        state : Gaussian
            The prior, N tracks.
        z : array_like, shape (N, m)
            The measurements; non-finite entries are allowed only where *mask* is False.
        sensor : Sensor
            A sensor built for this filter's model.
        x_ego, P_ego : array_like, optional
            The ego estimate at the measurement, for sensors that depend on it (radar); with
            ``P_ego`` its uncertainty is added to R. A sensor that does not depend on the ego
            neither reads nor checks them.
        mask : array_like of bool, shape (N,), optional
            True where a track has a measurement (default: all).

        Returns
        -------
        Update
            The posterior, innovations, S, NIS, log-likelihoods and the status of each track.

        Raises
        ------
        InputError
            For a malformed argument, a non-finite unmasked measurement or a sensor of another
            model; nothing changes.
        """
        self._check_sensor(sensor)
        state = self.check_state(state)
        n = state.n_tracks
        z_arr, m = self._check_measurements(z, mask, sensor, n)
        xu, pu = self._check_sensor_ego(sensor, x_ego, P_ego, n)
        return self._run_pair("update", state, sensor, z_arr, m, xu, pu)

    def step(self, state: Gaussian, dt, z, sensor: Sensor, x_ego=None, P_ego=None, *, x_ego_z=None, P_ego_z=None,
             mask=None) -> Update:
        """Predict over *dt* and update with *z* in one fused call (the same numbers as
        :meth:`predict` then :meth:`update`).

        Parameters
        ----------
        state, dt, x_ego, P_ego
            As for :meth:`predict` (the ego at the start of the step).
        z, sensor, mask
            As for :meth:`update`.
        x_ego_z, P_ego_z : array_like, optional
            The ego estimate at the measurement, for sensors that depend on it (default: the
            prediction's ``x_ego``/``P_ego``; ``P_ego_z`` alone is refused). A sensor that does
            not depend on the ego neither reads nor checks them.

        Returns
        -------
        Update
            As :meth:`update`.

        Raises
        ------
        InputError
            As :meth:`predict` and :meth:`update`; nothing changes.
        """
        if sensor is not self._accepted:
            self._check_sensor(sensor)
        state = self.check_state(state)
        n = state.n_tracks
        h = self._steps(dt, n)
        if self.process.n_ego or not (sensor.n_aux and x_ego_z is None):
            xe, pe = self.process.check_ego(x_ego, P_ego, n)
        else:  # a global model: the ego given is the sensor's alone (below)
            xe = pe = None
        z_arr, m = self._check_measurements(z, mask, sensor, n)
        if P_ego_z is not None:
            refuse_lone_covariance(x_ego_z, P_ego_z)
        xu = pu = None
        if sensor.n_aux:
            names = ("x_ego_z", "P_ego_z")
            if x_ego_z is None:
                x_ego_z, P_ego_z, names = x_ego, P_ego, ("x_ego", "P_ego")
            xu, pu = self._check_sensor_ego(sensor, x_ego_z, P_ego_z, n, names)
        return self._run_pair("step", state, sensor, z_arr, m, xu, pu, self._time_inputs(state, h, xe, pe))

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
        n = state.n_tracks
        xu, pu = self._check_sensor_ego(sensor, x_ego, P_ego, n)
        key = (sensor, pu is not None, "measurement")
        fn = self._fns.get(key)
        if fn is None:
            fn = self._fns[key] = entry_point(kernels.measurement_kernels(
                self.n, self._sensor_spec(sensor, pu is not None), self.backend)["measurement"])
        m = sensor.dim
        z_pred, S, H = np.empty((n, m)), np.empty((n, m, m)), np.empty((n, m, self.n))
        args = [state.x, state.P] if state.checked else [track_rows(state.x), track_rows(state.P)]
        fn(*args, *self._aux_inputs(sensor, xu, pu), sensor.R, z_pred, S, H)
        return MeasurementPrediction(z_pred, S, H)


    def run(self, initial: Gaussian, dt, z, sensor: Sensor, *, x_ego=None, P_ego=None, mask=None,
            record_covariance: bool = True) -> History:
        """A whole sequence (see :func:`egotrack.filters.run_filter`): inputs checked once, then
        one fused step per time step, with no checks inside the loop."""
        self._check_sensor(sensor)
        dts, z, masks = check.run_inputs(dt, z, mask, sensor.dim)
        k_steps, n, mdim = z.shape
        state = self.check_state(initial)
        if state.n_tracks != n:
            raise InputError(f"initial: {state.n_tracks} tracks, but z has {n}")
        z = np.where(masks[..., None], z, 0.0)
        ne = self.process.n_ego or sensor.n_aux
        if not ne:
            self.process.check_ego(x_ego, P_ego, n)  # neither the model nor the sensor uses an ego: refused by name
        xe = None if x_ego is None else check.batch_per_step("x_ego", x_ego, ne, k_steps, n, one_for_all=True)
        pe = None if P_ego is None else check.covariance_per_step("P_ego", P_ego, ne, k_steps, n,
                                                                             one_for_all=True)
        if self.process.n_ego and (xe is None or pe is None):
            raise InputError("a relative model needs the ego estimate: x_ego and P_ego")
        if sensor.n_aux and xe is None:
            raise InputError(f"sensor {sensor.name!r} needs the ego state at the measurement (x_ego)")
        xs = np.empty((k_steps, n, self.n))
        Ps = np.empty((k_steps, n, self.n, self.n)) if record_covariance else None
        nis = np.full((k_steps, n), np.nan)
        ll = np.full((k_steps, n), np.nan)
        innov = np.full((k_steps, n, mdim), np.nan)
        status = np.zeros((k_steps, n), dtype=np.int8)
        xs[0] = state.x
        if Ps is not None:
            Ps[0] = state.P
        aux_cov = sensor.n_aux and pe is not None
        for k in range(1, k_steps):
            time_args = self._time_inputs(state, dts[k], None if xe is None else xe[k - 1],
                                          None if pe is None else pe[k - 1])
            up = self._run_pair("step", state, sensor, z[k], masks[k], None if not sensor.n_aux else xe[k],
                                pe[k] if aux_cov else None, time_args)
            state = up.state
            xs[k], nis[k], ll[k], innov[k], status[k] = state.x, up.nis, up.log_likelihood, up.innovation, up.status
            if Ps is not None:
                Ps[k] = state.P
        return produced(History(xs, Ps, nis, ll, innov, status), self.state_space)


def reference_step(ekf: ExtendedKalmanFilter, state: Gaussian, dt, z, sensor: Sensor, x_ego=None, P_ego=None,
                   x_ego_z=None, P_ego_z=None, mask=None, *, update_only: bool = False) -> Update:
    """The same step as :meth:`ExtendedKalmanFilter.step` (or, with ``update_only``, as
    :meth:`~ExtendedKalmanFilter.update`) written with the stacked-matrix equations of
    ``filters/core.py`` and :meth:`RelativeProcess.terms`: the slow, readable reference the tests
    hold the fused kernels to. No finiteness guards."""
    state = ekf.check_state(state)
    n = state.n_tracks
    if update_only:
        prior = state
        x_ego_z, P_ego_z = x_ego, P_ego
    else:
        h = check.steps("dt", dt, n)
        F, A, Q = ekf.process.terms(state.x, h, x_ego, P_ego)
        prior = predict(F, A, state.P, Q, ekf.angle_indices)
        if sensor.n_aux and x_ego_z is None:
            x_ego_z, P_ego_z = x_ego, P_ego
    z_arr, m = ekf._check_measurements(z, mask, sensor, n)
    if not np.isfinite(z_arr[m]).all():
        raise InputError("z: non-finite measurement where the mask says there is one")
    xu, pu = ekf._check_sensor_ego(sensor, x_ego_z, P_ego_z, n)
    z_pred, H, H_aux = sensor.kernel(prior.x, xu if xu is not None else np.zeros((n, 0)))
    R = np.broadcast_to(sensor.R, (n, sensor.dim, sensor.dim))
    if pu is not None:
        R = R + H_aux @ pu @ np.swapaxes(H_aux, 1, 2)
    return update(prior, z_arr, z_pred, H, R, m, sensor.angle_components, ekf.angle_indices)


def relative_ekf(model: RelativeModel, V, *, input_noise: bool = True, second_order: bool = False,
                 extra_noise: Callable | None = None) -> ExtendedKalmanFilter:
    """EKF for a compiled relative model.

    Parameters
    ----------
    model : RelativeModel
        The relative model (its backend runs the kernels).
    V : array_like, shape (n_noise, n_noise)
        The noise covariance: target noises, then ego noises (held constant over a step).
    input_noise : bool
        Include Q_input = B P_ego Bᵀ (default True; False shows what it does).
    second_order : bool
        Add the second-order noise terms (see :class:`RelativeProcess`).
    extra_noise : callable, optional
        Further process noise ``(x, x_ego, dt) -> (N, n, n)``.

    Returns
    -------
    ExtendedKalmanFilter

    Raises
    ------
    InputError
        If V is not a symmetric positive semi-definite (n_noise, n_noise) matrix.
    """
    return ExtendedKalmanFilter(RelativeProcess(model, V, input_noise, second_order, extra_noise))  # V checked there


def global_ekf(model="ctra", V=None, backend: str | None = None) -> ExtendedKalmanFilter:
    """EKF for a global model (the ego estimator's CTRA, the joint baseline).

    Parameters
    ----------
    model : str or GlobalModel
        The global model (default ``"ctra"``).
    V : array_like, optional
        Its noise covariance (default the identity).
    backend : str, optional
        ``"numba"`` or ``"numpy"`` (default ``$EGOTRACK_BACKEND`` or numba).

    Returns
    -------
    ExtendedKalmanFilter

    Raises
    ------
    UnknownNameError
        For an unknown model or backend name.
    InputError
        If V is not a symmetric positive semi-definite (n_noise, n_noise) matrix.
    """
    transition = GlobalTransition(model, backend)
    return ExtendedKalmanFilter(GlobalProcess(transition, np.eye(transition.n_noise) if V is None else V))


__all__ = ["ExtendedKalmanFilter", "FilterWarning", "GlobalProcess", "MeasurementPrediction", "RelativeProcess",
           "Update", "global_ekf", "reference_step", "relative_ekf"]
