"""Filters: one batched EKF for every model, the ego estimator, track initialisation."""

from .core import Gaussian, Update, wrap
from .ego import PAPER_CTRA_NOISE, EgoEstimator
from .ekf import ExtendedKalmanFilter, GlobalProcess, RelativeProcess, global_ekf, relative_ekf
from .init import UNMEASURED_SIGMA, initialize_paper, initialize_two_point
from .run import History, run_filter

__all__ = [
    "PAPER_CTRA_NOISE", "UNMEASURED_SIGMA", "EgoEstimator", "ExtendedKalmanFilter", "Gaussian", "GlobalProcess",
    "History", "RelativeProcess", "Update", "global_ekf", "initialize_paper", "initialize_two_point",
    "relative_ekf", "run_filter", "wrap",
]
