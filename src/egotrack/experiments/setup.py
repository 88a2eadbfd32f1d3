"""One setup for every pipeline: the filters, sensors and initial states an experiment runs.

The study, ``egotrack evaluate``, the observability study (and the tracker's runs) build their
filters here and nowhere else, so that a model gets the same noise matrix, the same sensors and
the same initial covariance whichever pipeline runs it:

* :class:`NoiseModel` — the filters' noise: target noise by the target model's kind (a heading
  model such as CTRA: diag of its two variances; a Cartesian chain such as white-noise jerk:
  the same white-noise variance on both axes) and the ego's CTRA noise;
* :func:`relative_filter` — a relative model's EKF and its position sensor (with the matched
  heading perturbation of :mod:`egotrack.filters.perturbation` when the noise model has one);
* :func:`scenario_noise` — the noise the study's reference trajectories are generated with: the
  true noise model of the bound (:mod:`egotrack.analysis.bounds`);
* :func:`initial_estimate` — the paper's initialisation or the two-point one;
* :func:`ego_sensor` / :func:`ego_estimator` — the proprioceptive sensor and the ego EKF;
* :func:`global_baseline` and :func:`global_baseline_initial` — the joint global-frame EKF of
  eq_target_dyn_global and its start: the ego at the origin with heading 0 (its pose is
  arbitrary), the target at the first relative measurement.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..compiled.relative import RelativeModel, relative_model
from ..defaults import EGO_POSE_SIGMA, PAPER_CTRA_NOISE, PAPER_JERK_NOISE, unmeasured_sigma
from ..filters import EgoEstimator, ExtendedKalmanFilter, Gaussian, initialize_paper, initialize_two_point, relative_ekf
from ..filters.global_baseline import joint_global_ekf, joint_sensor, pair_model
from ..filters.imm import IMMState, InteractingMultipleModel, ModeSensors
from ..filters.perturbation import heading_perturbation
from ..sensors import Sensor, proprioceptive, radar, relative_position
from ..simulation.detections import DetectionSettings
from ..simulation.scenarios import Scenario
from ..symbolic.models import GlobalModel


@dataclass(frozen=True)
class NoiseModel:
    """The filters' process noise (variances).

    ``heading``: the two noise variances of a heading-type target model (CTRA: psi_ddot in
    rad^2/s^4 and a_dot in m^2/s^6); ``white``: the variance of each axis of a Cartesian chain's
    driving noise (white-noise jerk: m^2/s^6); ``ego``: the ego CTRA's two variances;
    ``heading_perturbation``: the variance (rad^2) of a white perturbation of the target's and the
    ego's heading after every step, which the filters then model (0: none, the paper's filters)."""

    heading: tuple[float, float] = PAPER_CTRA_NOISE
    white: float = PAPER_JERK_NOISE
    ego: tuple[float, float] = PAPER_CTRA_NOISE
    heading_perturbation: float = 0.0

    def target(self, model: GlobalModel) -> np.ndarray:
        """The target model's noise covariance (n_t, n_t), chosen by the model's layout."""
        if model.layout.kind == "heading":
            if model.n_noises != len(self.heading):
                raise ValueError(f"target model {model.name!r} has {model.n_noises} noises, "
                                 f"the heading noise {len(self.heading)}")
            return np.diag(self.heading)
        return self.white * np.eye(model.n_noises)

    def scaled_target(self, scale: float) -> NoiseModel:
        """The same noise with the target's variances (heading and white) times *scale*: an IMM
        mode's."""
        return dataclasses.replace(self, heading=tuple(float(h) * scale for h in self.heading),
                                   white=self.white * scale)

    def relative(self, model: RelativeModel) -> np.ndarray:
        """V of a relative model: target noises, then ego noises (block diagonal)."""
        vt = self.target(model.dynamics.target)
        ve = np.diag(self.ego)
        return np.block([[vt, np.zeros((vt.shape[0], ve.shape[1]))], [np.zeros((ve.shape[0], vt.shape[1])), ve]])


