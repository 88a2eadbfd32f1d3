"""Stone Soup adapter: egotrack's relative models and sensors as Stone Soup models.

* :class:`EgoRelativeTransitionModel` — a Stone Soup ``TransitionModel`` (Gaussian, time variant)
  for any compiled :class:`~egotrack.relative.RelativeModel` and noise covariance V. ``function``
  is egotrack's F_rel at zero noise, ``jacobian`` egotrack's analytic A_k (not Stone Soup's
  numerical default) and ``covar`` Q = B_k P_ego B_k^T + G_k V G_k^T, the same terms egotrack's
  own EKF uses (:class:`~egotrack.filters.RelativeProcess`).
* :class:`EgoSensorMeasurementModel` — a Stone Soup ``MeasurementModel`` for any egotrack
  :class:`~egotrack.sensors.Sensor`, radar included (its range rate depends on the ego, so its
  ``covar`` is R + H_aux P_ego H_aux^T, as in egotrack's EKF). Angle components (the azimuth)
  are returned as Stone Soup ``Bearing`` so innovations and Mahalanobis distances wrap.
* :func:`as_linear_gaussian` — a linear egotrack sensor (relative position) as Stone Soup's own
  ``LinearGaussian``.

Both models work with Stone Soup's ``ExtendedKalmanPredictor`` and ``ExtendedKalmanUpdater``
unchanged. They take the ego estimate for each call, first found of:

1. keyword arguments that Stone Soup passes through from ``predictor.predict(prior, timestamp=t,
   **kwargs)`` and ``updater.update(hypothesis, **kwargs)``: ``ego=`` a ``GaussianState`` (or
   ``(x_ego, P_ego)``), or ``x_ego=`` and ``P_ego=``. Stone Soup caches ``predict`` and
   ``predict_measurement`` with ``functools.lru_cache``, so through the predictor and updater the
   values must be hashable: pass ``ego=GaussianState(...)`` there (arrays raise ``TypeError``);
2. the model's ``ego`` property: a ``State`` (a fixed ego, e.g. on a per-detection measurement
   model), a callable ``timestamp -> GaussianState``, or anything indexed by timestamp (a ``dict``
   or a Stone Soup ``Track`` of ego ``GaussianState``). The transition looks it up at the
   *prior's* timestamp (the start of the step, as ``egotrack.filters.run_filter`` does), a
   measurement model at the predicted state's timestamp (the measurement time). Stone Soup's
   trackers (``MultiTargetTracker`` and friends) pass no keyword arguments, so they need this.

Stone Soup calls ``covar(time_interval=...)`` without the state, yet Q depends on it (through
B_k and G_k) and, for radar, R does too. ``jacobian`` therefore also computes the covariance at
the same point and ``covar`` returns it (once): ``ExtendedKalmanPredictor`` and
``ExtendedKalmanUpdater`` always call ``jacobian`` right before ``covar``. Called on its own,
``covar`` needs ``linearisation_point=`` (a State), which Stone Soup also forwards from
``predict(..., linearisation_point=...)`` (that is how to use ``UnscentedKalmanPredictor``, which
asks for ``covar`` first). The remembered point makes a model instance not thread safe.
"""

import datetime
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import multivariate_normal
from stonesoup.base import Property
from stonesoup.models.base import GaussianModel, TimeVariantModel
from stonesoup.models.measurement.base import MeasurementModel
from stonesoup.models.measurement.linear import LinearGaussian
from stonesoup.models.transition.base import TransitionModel
from stonesoup.types.angle import Bearing
from stonesoup.types.array import CovarianceMatrix, StateVector, StateVectors
from stonesoup.types.numeric import Probability
from stonesoup.types.state import State

from .. import validation as check
from ..compiled.relative import RelativeModel
from ..errors import InputError
from ..filters.ekf import RelativeProcess
from ..geometry import wrap_angle as wrap
from ..sensors import Sensor

_EGO_KEYS = ("ego", "x_ego", "P_ego")


