"""A Stone Soup multi-target tracker on egotrack's model C (docs/interop.md).

Three cars around a moving ego, 4 s at 25 Hz, relative-position detections (sigma 0.3 m, 95%
detection probability) plus Poisson clutter. Stone Soup's own components do the tracking
(ExtendedKalmanPredictor/Updater, DistanceHypothesiser with a Mahalanobis gate, GNN
assignment, a simple initiator and deleter); egotrack provides the transition model, which
looks the ego estimate up by timestamp (trackers pass no keyword arguments to the predictor).

Run it with ``python docs/examples/stonesoup_tracker.py`` (needs ``egotrack[stonesoup]``);
``tests/test_docs.py`` runs it too.
"""

import datetime
import time

import numpy as np
from stonesoup.dataassociator.neighbour import GNNWith2DAssignment
from stonesoup.deleter.time import UpdateTimeStepsDeleter
from stonesoup.hypothesiser.distance import DistanceHypothesiser
from stonesoup.initiator.simple import MultiMeasurementInitiator
from stonesoup.measures import Mahalanobis
from stonesoup.predictor.kalman import ExtendedKalmanPredictor
from stonesoup.tracker.simple import MultiTargetTracker
from stonesoup.types.detection import Clutter, Detection
from stonesoup.types.state import GaussianState
from stonesoup.updater.kalman import ExtendedKalmanUpdater

import egotrack as et
from egotrack import sensors
from egotrack.compiled.global_model import GlobalTransition
from egotrack.interop.stonesoup import EgoRelativeTransitionModel, as_linear_gaussian

rng = np.random.default_rng(7)
DT, K = 0.04, 100
V_TARGET, V_EGO = np.diag([0.05, 1.0]), np.diag([0.05, 1.0])  # (psi_ddot, a_dot) of the target, the ego
P_EGO = np.diag([0.0, 0.0, 1e-4, 0.01**2, 0.1**2, 0.2**2])  # error of the ego estimate
model = et.relative_model("C")  # state: x_rel, y_rel, psi_rel, psi_dot, v, a (mixed CTRA coordinates)

# 1. Truth from the model itself: the ego by CTRA, the targets by F_rel with the same ego noise.
ego = np.array([0.0, 0.0, 0.3, 0.02, 20.0, 0.0])
targets = np.array([[30.0, 0.0, 0.0, 0.0, 19.0, 0.0], [15.0, 3.5, 0.05, 0.0, 23.0, 0.5],
                    [45.0, -3.5, -0.02, 0.0, 17.0, 0.0]])
ego_ctra = GlobalTransition("ctra")
start, step = datetime.datetime(2024, 1, 1), datetime.timedelta(milliseconds=40)
times = [start + k * step for k in range(K)]
truth, ego_estimates = [], {}
for t in times:
    truth.append(targets.copy())
    estimate = ego + rng.normal(size=6) * np.sqrt(np.diag(P_EGO))
    ego_estimates[t] = GaussianState(estimate, P_EGO, timestamp=t)
    nu_e = rng.multivariate_normal([0, 0], V_EGO)
    nu = np.column_stack([rng.multivariate_normal([0, 0], V_TARGET, 3), np.tile(nu_e, (3, 1))])
    targets = model.transition(targets, np.tile(ego, (3, 1)), DT, nu)
    ego = ego_ctra.transition(ego[None], DT, nu_e[None])[0]

# 2. Detections with clutter.
measurement_model = as_linear_gaussian(sensors.relative_position(model, 0.3))  # Stone Soup's LinearGaussian
scans = []
for t, x in zip(times, truth, strict=True):
    dets = {Detection(p + rng.normal(size=2) * 0.3, timestamp=t, measurement_model=measurement_model)
            for p in x[:, :2] if rng.uniform() < 0.95}
    dets |= {Clutter(np.array([rng.uniform(0, 80), rng.uniform(-15, 15)]), timestamp=t,
                     measurement_model=measurement_model) for _ in range(rng.poisson(3))}
    scans.append((t, dets))

# 3. Stone Soup's tracker with egotrack's transition model.
transition = EgoRelativeTransitionModel(model=model, noise_covar=np.diag([*np.diag(V_TARGET), *np.diag(V_EGO)]),
                                        ego=ego_estimates)
predictor = ExtendedKalmanPredictor(transition)
updater = ExtendedKalmanUpdater(measurement_model, use_joseph_cov=True)
prior = GaussianState([0.0, 0.0, 0.0, 0.0, 20.0, 0.0], np.diag([1.0, 1.0, 0.1, 0.05, 5.0, 1.0]) ** 2)
associator = GNNWith2DAssignment(DistanceHypothesiser(predictor, updater, Mahalanobis(), missed_distance=3))
deleter = UpdateTimeStepsDeleter(time_steps_since_update=3)
tracker = MultiTargetTracker(
    initiator=MultiMeasurementInitiator(prior, deleter, associator, updater, measurement_model, min_points=5),
    deleter=deleter, detector=scans, data_associator=associator, updater=updater)
tic = time.perf_counter()
all_tracks = set()
for _, tracks in tracker:
    all_tracks |= tracks
elapsed = time.perf_counter() - tic

n_clutter = sum(isinstance(d, Clutter) for _, dets in scans for d in dets)
confirmed = [tr for tr in all_tracks if len(tr) >= 25]
print(f"{K} scans ({n_clutter} clutter detections) in {elapsed:.2f} s: {len(all_tracks)} tracks confirmed, "
      f"{len(confirmed)} lasted 1 s or more")
final = truth[-1]
for tr in sorted(confirmed, key=lambda tr: float(tr.state_vector[0])):
    x = np.asarray(tr.state_vector, dtype=float).ravel()
    if tr.timestamp != times[-1]:
        print(f"  track ended at {(tr.timestamp - start).total_seconds():.2f} s")
        continue
    i = int(np.argmin(np.hypot(*(final[:, :2] - x[:2]).T)))
    print(f"  at ({x[0]:5.1f}, {x[1]:5.1f}) m: position error {np.hypot(*(x[:2] - final[i, :2])):.2f} m, "
          f"speed {x[4]:.1f} m/s (truth {final[i, 4]:.1f}), psi_rel {x[2]:+.3f} rad (truth {final[i, 2]:+.3f})")