def ego_sensor(sigmas: dict[str, float | None]) -> Sensor:
    """The proprioceptive sensor with these channels' noise (None: channel off)."""
    return proprioceptive(**sigmas)


#: Recording fields of the proprioceptive channels.
EGO_FIELDS = {"yaw_rate": "yaw_rate", "speed": "speed", "longitudinal_acceleration": "accel_lon",
              "lateral_acceleration": "accel_lat"}
#: Floor for a noise level estimated from the data (m).
MIN_SIGMA_M = 0.05


def recording_ego_sensor(cfg, ground_truth: bool) -> tuple[tuple[str, ...], Sensor]:
    """The proprioceptive channels used on a recording (all of :data:`EGO_FIELDS` where a
    ground truth is simulated from, else the car's own yaw rate, speed and longitudinal
    acceleration) and their sensor, with the noise of *cfg*'s ``*_std_*`` fields."""
    channels = tuple(EGO_FIELDS) if ground_truth else ("yaw_rate", "speed", "longitudinal_acceleration")
    sigmas = {"yaw_rate": cfg.yaw_rate_std_radps, "speed": cfg.speed_std_mps,
              "longitudinal_acceleration": cfg.accel_lon_std_mps2, "lateral_acceleration": cfg.accel_lat_std_mps2}
    return channels, ego_sensor({c: (sigmas[c] if c in channels else None) for c in sigmas})


def ego_estimator(sensor: Sensor, noise: NoiseModel) -> EgoEstimator:
    """The CTRA ego EKF on *sensor*."""
    return EgoEstimator(sensor, np.diag(noise.ego))


def relative_filter(name: str, variant: str, noise: NoiseModel, position_std, *,
                    second_order: bool = False) -> tuple[RelativeModel, ExtendedKalmanFilter, Sensor]:
    """The compiled model *name* (A, B, C), its EKF with *noise*, and its relative position sensor
    with standard deviations *position_std* (m, x and y)."""
    m = relative_model(name, variant=variant)
    extra = heading_perturbation(m, noise.heading_perturbation) if noise.heading_perturbation > 0 else None
    ekf = relative_ekf(m, noise.relative(m), second_order=second_order, extra_noise=extra)
    return m, ekf, relative_position(m, [float(s) for s in position_std])


#: The model the bounds are computed with (:mod:`egotrack.analysis.bounds`): the study's reference
#: trajectories' own (CTRA target and ego, mixed CTRA coordinates, exact transition).
BOUND_MODEL = "C"


def scenario_noise(scenario: Scenario, white: float = PAPER_JERK_NOISE) -> NoiseModel:
    """The noise the reference trajectories of *scenario* are generated with: its CTRA noise for
    the target and the ego and its heading perturbation (for the bound's true noise model; *white*
    only matters for Cartesian target models, which the generator does not use)."""
    return NoiseModel(heading=tuple(scenario.ctra_noise), white=white, ego=tuple(scenario.ctra_noise),
                      heading_perturbation=scenario.heading_perturbation_std_rad ** 2)


def initial_estimate(model: RelativeModel, z, R, method: str = "paper", *, z_next=None, dt: float | None = None,
                     x_ego=None) -> Gaussian:
    """The estimate a track starts with: ``"paper"`` (from the first measurement *z*, the rest
    zero) or ``"two_point"`` (at the time of *z_next*, ``dt`` after *z*, with the ego estimate
    *x_ego* at that time)."""
    if method == "paper":
        return initialize_paper(model, z, R)
    if method == "two_point":
        return initialize_two_point(model, z, z_next, dt, x_ego, R)
    raise ValueError(f"initialization: expected paper or two_point, got {method!r}")


def global_baseline(position_std, sensor_e: Sensor, noise: NoiseModel) -> tuple[ExtendedKalmanFilter, Sensor]:
    """The joint (target CTRA, ego CTRA) EKF over ground and its sensor: the relative position
    (standard deviations *position_std*, m) and the ego's proprioceptive channels."""
    ekf = joint_global_ekf(np.diag(noise.heading), np.diag(noise.ego))
    return ekf, joint_sensor([float(s) for s in position_std], sensor_e)