def _ego_value(value, n_ego: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(x_ego (n_ego,), P_ego (n_ego, n_ego) or None) from a State, an (x, P) pair or a vector."""
    if isinstance(value, State):
        x, P = value.state_vector, getattr(value, "covar", None)
    elif isinstance(value, tuple) and len(value) == 2:
        x, P = value
    else:
        x, P = value, None
    x = check.one_row("ego state", x, n_ego)[0]
    return x, None if P is None else check.covariance("ego covariance", P, n_ego, 1)[0]


def resolve_ego(source, timestamp: datetime.datetime | None, kwargs: dict, n_ego: int):
    """The ego estimate for one call: keyword arguments first, then ``source`` (the model's
    ``ego`` property) at ``timestamp``; None if neither gives one (see the module docstring)."""
    if kwargs.get("ego") is not None:
        return _ego_value(kwargs["ego"], n_ego)
    if kwargs.get("x_ego") is not None:
        return _ego_value((kwargs["x_ego"], kwargs.get("P_ego")), n_ego)
    if source is None:
        return None
    if isinstance(source, State):
        return _ego_value(source, n_ego)
    if timestamp is None:
        raise InputError("the ego estimate is looked up by timestamp, but the state has no timestamp")
    if callable(source):
        value = source(timestamp)
    else:
        try:
            value = source[timestamp]
        except (KeyError, IndexError) as exc:
            raise InputError(f"no ego estimate at {timestamp}") from exc
    if value is None:
        raise InputError(f"no ego estimate at {timestamp}")
    return _ego_value(value, n_ego)


def _seconds(time_interval) -> float:
    """A Stone Soup time interval (``datetime.timedelta``, ``numpy.timedelta64`` or seconds) in
    seconds, in [0, MAX_STEP_S]: 0 predicts nothing, and egotrack predicts forward only."""
    if time_interval is None:
        raise InputError("the transition needs time_interval: give the prior a timestamp and predict to a timestamp")
    if isinstance(time_interval, datetime.timedelta):
        dt = time_interval.total_seconds()
    elif isinstance(time_interval, np.timedelta64):  # (numpy timestamps: float() of one is its count of units)
        unit = np.datetime_data(time_interval.dtype)[0]
        if unit in ("generic", "Y", "M"):  # no unit, or years and months, which have no fixed length
            raise InputError(f"time_interval: {time_interval!r} has no fixed length in seconds (unit {unit!r}); "
                             "give it in s, ms, us or another fixed unit")
        try:
            dt = float(time_interval / np.timedelta64(1, "s"))
        except (OverflowError, TypeError):  # (attoseconds: numpy cannot convert them)
            raise InputError(f"time_interval: {time_interval!r} cannot be read in seconds; give it in s, ms, "
                             "us or ns") from None
    else:
        try:
            dt = float(time_interval)
        except (TypeError, ValueError):
            raise InputError(f"time_interval: expected a timedelta or seconds, got {time_interval!r}") from None
    if not 0.0 <= dt <= check.MAX_STEP_S:  # (NaN fails too)
        raise InputError(f"time_interval: {dt!r} s; egotrack predicts forward only, over at most "
                         f"{check.MAX_STEP_S:g} s (a detection older than the track's state cannot be predicted to)")
    return dt


def _columns(state, n: int) -> np.ndarray:
    """A State's (n, m) state vector(s) as (m, n) float rows (Stone Soup angle types become floats),
    finite, of the model's *n* components."""
    sv = state.state_vector if isinstance(state, State) else state
    try:
        rows = check.real("state vector", sv)
    except check.NotNumbersError:
        raise InputError(f"state vector: expected {n} numbers per column, got {type(sv).__name__}") from None
    if rows.ndim not in (1, 2) or rows.shape[0] != n:
        raise InputError(f"state vector: expected {n} components (the model's), got shape {rows.shape}")
    return check.batch("state vector", rows.reshape(n, -1).T, n)


def _vectors(rows: np.ndarray, angles: Sequence[int] = ()):
    """(m, k) rows to a StateVector (m = 1) or StateVectors, angle components as Bearing."""
    if angles:
        out = rows.T.astype(object)
        for i in angles:
            out[i] = [Bearing(v) for v in rows[:, i]]
    else:
        out = rows.T.copy()
    return out.view(StateVector) if rows.shape[0] == 1 else out.view(StateVectors)


def _draw(covs: np.ndarray, random_state) -> np.ndarray:
    """One draw from N(0, covs[j]) per row j; covariances may be singular."""
    rs = random_state if random_state is not None else np.random
    out = np.empty(covs.shape[:2])
    for j, c in enumerate(covs):
        w, v = np.linalg.eigh(0.5 * (c + c.T))
        out[j] = v @ (np.sqrt(np.clip(w, 0.0, None)) * rs.standard_normal(len(w)))
    return out


def _add_noise(mean_rows: np.ndarray, noise, covs_fn, random_state) -> np.ndarray:
    if noise is None or (isinstance(noise, bool) and not noise):
        return mean_rows
    if isinstance(noise, bool):
        return mean_rows + _draw(covs_fn(), random_state)
    return mean_rows + _columns(noise, mean_rows.shape[1])


class EgoRelativeTransitionModel(TransitionModel, GaussianModel, TimeVariantModel):
    r"""An egotrack relative model as a Stone Soup transition model.

    The mean is :math:`F_{rel}(x, \xi_{ego}, \Delta t, 0)` (plus egotrack's second-order mean
    shift when ``second_order``), the Jacobian egotrack's analytic :math:`A_k`, the covariance
    :math:`B_k P_{ego} B_k^T + G_k V G_k^T`. ``time_interval`` (a ``timedelta``, or seconds) must
    be >= 0; zero gives the identity with no noise. The ego estimate comes from keyword
    arguments or the ``ego`` property (module docstring). With ``noise=True``, ``function`` adds
    a draw from that Gaussian covariance (Stone Soup's additive convention; egotrack's
    ``RelativeModel.transition(..., noise=nu)`` is the exact non-additive model). With
    ``wrap_angles`` (default) psi_rel comes back as a Stone Soup ``Bearing``: Stone Soup's
    updater then wraps the posterior psi_rel too (prediction + K innovation), as egotrack does.
    """

    model: RelativeModel = Property(doc="Compiled egotrack relative model (``egotrack.relative_model``)")
    noise_covar: np.ndarray = Property(doc="V: covariance of the noise vector (target noises, then ego noises)")
    ego: Any = Property(default=None, doc="Ego estimate source: a State, a callable timestamp -> GaussianState, "
                                          "or a mapping / Track indexed by timestamp")
    input_noise: bool = Property(default=True, doc="Include Q_input = B P_ego B^T")
    second_order: bool = Property(default=False, doc="egotrack's second-order noise terms (model A needs them)")
    wrap_angles: bool = Property(default=True, doc="Return the predicted mean's angle components (psi_rel) as "
                                                   "Stone Soup Bearing, so they wrap to [-pi, pi) in the "
                                                   "prediction and in the updater's posterior mean, as "
                                                   "egotrack's EKF wraps them")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._process = RelativeProcess(self.model, self.noise_covar, self.input_noise,
                                        self.second_order)  # (the model and V checked there)
        self._pending = None  # (dt, Q) from the last jacobian() call, for the next covar() call

    @property
    def ndim_state(self) -> int:
        return self.model.n

    def ego_estimate(self, state: State, **kwargs) -> tuple[np.ndarray, np.ndarray | None]:
        """The (x_ego, P_ego) this model uses to predict from ``state``."""
        ego = resolve_ego(self.ego, getattr(state, "timestamp", None), kwargs, self.model.n_ego)
        if ego is None:
            raise InputError("a relative model needs the ego estimate: pass ego=GaussianState(...) or set the "
                             "model's ego property (see egotrack.interop.stonesoup)")
        return ego

    def terms(self, state: State, time_interval, need_covariance: bool = True, **kwargs):
        """(F (m, n), A (m, n, n), Q (m, n, n)) at the state's m column(s), from egotrack."""
        x = _columns(state, self.model.n)
        dt = _seconds(time_interval)
        m, n = x.shape
        if dt == 0:
            return x.copy(), np.broadcast_to(np.eye(n), (m, n, n)), np.zeros((m, n, n))
        x_ego, P_ego = self.ego_estimate(state, **kwargs)
        if P_ego is None:
            if need_covariance and self.input_noise:
                raise InputError("the transition covariance needs P_ego: give the ego as a GaussianState (a zero "
                                 "covariance if it is known exactly) or pass P_ego")
            P_ego = np.zeros((self.model.n_ego, self.model.n_ego))
        return self._process.terms(x, np.full(m, dt), np.broadcast_to(x_ego, (m, x_ego.size)), P_ego)

    def function(self, state, noise=False, time_interval=None, **kwargs):
        kw = {k: v for k, v in kwargs.items() if k != "linearisation_point"}
        draw = isinstance(noise, bool) and noise
        F, _, Q = self.terms(state, time_interval, draw, **kw)
        angles = self.model.angle_indices if self.wrap_angles else ()
        mean = np.array(F, dtype=float)
        for i in angles:
            mean[:, i] = wrap(mean[:, i])
        return _vectors(_add_noise(mean, noise, lambda: Q, self.random_state), angles)

    def jacobian(self, state, time_interval=None, **kwargs):
        """egotrack's analytic A_k (n, n); also remembers Q at this point for the next ``covar``."""
        kw = {k: v for k, v in kwargs.items() if k != "linearisation_point"}
        _, A, Q = self.terms(state, time_interval, True, **kw)
        self._pending = (_seconds(time_interval), Q[0])
        return A[0].copy()

    def covar(self, time_interval=None, linearisation_point=None, **kwargs):
        """Q = B P_ego B^T + G V G^T at ``linearisation_point``, or else at the point of the last
        ``jacobian`` call (module docstring)."""
        dt = _seconds(time_interval)
        if linearisation_point is not None:
            return CovarianceMatrix(self.terms(linearisation_point, dt, True, **kwargs)[2][0])
        if dt == 0:
            return CovarianceMatrix(np.zeros((self.ndim_state, self.ndim_state)))
        pending, self._pending = self._pending, None
        if pending is None or pending[0] != dt:
            raise InputError("the covariance depends on the state: call jacobian() first (Stone Soup's "
                             "ExtendedKalmanPredictor does) or pass linearisation_point=")
        return CovarianceMatrix(pending[1].copy())

    def logpdf(self, state1, state2, **kwargs):
        """log N(state1; f(state2), Q(state2)), Q evaluated at ``state2``."""
        kw = {k: v for k, v in kwargs.items() if k != "linearisation_point"}
        F, _, Q = self.terms(state2, kw.pop("time_interval", None), True, **kw)
        d = _columns(state1, self.model.n) - F[0]
        for i in self.model.angle_indices:
            d[:, i] = wrap(d[:, i])
        ll = np.atleast_1d(multivariate_normal.logpdf(d, cov=Q[0], allow_singular=True))
        return ll[0] if ll.size == 1 else ll

    def pdf(self, state1, state2, **kwargs):
        return Probability.from_log_ufunc(self.logpdf(state1, state2, **kwargs))


class EgoSensorMeasurementModel(MeasurementModel, GaussianModel):
    r"""An egotrack :class:`~egotrack.sensors.Sensor` as a Stone Soup measurement model.

    ``function`` is the sensor's h(x, x_ego), ``jacobian`` its analytic H, ``covar`` its R plus,
    for a sensor that depends on the ego (radar) and an ego covariance, H_aux P_ego H_aux^T (as
    egotrack's EKF does when given P_ego). Angle components (radar azimuth) come back as
    ``Bearing``; give detections ``Bearing`` there too (:meth:`measurement_vector`).
    """

    sensor: Sensor = Property(doc="egotrack sensor, e.g. egotrack.sensors.radar(model)")
    mapping: Sequence = Property(default=(0, 1), doc="State indices of the measured position "
                                                          "(egotrack's relative states start with x, y)")
    ego: Any = Property(default=None, doc="Ego estimate source (a State, a callable timestamp -> GaussianState, "
                                          "or a mapping / Track indexed by timestamp); only sensors that "
                                          "depend on the ego use it")
    ego_covariance: bool = Property(default=True, doc="Add H_aux P_ego H_aux^T to R when P_ego is known")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._pending = None  # R at the point of the last jacobian() call
        self._last_ego = None  # (state, ego) of the last call that was given the ego by keyword

    @property
    def ndim_state(self) -> int:
        return self.sensor.n_state

    @property
    def ndim_meas(self) -> int:
        return self.sensor.dim

    def _ego(self, state, kwargs):
        if not self.sensor.n_aux:
            return None
        given = any(kwargs.get(k) is not None for k in _EGO_KEYS)
        ego = resolve_ego(self.ego, getattr(state, "timestamp", None), kwargs, self.sensor.n_aux)
        if given:
            self._last_ego = (state, ego)
        elif ego is None and self._last_ego is not None and self._last_ego[0] is state:
            # Stone Soup's Joseph-form update re-linearises the same prediction without keywords.
            ego = self._last_ego[1]
        if ego is None:
            raise InputError(f"sensor {self.sensor.name!r} depends on the ego: pass ego=GaussianState(...) or set "
                             "the model's ego property (see egotrack.interop.stonesoup)")
        return ego

    def evaluate(self, state, **kwargs):
        """(h (m, dim), H (m, dim, n), R (m, dim, dim)) at the state's m column(s)."""
        x = _columns(state, self.sensor.n_state)
        m = x.shape[0]
        ego = self._ego(state, {k: v for k, v in kwargs.items() if k in _EGO_KEYS})
        aux = None if ego is None else np.broadcast_to(ego[0], (m, ego[0].size))
        h, H, H_aux = self.sensor.evaluate(x, aux)
        R = np.broadcast_to(self.sensor.R, (m, self.sensor.dim, self.sensor.dim))
        if ego is not None and ego[1] is not None and self.ego_covariance:
            R = R + H_aux @ ego[1] @ np.swapaxes(H_aux, 1, 2)
        return h, H, R

    def function(self, state, noise=False, **kwargs):
        h, _, R = self.evaluate(state, **kwargs)
        return _vectors(_add_noise(h, noise, lambda: R, self.random_state), self.sensor.angle_components)

    def jacobian(self, state, **kwargs):
        """The sensor's analytic H (dim, n); also remembers R at this point for the next ``covar``."""
        _, H, R = self.evaluate(state, **kwargs)
        self._pending = R[0]
        return H[0].copy()

    def covar(self, linearisation_point=None, **kwargs):
        """R (+ H_aux P_ego H_aux^T) at ``linearisation_point``, or else at the point of the last
        ``jacobian`` call; plain R for a sensor that does not depend on the ego."""
        if not self.sensor.n_aux or not self.ego_covariance:
            return CovarianceMatrix(np.array(self.sensor.R))
        if linearisation_point is not None:
            return CovarianceMatrix(self.evaluate(linearisation_point, **kwargs)[2][0].copy())
        pending, self._pending = self._pending, None
        if pending is None:
            raise InputError("the covariance depends on the state: call jacobian() first (Stone Soup's "
                             "ExtendedKalmanUpdater does) or pass linearisation_point=")
        return CovarianceMatrix(np.array(pending))

    def logpdf(self, state1, state2, **kwargs):
        """log N(state1; h(state2), R(state2)), angle components wrapped."""
        h, _, R = self.evaluate(state2, **kwargs)
        d = _columns(state1, self.sensor.dim) - h[0]
        for i in self.sensor.angle_components:
            d[:, i] = wrap(d[:, i])
        ll = np.atleast_1d(multivariate_normal.logpdf(d, cov=R[0]))
        return ll[0] if ll.size == 1 else ll

    def pdf(self, state1, state2, **kwargs):
        return Probability.from_log_ufunc(self.logpdf(state1, state2, **kwargs))

    def measurement_vector(self, z) -> StateVector:
        """A measurement (dim,) as a StateVector for a ``Detection``, angle components as Bearing;
        finite, of the sensor's dimension."""
        dim = self.sensor.dim
        row = check.one_row("z", z, dim, f"sensor {self.sensor.name!r} measures {dim} components")
        return _vectors(row, self.sensor.angle_components)


def as_linear_gaussian(sensor: Sensor) -> LinearGaussian:
    """A sensor that selects state components (egotrack's relative position) as Stone Soup's
    ``LinearGaussian``; raises InputError for any other sensor."""
    if sensor.n_aux:
        raise InputError(f"sensor {sensor.name!r} depends on the ego: use EgoSensorMeasurementModel")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, sensor.n_state)) * 10
    h, H, _ = sensor.evaluate(x)
    cols = [np.flatnonzero(row) for row in H[0]]
    selects = all(len(c) == 1 and H[0][i, c[0]] == 1.0 for i, c in enumerate(cols))
    if not (selects and np.allclose(H, H[0]) and np.allclose(h, x @ H[0].T)):
        raise InputError(f"sensor {sensor.name!r} is not a selection of state components: "
                         "use EgoSensorMeasurementModel")
    return LinearGaussian(ndim_state=sensor.n_state, mapping=tuple(int(c[0]) for c in cols),
                          noise_covar=CovarianceMatrix(np.array(sensor.R)))


__all__ = ["EgoRelativeTransitionModel", "EgoSensorMeasurementModel", "as_linear_gaussian", "resolve_ego"]
