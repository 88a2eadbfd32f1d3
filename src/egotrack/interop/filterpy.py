"""FilterPy adapter: egotrack's relative models and sensors for FilterPy's Kalman filters.

:class:`FilterPyModel` wraps a compiled :class:`~egotrack.relative.RelativeModel`, its noise
covariance V and (optionally) an egotrack :class:`~egotrack.sensors.Sensor`, and provides what
FilterPy asks for:

* ``fx(x, dt, x_ego)`` and ``hx(x, x_ego=None)`` for ``UnscentedKalmanFilter`` (which passes
  ``predict(dt=..., **fx_args)`` / ``update(z, **hx_args)`` keyword arguments on to them), with
  angle-aware ``residual_x``, ``residual_z``, ``state_add``, ``x_mean`` and ``z_mean`` for psi_rel
  and the radar azimuth;
* ``F_jacobian``, ``H_jacobian``, ``Q(x, dt, x_ego, P_ego)`` (= B P_ego B^T + G V G^T, the input
  noise included) and ``R(x, x_ego, P_ego)`` (+ H_aux P_ego H_aux^T for radar) for
  ``ExtendedKalmanFilter``.

FilterPy's ``ExtendedKalmanFilter.predict`` is linear (``x = F x + B u`` in ``predict_x``, then
``P = F P F^T + Q``), and its Q is a fixed attribute; the UKF's Q is a fixed attribute too. Both
need Q recomputed at each step, because it depends on the state and the ego estimate. The
one-step helpers do this: :func:`ekf_predict` sets ``kf.F = A_k`` and ``kf.Q`` and runs FilterPy's
own ``predict`` with ``predict_x`` replaced, for that call, by egotrack's nonlinear transition;
:func:`ekf_update` passes the Jacobian, the ego and the ego-augmented R to ``kf.update`` and wraps
psi_rel afterwards; :func:`ukf_predict` and :func:`ukf_update` set Q (linearised at the mean:
FilterPy's UKF takes additive noise only) and R and pass the ego through.

FilterPy keeps ``ExtendedKalmanFilter.x`` as an (n, 1) column and ``UnscentedKalmanFilter.x``
as an (n,) vector; ``fx`` and ``hx`` return the layout they are given.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

from .. import validation as check
from ..compiled.relative import RelativeModel
from ..errors import InputError
from ..filters.ekf import RelativeProcess
from ..geometry import wrap_angle as wrap
from ..sensors import Sensor


def _step(dt) -> float:
    """One time step in seconds, as egotrack's filters take it: finite, in (0, MAX_STEP_S]."""
    return float(check.steps("dt", dt, 1)[0])


def _wrap_parts(d: np.ndarray, indices: Sequence[int]) -> np.ndarray:
    """Wrap the angle components of a vector: (k,), an (k, 1) column, or rows (..., k)."""
    if not indices:
        return d
    d = np.array(d, dtype=float)
    column = d.ndim == 2 and d.shape[1] == 1 and d.shape[0] > 1
    for i in indices:
        if column:
            d[i, 0] = wrap(d[i, 0])
        else:
            d[..., i] = wrap(d[..., i])
    return d


def _angle_mean(sigmas: np.ndarray, Wm: np.ndarray, indices: Sequence[int]) -> np.ndarray:
    """Weighted mean of sigma points; angle components averaged as offsets from the first point."""
    s = np.asarray(sigmas, dtype=float)
    mean = Wm @ s
    for i in indices:
        mean[i] = wrap(s[0, i] + Wm @ wrap(s[:, i] - s[0, i]))
    return mean


