"""Filters: one batched EKF for every model (fused compiled kernels), the ego estimator, track
initialisation, whole-sequence runs."""

from .core import Gaussian, History, Update
from .ego import EgoEstimator
from .ekf import (
    ExtendedKalmanFilter,
    FilterWarning,
    GlobalProcess,
    MeasurementPrediction,
    RelativeProcess,
    global_ekf,
    reference_step,
    relative_ekf,
)
from .init import initialize_paper, initialize_two_point
from .run import run_filter

__all__ = [
    "EgoEstimator",
    "ExtendedKalmanFilter",
    "FilterWarning",
    "Gaussian",
    "GlobalProcess",
    "History",
    "MeasurementPrediction",
    "RelativeProcess",
    "Update",
    "global_ekf",
    "initialize_paper",
    "initialize_two_point",
    "reference_step",
    "relative_ekf",
    "run_filter",
]
