"""What the tracker needs of a filter and of its states (a ``typing.Protocol``, not a base class).

The tracker runs *any* filter with the interface of :class:`egotrack.filters.ExtendedKalmanFilter`
— the EKF over A, B, C or a user model today, an IMM later — and never looks inside it:

* ``n`` — the state dimension;
* ``predict(state, dt, x_ego=None, P_ego=None) -> state`` — every track over the same step;
* ``predict_measurement(state, sensor, x_ego=None, P_ego=None)`` — an object with ``z`` (N, m)
  and ``S`` (N, m, m): the predicted measurement and the innovation covariance the update uses
  (gating and association are built on them);
* ``update(state, z, sensor, x_ego=None, P_ego=None, mask=None)`` — an object with ``state``:
  tracks whose ``mask`` is False keep their prediction.

A state holds N tracks: ``x`` (N, n), ``P`` (N, n, n), ``n_tracks``, ``take(index)`` (a subset)
and the classmethod ``concatenate(states)``; the tracker keeps *all* its tracks in one state and
uses ``take``/``concatenate`` for deaths and births.

Two optional hooks let a filter whose state is more than a Gaussian (an IMM's mode
probabilities) take part fully:

* ``filter.merge(components, weights, counts) -> state`` — JPDA's combined update:
  ``components`` holds ``counts[i]`` alternatives of track i one after the other (its
  prediction, then one update per gated detection), ``weights`` their association
  probabilities (summing to 1 per track); a ``merge`` with ``x_ego`` and ``P_ego`` keywords
  also gets the scan's ego estimate (for the IMM, whose modes' conversions may depend on it);
  without ``merge``, states must be
  :class:`egotrack.filters.Gaussian` and are merged by moment matching
  (:func:`egotrack.filters.mixture.moment_match`);
* the initiator's ``to_state`` (``egotrack.tracking.birth.Initiator``) turns a newborn
  :class:`~egotrack.filters.Gaussian` into the filter's state.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class TrackState(Protocol):
    """N tracks' estimates in one object (as :class:`egotrack.filters.Gaussian`)."""

    @property
    def x(self) -> np.ndarray: ...

    @property
    def P(self) -> np.ndarray: ...

    @property
    def n_tracks(self) -> int: ...

    def take(self, index) -> TrackState: ...

    @classmethod
    def concatenate(cls, states: Sequence[TrackState]) -> TrackState: ...


@runtime_checkable
class TrackFilter(Protocol):
    """The filter interface the tracker runs (that of :class:`egotrack.filters.ExtendedKalmanFilter`)."""

    n: int
    n_ego: int  # width of the ego state the filter takes (0: none)

    def predict(self, state: Any, dt, x_ego=None, P_ego=None) -> Any: ...

    def predict_measurement(self, state: Any, sensor: Any, x_ego=None, P_ego=None) -> Any: ...

    def update(self, state: Any, z, sensor: Any, x_ego=None, P_ego=None, mask=None) -> Any: ...


#: What the tracker and its initiator read of a sensor (an egotrack Sensor, or an IMM's
#: ModeSensors, which carries one per mode).
SENSOR_ATTRIBUTES = ("dim", "component_names", "angle_components", "R")


def is_sensor(obj: Any) -> bool:
    """Whether *obj* has what the tracker reads of a sensor (:data:`SENSOR_ATTRIBUTES`)."""
    return all(hasattr(obj, a) for a in SENSOR_ATTRIBUTES)


def takes_ego(fn: Any) -> bool:
    """Whether the optional hook *fn* (``merge``, an initiator's ``to_state``) takes the ego
    estimate: an ``x_ego`` keyword (and then ``P_ego``); a callable whose signature cannot be
    read does not."""
    try:
        return "x_ego" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


__all__ = ["SENSOR_ATTRIBUTES", "TrackFilter", "TrackState", "is_sensor", "takes_ego"]