class FilterPyModel:
    """egotrack model (and sensor) as FilterPy callables; see the module docstring."""

    def __init__(self, model: RelativeModel, V, sensor: Sensor | None = None, *, input_noise: bool = True,
                 second_order: bool = False):
        self.model = model
        self.sensor = sensor
        self.process = RelativeProcess(model, V, input_noise, second_order)  # (model and V checked there)
        self.n = model.n
        self.angle_indices = tuple(model.angle_indices)
        self.angle_components = tuple(sensor.angle_components) if sensor is not None else ()

    # --- transition -------------------------------------------------------------------------
    def predict_terms(self, x, dt: float, x_ego, P_ego) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(mean (n,), A (n, n), Q (n, n)): egotrack's EKF prediction terms at ``x``."""
        xr = check.one_row("x", x, self.n)
        xe = check.one_row("x_ego", x_ego, self.model.n_ego)
        if P_ego is None:
            raise InputError("P_ego: the prediction's covariance needs the ego's (zeros where the ego is known "
                             "exactly)")
        F, A, Q = self.process.terms(xr, np.array([_step(dt)]), xe, P_ego)
        return _wrap_parts(F[0], self.angle_indices), A[0], Q[0]

    def fx(self, x, dt: float, x_ego) -> np.ndarray:
        """Predicted mean F_rel(x, x_ego, dt) (zero noise, psi_rel wrapped), in ``x``'s layout."""
        return self.fx_batch(check.one_row("x", x, self.n), dt, x_ego).reshape(np.shape(x))

    def fx_batch(self, sigmas, dt: float, x_ego) -> np.ndarray:
        """``fx`` for k points at once: sigmas (k, n) -> (k, n), one egotrack call."""
        xr = np.asarray(sigmas, dtype=float).reshape(-1, self.n)
        xe = np.broadcast_to(check.one_row("x_ego", x_ego, self.model.n_ego), (xr.shape[0], self.model.n_ego))
        dt = _step(dt)
        if self.process.second_order:
            zeros = np.zeros((self.model.n_ego, self.model.n_ego))
            f = self.process.terms(xr, np.full(xr.shape[0], float(dt)), xe, zeros)[0]
        else:
            f = self.model.transition(xr, xe, dt)
        return _wrap_parts(f, self.angle_indices)

    def F_jacobian(self, x, dt: float, x_ego) -> np.ndarray:
        """egotrack's analytic A_k (n, n)."""
        xe = check.one_row("x_ego", x_ego, self.model.n_ego)
        return self.model.jacobians(check.one_row("x", x, self.n), xe, _step(dt))[0][0]

    def Q(self, x, dt: float, x_ego, P_ego) -> np.ndarray:
        """B_k P_ego B_k^T + G_k V G_k^T (n, n) at ``x``."""
        return self.predict_terms(x, dt, x_ego, P_ego)[2]

    # --- measurement ------------------------------------------------------------------------
    def _sensor(self) -> Sensor:
        if self.sensor is None:
            raise InputError("no sensor: create FilterPyModel(model, V, sensor)")
        return self.sensor

    def _evaluate(self, x, x_ego):
        s = self._sensor()
        aux = None
        if s.n_aux:
            if x_ego is None:
                raise InputError(f"sensor {s.name!r} depends on the ego: pass x_ego")
            aux = check.one_row("x_ego", x_ego, s.n_aux)
        return s.evaluate(check.one_row("x", x, self.n), aux)

    def hx(self, x, x_ego=None) -> np.ndarray:
        """Predicted measurement h(x, x_ego): (dim,) for an (n,) x, (dim, 1) for an (n, 1) x."""
        h = self._evaluate(x, x_ego)[0][0]
        return h.reshape(-1, 1) if np.ndim(x) == 2 else h

    def H_jacobian(self, x, x_ego=None) -> np.ndarray:
        """The sensor's analytic H (dim, n)."""
        return self._evaluate(x, x_ego)[1][0]

    def R(self, x=None, x_ego=None, P_ego=None) -> np.ndarray:
        """Measurement covariance: R, plus H_aux P_ego H_aux^T for a sensor that depends on the
        ego when P_ego is given (as egotrack's EKF does)."""
        s = self._sensor()
        if not s.n_aux or P_ego is None:
            return np.array(s.R)
        H_aux = self._evaluate(x, x_ego)[2][0]
        return s.R + H_aux @ check.covariance("P_ego", P_ego, s.n_aux, 1)[0] @ H_aux.T

    # --- angles -----------------------------------------------------------------------------
    def residual_x(self, a, b) -> np.ndarray:
        return _wrap_parts(np.subtract(a, b), self.angle_indices)

    def state_add(self, x, dx) -> np.ndarray:
        return _wrap_parts(np.add(x, dx), self.angle_indices)

    def x_mean(self, sigmas, Wm) -> np.ndarray:
        return _angle_mean(sigmas, Wm, self.angle_indices)

    def residual_z(self, a, b) -> np.ndarray:
        return _wrap_parts(np.subtract(a, b), self.angle_components)

    def z_mean(self, sigmas, Wm) -> np.ndarray:
        return _angle_mean(sigmas, Wm, self.angle_components)

    # --- FilterPy filters -------------------------------------------------------------------
    def _start(self, x0, P0) -> tuple[np.ndarray, np.ndarray]:
        """(x0 (n,), P0 (n, n)) checked (finite; P0 symmetric positive semi-definite), as copies."""
        return check.one_row("x0", x0, self.n)[0].copy(), np.array(check.covariance("P0", P0, self.n, 1)[0])

    def ekf(self, x0, P0) -> ExtendedKalmanFilter:
        """A FilterPy ExtendedKalmanFilter at (x0, P0), for :func:`ekf_predict` / :func:`ekf_update`."""
        kf = ExtendedKalmanFilter(dim_x=self.n, dim_z=self._sensor().dim)
        kf.x, kf.P = self._start(x0, P0)
        kf.x = kf.x.reshape(self.n, 1)
        kf.R = np.array(self._sensor().R)
        return kf

    def ukf(self, x0, P0, dt: float, points=None) -> RelativeUnscentedKalmanFilter:
        """A FilterPy UnscentedKalmanFilter (:class:`RelativeUnscentedKalmanFilter`) at (x0, P0)
        using ``fx``, ``hx`` and the angle-aware functions; ``points`` defaults to
        MerweScaledSigmaPoints(n, alpha=1, beta=2, kappa=0)."""
        if points is None:
            points = MerweScaledSigmaPoints(self.n, alpha=1.0, beta=2.0, kappa=0.0, subtract=self.residual_x)
        kf = RelativeUnscentedKalmanFilter(
            dim_x=self.n, dim_z=self._sensor().dim, dt=dt, hx=self.hx, fx=self.fx, points=points,
            x_mean_fn=self.x_mean, z_mean_fn=self.z_mean, residual_x=self.residual_x, residual_z=self.residual_z)
        kf.x, kf.P = self._start(x0, P0)
        kf.R = np.array(self._sensor().R)
        return kf


