"""Run a filter over a whole sequence and record its history, so callers write no loops."""

from __future__ import annotations

from ..errors import InputError
from ..sensors import Sensor
from .core import Gaussian, History
from .ekf import ExtendedKalmanFilter


def run_filter(ekf: ExtendedKalmanFilter, initial: Gaussian, dt, z, sensor: Sensor, *, x_ego=None, P_ego=None,
               mask=None, record_covariance: bool = True) -> History:
    """Filter a whole sequence: every input checked once, then one fused step per time step.

    Parameters
    ----------
    ekf : ExtendedKalmanFilter
        The filter.
    initial : Gaussian
        The estimate at step 0 (N tracks).
    dt : array_like, shape (K,) or (K, N)
        ``dt[k]`` is the step from k - 1 to k (s); ``dt[0]`` is not used.
    z : array_like, shape (K, N, m)
        The measurements; ``z[0]`` is not used (step 0 is the initial estimate). Non-finite
        entries are allowed only where *mask* is False.
    sensor : Sensor
        A sensor built for the filter's model.
    x_ego, P_ego : array_like, optional
        The ego estimate per step and track, (K, N, n_ego) and (K, N, n_ego, n_ego), or one per
        step for every track, (K, n_ego) and (K, n_ego, n_ego), and P_ego also one
        (n_ego, n_ego) for all: index k - 1 is used to predict into step k, and index k for the
        update at step k.
    mask : array_like of bool, shape (K, N), optional
        True where a track has a measurement (default: all).
    record_covariance : bool
        Keep P of every step (default True).

    Returns
    -------
    History
        x, P, NIS, log-likelihood, innovation and status of every step.

    Raises
    ------
    InputError
        For malformed or non-finite inputs (the argument, and the step and track, named); nothing
        is run.
    """
    if not callable(getattr(ekf, "run", None)):
        raise InputError(f"ekf: expected a filter (an ExtendedKalmanFilter from relative_ekf or global_ekf, or an "
                         f"InteractingMultipleModel), got {type(ekf).__name__}")
    return ekf.run(initial, dt, z, sensor, x_ego=x_ego, P_ego=P_ego, mask=mask, record_covariance=record_covariance)