def global_baseline_initial(z0, R, x_ego0, P_ego0) -> Gaussian:
    """Start of the joint global EKF: the ego at the origin with heading 0 (pose standard deviation
    EGO_POSE_SIGMA), its yaw rate, speed and acceleration and their covariance from the ego
    estimate (*x_ego0* (N, 6), *P_ego0* (N, 6, 6)); the target at the relative measurement *z0*
    (covariance *R*), its unmeasured components zero with their UNMEASURED_SIGMA."""
    z0 = np.asarray(z0, dtype=float)
    n = z0.shape[0]
    names = pair_model().state_names
    x0 = np.zeros((n, 12))
    P0 = np.zeros((n, 12, 12))
    x0[:, :2] = z0                          # ego at the origin, heading 0: global = relative
    P0[:, :2, :2] = R
    for i in range(2, 6):
        P0[:, i, i] = unmeasured_sigma(names[i].removesuffix("_t")) ** 2
    x0[:, 9:] = np.asarray(x_ego0)[:, 3:]
    P0[:, 6:9, 6:9] = np.eye(3) * EGO_POSE_SIGMA**2
    P0[:, 9:, 9:] = np.asarray(P_ego0)[:, 3:, 3:]
    return Gaussian(x0, P0)


def tracking_filter(name: str, variant: str, noise: NoiseModel, detections: DetectionSettings
                    ) -> tuple[RelativeModel, ExtendedKalmanFilter, Sensor]:
    """The tracker's model *name*, its EKF (as :func:`relative_filter`) and the sensor of the
    simulated *detections*: relative position, or radar (range, azimuth, range rate) with their
    noise."""
    m, ekf, sensor = relative_filter(name, variant, noise, (detections.position_std_m,) * 2)
    if detections.sensor == "radar":
        sensor = radar(m, detections.range_std_m, detections.azimuth_std_rad, detections.range_rate_std_mps)
    return m, ekf, sensor


def imm_filter(cfg, noise: NoiseModel, position_std, *, second_order: bool = False
               ) -> tuple[InteractingMultipleModel, ModeSensors]:
    """The IMM of an :class:`~egotrack.experiments.config.IMMConfig` *cfg* and its sensors: mode j
    is :func:`relative_filter` of ``cfg.models[j]`` (variant ``cfg.variant``) with the target
    noise of *noise* scaled by ``cfg.noise_scales[j]``, measured by its own relative position
    sensor (standard deviations *position_std*, m); ``cfg.markov``, ``cfg.initial_probabilities``
    ``cfg.output`` and ``cfg.conversion_order`` as
    :class:`~egotrack.filters.imm.InteractingMultipleModel` takes them."""
    filters, sensors = [], []
    for name, scale in zip(cfg.models, cfg.noise_scales, strict=True):
        _, ekf, sensor = relative_filter(name, cfg.variant, noise.scaled_target(scale), position_std,
                                         second_order=second_order)
        filters.append(ekf)
        sensors.append(sensor)
    imm = InteractingMultipleModel(filters, cfg.markov, cfg.initial_probabilities, output=cfg.output,
                                   conversion_order=cfg.conversion_order)
    return imm, ModeSensors(tuple(sensors))


def imm_initial(imm: InteractingMultipleModel, z, R, method: str = "paper", *, z_next=None, dt: float | None = None,
                x_ego=None, P_ego=None) -> IMMState:
    """New IMM tracks: every mode from its own model's :func:`initial_estimate` (same arguments),
    with the IMM's initial mode probabilities."""
    starts = [initial_estimate(m, z, R, method, z_next=z_next, dt=dt, x_ego=x_ego) for m in imm.models]
    return imm.initial_state(starts, x_ego=x_ego, P_ego=P_ego)


__all__ = ["BOUND_MODEL", "NoiseModel", "ego_estimator", "ego_sensor", "global_baseline", "global_baseline_initial",
           "imm_filter", "imm_initial", "initial_estimate", "relative_filter", "scenario_noise", "tracking_filter"]
