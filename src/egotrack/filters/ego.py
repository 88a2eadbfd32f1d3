"""The ego estimator: a CTRA EKF in global coordinates fed by proprioceptive sensors.

Its output (x_ego, P_ego) is the input of the target filters (fig_simulation_environment).
Only yaw rate, speed and accelerations are measured, so the ego's position and heading are
unobservable: their covariance grows without bound. The relative models use only the
observable part (psi_dot, v, a): their B_k columns for x, y vanish, and the heading enters
only through the target noise, which is isotropic in the paper's setup.
"""

from __future__ import annotations

import numpy as np

from ..sensors import Sensor, proprioceptive
from .core import Gaussian, Update
from .ekf import ExtendedKalmanFilter, global_ekf

#: The paper's CTRA process noise: cov(nu_psi_ddot, nu_a_dot) = diag(1 rad^2/s^4, 25 m^2/s^6).
PAPER_CTRA_NOISE = np.diag([1.0, 25.0])


class EgoEstimator:
    """CTRA ego EKF. ``sensor`` defaults to all four proprioceptive channels."""

    def __init__(self, sensor: Sensor | None = None, V=PAPER_CTRA_NOISE):
        self.sensor = sensor if sensor is not None else proprioceptive()
        self.ekf: ExtendedKalmanFilter = global_ekf("ctra", V)

    def initial_state(self, z, *, speed_sigma: float = 1.0, yaw_rate_sigma: float = 0.05,
                      acc_sigma: float = 1.0) -> Gaussian:
        """Start at the origin, heading 0 (the global pose is arbitrary and unobservable),
        with yaw rate, speed and acceleration from the first measurement where measured."""
        z = np.asarray(z, dtype=float)
        n = z.shape[0]
        x = np.zeros((n, 6))
        names = self.sensor.component_names
        for name, col in (("yaw_rate", 3), ("speed", 4), ("longitudinal_acceleration", 5)):
            if name in names:
                x[:, col] = z[:, names.index(name)]
        sig = np.array([1e-3, 1e-3, 1e-3, yaw_rate_sigma, speed_sigma, acc_sigma])
        return Gaussian(x, np.broadcast_to(np.diag(sig**2), (n, 6, 6)).copy())

    def predict(self, state: Gaussian, dt) -> Gaussian:
        return self.ekf.predict(state, dt)

    def update(self, state: Gaussian, z, mask=None) -> Update:
        return self.ekf.update(state, z, self.sensor, mask=mask)

    def step(self, state: Gaussian, dt, z, mask=None) -> Update:
        """Predict over ``dt`` and update with the proprioceptive measurement ``z``."""
        return self.update(self.predict(state, dt), z, mask)
