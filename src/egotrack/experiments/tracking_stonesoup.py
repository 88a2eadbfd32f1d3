"""The peer in the same run: Stone Soup's ``MultiTargetTracker`` with GNN 2-D assignment.

Both peers get the same detections and (for the second) the same ego estimates as egotrack's
trackers, and Stone Soup's own components throughout: ``DistanceHypothesiser`` with the
Mahalanobis distance and the same χ² gate as egotrack (``missed_distance = √γ``),
``GNNWith2DAssignment``, a ``MultiMeasurementInitiator`` that confirms a track after
``stonesoup_min_points`` associated detections, and a deleter that removes a track after 3 scans
without an update or when its position variance (trace of the position block) passes
2 ``max_position_std_m``².

* ``stonesoup-naive-cv`` — what users commonly do: a constant-velocity model
  (``ConstantVelocity`` per axis, noise diffusion ``naive_cv_noise_m2ps3``) on the detections
  in the ego frame, as if the sensor stood still: no ego compensation at all;
* ``stonesoup-egotrack-model`` — egotrack's relative model as a Stone Soup transition model
  (:class:`egotrack.interop.stonesoup.EgoRelativeTransitionModel`, the same noise as egotrack's
  EKF, the ego estimate looked up by timestamp) with Stone Soup's EKF predictor and updater
  (Joseph form), and the paper's one-point start in the initiator's prior.

Only the relative-position sensor is supported here (Stone Soup's radar models use other
conventions).
"""

from __future__ import annotations

import datetime
import time

import numpy as np

from ..defaults import unmeasured_sigma
from ..errors import EgotrackError
from ..tracking import ScanResult, gate_threshold
from .config import TrackingConfig
from .setup import NoiseModel, tracking_filter
from .tracking import PreparedScene, TrackerRun

_EPOCH = datetime.datetime(2000, 1, 1)


def require_stonesoup() -> None:
    """Raise a clear error when Stone Soup is not installed."""
    try:
        import stonesoup  # noqa: F401
    except ImportError:
        raise EgotrackError("--compare stonesoup needs Stone Soup: pip install 'egotrack[stonesoup]'") from None


def _components(cfg: TrackingConfig, name: str):
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import CombinedLinearGaussianTransitionModel, ConstantVelocity
    from stonesoup.predictor.kalman import ExtendedKalmanPredictor, KalmanPredictor
    from stonesoup.types.state import GaussianState
    from stonesoup.updater.kalman import ExtendedKalmanUpdater, KalmanUpdater

    from ..interop.stonesoup import EgoRelativeTransitionModel, as_linear_gaussian

    sig = cfg.detections.position_std_m
    if name == "stonesoup-naive-cv":
        q = cfg.naive_cv_noise_m2ps3
        transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q)])
        measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=np.eye(2) * sig**2)
        prior = GaussianState(np.zeros(4), np.diag([sig**2, 30.0**2, sig**2, 30.0**2]))
        return KalmanPredictor(transition), KalmanUpdater(measurement), measurement, prior, (0, 2), None
    m, ekf, sensor = tracking_filter(cfg.model, cfg.variant, NoiseModel(), cfg.detections)
    ego: dict = {}
    transition = EgoRelativeTransitionModel(model=m, noise_covar=ekf.process.V, ego=ego)
    measurement = as_linear_gaussian(sensor)
    sd = [sig, sig, *(unmeasured_sigma(s) for s in m.state_names[2:])]
    prior = GaussianState(np.zeros(m.n), np.diag(np.square(sd)))
    return (ExtendedKalmanPredictor(transition), ExtendedKalmanUpdater(measurement, use_joseph_cov=True),
            measurement, prior, (0, 1), ego)


def run_stonesoup(prepared: PreparedScene, cfg: TrackingConfig, name: str) -> TrackerRun:
    """One Stone Soup peer (module docstring) on a prepared scene."""
    require_stonesoup()
    if cfg.detections.sensor != "position":
        raise EgotrackError("--compare stonesoup: only the position sensor is supported")
    from stonesoup.dataassociator.neighbour import GNNWith2DAssignment
    from stonesoup.deleter.error import CovarianceBasedDeleter
    from stonesoup.deleter.multi import CompositeDeleter
    from stonesoup.deleter.time import UpdateTimeStepsDeleter
    from stonesoup.hypothesiser.distance import DistanceHypothesiser
    from stonesoup.initiator.simple import MultiMeasurementInitiator
    from stonesoup.measures import Mahalanobis
    from stonesoup.tracker.simple import MultiTargetTracker
    from stonesoup.types.detection import Detection
    from stonesoup.types.state import GaussianState

    cfg = cfg.replace(detections=prepared.detection_settings(cfg))  # (real detections: egotrack's sigma)
    predictor, updater, measurement, prior, pos, ego = _components(cfg, name)
    scene = prepared.scene
    stamps = [_EPOCH + datetime.timedelta(seconds=float(t - scene.t[0])) for t in scene.t]
    if ego is not None:
        for k, ts in enumerate(stamps):
            ego[ts] = GaussianState(prepared.x_ego[k], prepared.P_ego[k], timestamp=ts)
    scans = [(ts, {Detection(z.reshape(-1, 1), timestamp=ts, measurement_model=measurement) for z in zs})
             for ts, zs in zip(stamps, prepared.z, strict=True)]
    gate = float(np.sqrt(gate_threshold(cfg.tracker.gate_probability, 2)))
    hyp = DistanceHypothesiser(predictor, updater, Mahalanobis(), missed_distance=gate)
    associator = GNNWith2DAssignment(hyp)
    deleter = CompositeDeleter([UpdateTimeStepsDeleter(time_steps_since_update=3),
                                CovarianceBasedDeleter(covar_trace_thresh=2 * cfg.tracker.max_position_std_m**2,
                                                       mapping=list(pos))], intersect=False)
    initiator = MultiMeasurementInitiator(prior, deleter, associator, updater, measurement,
                                          min_points=cfg.stonesoup_min_points)
    tracker = MultiTargetTracker(initiator=initiator, deleter=deleter, detector=scans, data_associator=associator,
                                 updater=updater)
    ids: dict[str, int] = {}
    results = []
    n = len(prior.state_vector)
    clock = time.perf_counter()
    for k, (_, tracks) in enumerate(tracker):
        now = time.perf_counter()
        live = sorted(tracks, key=lambda tr: ids.setdefault(tr.id, len(ids)))
        x = np.array([np.asarray(tr.state_vector, dtype=float).ravel() for tr in live]).reshape(len(live), n)
        P = np.array([np.asarray(tr.covar, dtype=float) for tr in live]).reshape(len(live), n, n)
        results.append(ScanResult(float(scene.t[k]), np.array([ids[tr.id] for tr in live], dtype=np.int64), x, P,
                                  np.zeros(0, dtype=np.int64), len(live), 0, 0, 0, now - clock))
        clock = time.perf_counter()
    return TrackerRun(name, scene.name, results, pos)


__all__ = ["require_stonesoup", "run_stonesoup"]
