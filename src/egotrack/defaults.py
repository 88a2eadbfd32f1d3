"""The paper's numbers and egotrack's documented choices, each defined once.

Everything else (configuration defaults, the ego estimator, initialisation, the global
baseline) refers to these names; ``docs/study.md`` explains the choices.
"""

from __future__ import annotations

import numpy as np

#: The paper's CTRA process noise, ego and target (section "Simulation setup"):
#: cov(nu_psi_ddot, nu_a_dot) = diag(1 rad^2/s^4, 25 m^2/s^6).
PAPER_CTRA_NOISE: tuple[float, float] = (1.0, 25.0)

#: The white-noise-jerk variance the paper reports for models A and B (m^2/s^6, "~325").
PAPER_JERK_NOISE: float = 325.0

#: The paper's measurement interval (s), trajectory count and duration (s).
PAPER_DT_S: float = 0.04
PAPER_TRAJECTORIES: int = 50
PAPER_DURATION_S: float = 20.0

#: Initial standard deviations of state components that no measurement gives, by state name
#: (egotrack's choice; the paper sets the entries to zero and gives no covariance). They cover
#: road traffic: over-ground speeds up to ~30 m/s, accelerations ~5 m/s^2, any heading.
UNMEASURED_SIGMA: dict[str, float] = {
    "x_dot": 30.0, "y_dot": 30.0, "x_ddot": 5.0, "y_ddot": 5.0,
    "psi": float(np.pi), "psi_rel": float(np.pi), "psi_dot": 0.5, "v": 30.0, "a": 5.0,
}
#: Fallback for an unmeasured component whose name is not in :data:`UNMEASURED_SIGMA`.
UNMEASURED_SIGMA_OTHER: float = 10.0

#: The ego estimator starts at the origin with heading 0 (its global pose is arbitrary and
#: unobservable) with this standard deviation of x, y (m) and psi (rad).
EGO_POSE_SIGMA: float = 1e-3
#: ... and these of yaw rate (rad/s), speed (m/s) and acceleration (m/s^2) around the first
#: proprioceptive measurement.
EGO_INITIAL_SIGMA: dict[str, float] = {"psi_dot": 0.05, "v": 1.0, "a": 1.0}


def unmeasured_sigma(name: str) -> float:
    """The initial standard deviation of an unmeasured state component called *name*."""
    return UNMEASURED_SIGMA.get(name, UNMEASURED_SIGMA_OTHER)