class RelativeUnscentedKalmanFilter(UnscentedKalmanFilter):
    """FilterPy's UnscentedKalmanFilter, unchanged except that when ``fx`` is a
    :meth:`FilterPyModel.fx` it propagates all sigma points in one batched egotrack call
    (``fx_batch``) instead of one call per point (2n + 1 calls): the same function, and the
    UKF's predict several times faster. Any other ``fx`` goes through FilterPy's loop."""

    def compute_process_sigmas(self, dt, fx=None, **fx_args):
        fx = self.fx if fx is None else fx
        owner = getattr(fx, "__self__", None)
        if not isinstance(owner, FilterPyModel) or getattr(fx, "__func__", None) is not FilterPyModel.fx:
            return super().compute_process_sigmas(dt, fx, **fx_args)
        sigmas = self.points_fn.sigma_points(self.x, self.P)
        self.sigmas_f = owner.fx_batch(sigmas, dt, **fx_args)
        return None


def ekf_predict(kf: ExtendedKalmanFilter, fm: FilterPyModel, dt: float, x_ego, P_ego) -> None:
    """One EKF time update with egotrack's model: ``kf.F = A_k``, ``kf.Q = B P_ego B^T + G V G^T``,
    and FilterPy's ``predict`` with the nonlinear mean F_rel (x_ego, P_ego: the ego estimate at
    the start of the step)."""
    mean, A, Q = fm.predict_terms(kf.x, dt, x_ego, P_ego)
    kf.F, kf.Q = A, Q

    def predict_x(u=0):
        kf.x = mean.reshape(kf.x.shape)

    kf.predict_x = predict_x  # for this call only: FilterPy's own predict_x is x = F x + B u
    try:
        kf.predict()
    finally:
        del kf.predict_x


def ekf_update(kf: ExtendedKalmanFilter, fm: FilterPyModel, z, x_ego=None, P_ego=None) -> None:
    """One EKF measurement update (FilterPy's Joseph form) with the sensor's Jacobian, the
    ego-augmented R and the wrapped innovation; psi_rel is wrapped afterwards, as egotrack does."""
    R = fm.R(kf.x, x_ego, P_ego)
    kf.update(check.one_row("z", z, fm._sensor().dim).reshape(-1, 1), fm.H_jacobian, fm.hx, R=R, args=(x_ego,),
              hx_args=(x_ego,), residual=fm.residual_z)
    kf.x = _wrap_parts(kf.x, fm.angle_indices)
    kf.x_post = kf.x.copy()


def ukf_predict(kf: UnscentedKalmanFilter, fm: FilterPyModel, dt: float, x_ego, P_ego) -> None:
    """One UKF time update: Q = B P_ego B^T + G V G^T linearised at the current mean (FilterPy's UKF
    adds Q to the propagated sigma points), sigma points through ``fx`` with this ego."""
    kf.Q = fm.Q(kf.x, dt, x_ego, P_ego)
    kf.predict(dt=dt, x_ego=np.asarray(x_ego, dtype=float))
    # FilterPy <= 1.4.5 leaves the propagated points (without Q) in sigmas_f, and update() uses
    # them: S and the cross-covariance would miss Q. 2.0 redraws them from (x, P); do it here.
    kf.sigmas_f = kf.points_fn.sigma_points(kf.x, kf.P)


def ukf_update(kf: UnscentedKalmanFilter, fm: FilterPyModel, z, x_ego=None, P_ego=None) -> None:
    """One UKF measurement update with this ego (and the ego-augmented R for radar)."""
    R = fm.R(kf.x, x_ego, P_ego)
    z = check.one_row("z", z, fm._sensor().dim)[0]
    if fm.sensor is not None and fm.sensor.n_aux:
        kf.update(z, R=R, x_ego=np.asarray(x_ego, dtype=float))
    else:
        kf.update(z, R=R)
    kf.x = _wrap_parts(kf.x, fm.angle_indices)  # FilterPy adds K y unwrapped (2.0 has state_add, 1.4.5 not)
    kf.x_post = kf.x.copy()


__all__ = ["FilterPyModel", "RelativeUnscentedKalmanFilter", "ekf_predict", "ekf_update", "ukf_predict", "ukf_update"]
