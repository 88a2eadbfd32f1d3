"""Births: new tentative tracks from detections that no track explains.

* :func:`detection_positions` — the relative position (x forward, y left, m) of detections and
  its covariance: the Cartesian sensor's first two components, or a radar's range and azimuth
  (x = ρ cos φ, y = ρ sin φ, covariance J R Jᵀ to first order);
* :func:`pair_detections` — two-point births pair a detection with one of the previous scan's
  unused detections no farther than ``max_speed · Δt`` (nearest first, each used once;
  beyond a few thousand pairs a k-d tree keeps this O(D log D) in clutter);
* :class:`Initiator` — the new tracks' estimates: ``"two_point"``
  (:func:`egotrack.filters.initialize_two_point`: velocity from the pair, the model's own map
  into its state) or ``"paper"`` (:func:`egotrack.filters.initialize_paper`: the detection's
  position, every other component zero with its unmeasured prior).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from ..compiled.relative import RelativeModel
from ..errors import InputError, ModelError
from ..filters import Gaussian, initialize_paper, initialize_two_point
from ..sensors import Sensor
from .config import INITIATIONS

#: Up to this many (previous, current) pairs the distances are computed directly; beyond, a k-d tree.
BRUTE_FORCE_PAIRS = 4096


def detection_positions(sensor: Sensor, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative positions (D, 2) of detections *z* (D, m) and their covariances (D, 2, 2).

    Raises
    ------
    ModelError
        If the sensor measures neither (x, y, ...) nor (range, azimuth, ...).
    """
    names = tuple(sensor.component_names[:2])
    z = np.asarray(z, dtype=float)
    if names == ("x", "y"):
        return z[:, :2].copy(), np.broadcast_to(sensor.R[:2, :2], (z.shape[0], 2, 2)).copy()
    if names == ("range", "azimuth"):
        rho, phi = z[:, 0], z[:, 1]
        c, s = np.cos(phi), np.sin(phi)
        J = np.stack([np.stack([c, -rho * s], -1), np.stack([s, rho * c], -1)], -2)
        return np.column_stack([rho * c, rho * s]), J @ sensor.R[:2, :2] @ np.swapaxes(J, 1, 2)
    raise ModelError(f"sensor {sensor.name!r}: births need a position, i.e. components (x, y, ...) or "
                     f"(range, azimuth, ...), got {sensor.component_names}")


def pair_detections(previous: np.ndarray, current: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_previous, i_current) of position pairs at most *radius* apart, nearest first,
    each position used at most once."""
    if previous.shape[0] == 0 or current.shape[0] == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    if previous.shape[0] * current.shape[0] <= BRUTE_FORCE_PAIRS:
        d = np.hypot(current[:, None, 0] - previous[None, :, 0], current[:, None, 1] - previous[None, :, 1])
        cur, idx = np.nonzero(d <= radius)
        dist = d[cur, idx]
    else:
        tree = cKDTree(previous)
        dist, idx = tree.query(current, k=min(4, previous.shape[0]), distance_upper_bound=radius)
        dist, idx = dist.reshape(current.shape[0], -1), idx.reshape(current.shape[0], -1)
        cur = np.repeat(np.arange(current.shape[0]), dist.shape[1])
        dist, idx = dist.ravel(), idx.ravel()
        ok = np.isfinite(dist)
        cur, dist, idx = cur[ok], dist[ok], idx[ok]
    used_prev, used_cur = set(), set()
    out_p, out_c = [], []
    for j in np.argsort(dist, kind="stable"):
        p, c = int(idx[j]), int(cur[j])
        if p in used_prev or c in used_cur:
            continue
        used_prev.add(p)
        used_cur.add(c)
        out_p.append(p)
        out_c.append(c)
    return np.array(out_p, dtype=np.intp), np.array(out_c, dtype=np.intp)


class Initiator:
    """The estimate a new track starts with (module docstring).

    Parameters
    ----------
    model : RelativeModel
        The filter's relative model (its first two state components are the relative position).
    sensor : Sensor
        The tracker's sensor (Cartesian position or radar).
    method : str
        ``"two_point"`` or ``"paper"``.
    to_state : callable, optional
        Turns the newborn :class:`~egotrack.filters.Gaussian` into the filter's state (an IMM's
        mode-conditioned form); default: the Gaussian itself.
    """

    def __init__(self, model: RelativeModel, sensor: Sensor, method: str = "two_point",
                 to_state: Callable[[Gaussian], object] | None = None):
        if method not in INITIATIONS:
            raise InputError(f"method: expected one of {', '.join(INITIATIONS)}, got {method!r}")
        detection_positions(sensor, np.zeros((0, sensor.dim)))  # refuses a sensor without a position
        self.model, self.sensor, self.method = model, sensor, method
        self.to_state = to_state or (lambda g: g)

    @property
    def cartesian(self) -> bool:
        """The sensor measures the position directly (x, y, ...)."""
        return tuple(self.sensor.component_names[:2]) == ("x", "y")

    @property
    def two_point(self) -> bool:
        return self.method == "two_point"

    def start(self, z: np.ndarray, x_ego: np.ndarray | None, *, z_previous: np.ndarray | None = None,
              dt: float | None = None):
        """New tracks at the time of detections *z* (B, m): from them alone (``"paper"``) or with
        their partners *z_previous* (B, m) of the scan *dt* seconds earlier (``"two_point"``);
        *x_ego* (B, n_ego) is the ego estimate now (None for a model without ego)."""
        p1, R1 = detection_positions(self.sensor, z)
        b = p1.shape[0]
        xe = np.zeros((b, self.model.n_ego)) if x_ego is None else x_ego
        if not self.two_point:
            if self.sensor.component_names[:2] == ("x", "y"):
                return self.to_state(initialize_paper(self.model, p1, R1[0]))
            return self.to_state(Gaussian.concatenate([initialize_paper(self.model, p1[i:i + 1], R1[i])
                                                       for i in range(b)]))
        p0, _ = detection_positions(self.sensor, z_previous)
        if self.sensor.component_names[:2] == ("x", "y"):
            return self.to_state(initialize_two_point(self.model, p0, p1, dt, xe, R1[0]))
        # radar: one covariance per detection (the later one's; the pair is close)
        return self.to_state(Gaussian.concatenate([
            initialize_two_point(self.model, p0[i:i + 1], p1[i:i + 1], dt, xe[i:i + 1], R1[i]) for i in range(b)]))


__all__ = ["Initiator", "detection_positions", "pair_detections"]
