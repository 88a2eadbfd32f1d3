"""Filters: one batched EKF for every model, the ego estimator, track initialisation."""

from .core import Gaussian, Update
from .ego import EgoEstimator
from .ekf import ExtendedKalmanFilter, GlobalProcess, MeasurementPrediction, RelativeProcess, global_ekf, relative_ekf
from .init import initialize_paper, initialize_two_point
from .run import History, run_filter

__all__ = [
    "EgoEstimator",
    "ExtendedKalmanFilter",
    "Gaussian",
    "GlobalProcess",
    "History",
    "MeasurementPrediction",
    "RelativeProcess",
    "Update",
    "global_ekf",
    "initialize_paper",
    "initialize_two_point",
    "relative_ekf",
    "run_filter",
]
