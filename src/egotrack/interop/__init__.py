"""Adapters to other tracking libraries. Each lives in its own module and imports its library
there, so ``import egotrack`` (and ``import egotrack.interop``) never imports either:

* :mod:`egotrack.interop.stonesoup` — a Stone Soup ``TransitionModel`` for any compiled relative
  model (analytic Jacobian, ``covar`` = B P_ego B^T + G V G^T) and a ``MeasurementModel`` for any
  egotrack :class:`~egotrack.sensors.Sensor` (radar included); needs ``egotrack[stonesoup]``.
* :mod:`egotrack.interop.filterpy` — ``fx``/``hx``, Jacobians, noise matrices and one-step helpers
  for FilterPy's ``ExtendedKalmanFilter`` and ``UnscentedKalmanFilter``; needs ``egotrack[filterpy]``.

See ``docs/interop.md``.
"""

__all__: list[str] = []
