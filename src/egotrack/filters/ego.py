"""The ego estimator: a CTRA EKF in global coordinates fed by proprioceptive sensors.

Its output (x_ego, P_ego) is the input of the target filters (fig_simulation_environment).
Only yaw rate, speed and accelerations are measured, so the ego's position and heading are
unobservable: their covariance grows without bound. The relative models use only the
observable part (psi_dot, v, a): their B_k columns for x, y vanish, and the heading enters
only through the target noise, which is isotropic in the paper's setup.
"""

from __future__ import annotations

import numpy as np

from .. import validation as check
from ..defaults import EGO_INITIAL_SIGMA, EGO_POSE_SIGMA, PAPER_CTRA_NOISE, unmeasured_sigma
from ..errors import InputError
from ..sensors import Sensor, proprioceptive
from .core import Gaussian, Update
from .ekf import ExtendedKalmanFilter, global_ekf


class EgoEstimator:
    """CTRA ego EKF. ``sensor`` defaults to all four proprioceptive channels, ``V`` (the CTRA
    noise covariance) to the paper's diag(PAPER_CTRA_NOISE)."""

    def __init__(self, sensor: Sensor | None = None, V=None):
        self.sensor = sensor if sensor is not None else proprioceptive()
        self.ekf: ExtendedKalmanFilter = global_ekf("ctra", np.diag(PAPER_CTRA_NOISE) if V is None else V)
        self.ekf._check_sensor(self.sensor)  # a sensor of another model: refused here, not at the first update

    def initial_state(self, z, *, speed_sigma: float = EGO_INITIAL_SIGMA["v"],
                      yaw_rate_sigma: float = EGO_INITIAL_SIGMA["psi_dot"],
                      acc_sigma: float = EGO_INITIAL_SIGMA["a"]) -> Gaussian:
        """Start at the origin, heading 0 (the global pose is arbitrary and unobservable),
        with yaw rate, speed and acceleration from the first measurement where measured, and at
        0 with the unmeasured prior (:func:`egotrack.defaults.unmeasured_sigma`) where the sensor
        has no such channel.

        Parameters
        ----------
        z : array_like, shape (N, m)
            The first proprioceptive measurement of each track (the sensor's m channels).
        speed_sigma, yaw_rate_sigma, acc_sigma : float
            Initial standard deviations around the measured values (m/s, rad/s, m/s^2); a
            channel the sensor lacks starts at its unmeasured prior instead.

        Returns
        -------
        Gaussian
            (N, 6) CTRA states and their covariance.

        Raises
        ------
        InputError
            If z is not (N, m) and finite or a standard deviation is not finite and > 0.
        """
        z = check.batch("z", z, self.sensor.dim)
        for name, value in (("speed_sigma", speed_sigma), ("yaw_rate_sigma", yaw_rate_sigma),
                            ("acc_sigma", acc_sigma)):
            if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value) \
                    or value <= 0:
                raise InputError(f"{name}: expected a finite standard deviation > 0, got {value!r}")
        n = z.shape[0]
        x = np.zeros((n, 6))
        sig = np.array([EGO_POSE_SIGMA] * 3 + [yaw_rate_sigma, speed_sigma, acc_sigma])
        names = self.sensor.component_names
        for name, col, state in (("yaw_rate", 3, "psi_dot"), ("speed", 4, "v"), ("longitudinal_acceleration", 5, "a")):
            if name in names:
                x[:, col] = z[:, names.index(name)]
            else:  # (it started at 0 with the measured channel's tight sigma: speed 0 +- 1 m/s; review)
                sig[col] = unmeasured_sigma(state)
        return Gaussian(x, np.broadcast_to(np.diag(sig**2), (n, 6, 6)).copy())

    def predict(self, state: Gaussian, dt) -> Gaussian:
        return self.ekf.predict(state, dt)

    def update(self, state: Gaussian, z, mask=None) -> Update:
        return self.ekf.update(state, z, self.sensor, mask=mask)

    def step(self, state: Gaussian, dt, z, mask=None) -> Update:
        """Predict over ``dt`` and update with the proprioceptive measurement ``z``."""
        return self.update(self.predict(state, dt), z, mask)
