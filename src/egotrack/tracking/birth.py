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

from .. import validation as check
from ..compiled.relative import RelativeModel, checked_model
from ..errors import InputError, ModelError
from ..filters import Gaussian, initialize_paper
from ..filters.core import frozen
from ..filters.init import two_point_estimate
from ..sensors import Sensor
from .config import INITIATIONS
from .protocol import is_sensor, takes_ego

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
        return z[:, :2].copy(), np.repeat(sensor.R[None, :2, :2], z.shape[0], axis=0)
    if names == ("range", "azimuth"):
        rho, phi = z[:, 0], z[:, 1]
        c, s = np.cos(phi), np.sin(phi)
        J = np.stack([np.stack([c, -rho * s], -1), np.stack([s, rho * c], -1)], -2)
        return np.column_stack([rho * c, rho * s]), J @ sensor.R[:2, :2] @ np.swapaxes(J, 1, 2)
    raise ModelError(f"sensor {sensor.name!r}: births need a position, i.e. components (x, y, ...) or "
                     f"(range, azimuth, ...), got {sensor.component_names}")


#: A radar detection starts a track only where its position's cross-range standard deviation,
#: range x sigma_azimuth, is above this fraction of sigma_range: at range 0 the position covariance
#: J R Jᵀ is singular (the azimuth moves nothing), and near it no start is positive definite.
MIN_CROSS_RANGE_FRACTION = 1e-5


def can_start(sensor: Sensor, z: np.ndarray) -> np.ndarray:
    """Which detections *z* (D, m) give a position to start a track from (D,): every one of a
    Cartesian sensor, a radar's where range x sigma_azimuth > MIN_CROSS_RANGE_FRACTION x
    sigma_range (not at or next to range 0, nor at a negative range)."""
    if tuple(sensor.component_names[:2]) != ("range", "azimuth"):
        return np.ones(z.shape[0], dtype=bool)
    sigma_range, sigma_azimuth = np.sqrt(np.diag(sensor.R)[:2])
    return z[:, 0] * sigma_azimuth > MIN_CROSS_RANGE_FRACTION * sigma_range


def pair_detections(previous: np.ndarray, current: np.ndarray, radius: float, *,
                    compiled: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i_previous, i_current) of position pairs at most *radius* apart, nearest first,
    each position used at most once.

    Up to ``BRUTE_FORCE_PAIRS`` position pairs the candidates come from every distance, beyond
    it from a k-d tree (the same candidates in the same order). The choice among them is a loop
    over the candidates, nearest first: in Python here, the reference, or compiled where
    *compiled* (:func:`.compiled.greedy_pairs`, the tracker's numba path). After a gap of tens of
    seconds the radius covers the whole field: 1000 × 1000 positions, 10⁶ candidates, took
    about 1 s in the Python loop and take about 0.3 s compiled, where the candidates' sort is
    most of it (found by review; the candidates had come from the 4 nearest, too few). The
    tracker's numba path for few pairs is :func:`.compiled.birth_pairs`.
    """
    if previous.shape[0] == 0 or current.shape[0] == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    if previous.shape[0] * current.shape[0] <= BRUTE_FORCE_PAIRS:
        d = np.hypot(current[:, None, 0] - previous[None, :, 0], current[:, None, 1] - previous[None, :, 1])
        cur, idx = np.nonzero(d <= radius)
        dist = d[cur, idx]
    else:  # the same candidate pairs, in the same order, found by a k-d tree
        from scipy.spatial import cKDTree

        # every previous position within the radius (a hair more: the tree's distances may round
        # otherwise), then the brute force's own distances and test. The 4 nearest alone, and a
        # strict bound, had found fewer pairs (58 of 69 in a dense case; review).
        near = cKDTree(current).sparse_distance_matrix(cKDTree(previous), radius * (1 + 1e-9), output_type="ndarray")
        key = np.sort(near["i"].astype(np.intp) * previous.shape[0] + near["j"])  # the order current, then previous
        cur, idx = np.divmod(key, previous.shape[0])
        dist = np.hypot(current[cur, 0] - previous[idx, 0], current[cur, 1] - previous[idx, 1])
        ok = dist <= radius
        cur, dist, idx = cur[ok], dist[ok], idx[ok]
    if compiled:
        from .compiled import greedy_pairs

        return greedy_pairs(idx, cur, dist, previous.shape[0], current.shape[0])  # (intp, float64, contiguous)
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
        mode-conditioned form, e.g. ``imm.initial_state``); default: the Gaussian itself. One
        that takes ``x_ego`` and ``P_ego`` keywords also gets the ego estimate the tracks start
        at (an IMM whose modes' conversions depend on the ego needs it).
    """

    def __init__(self, model: RelativeModel, sensor: Sensor, method: str = "two_point",
                 to_state: Callable[[Gaussian], object] | None = None):
        checked_model(model)
        if not is_sensor(sensor):
            raise InputError(f"sensor: expected an egotrack Sensor (or an IMM's ModeSensors), got "
                             f"{type(sensor).__name__}")
        space = getattr(sensor, "state_space", None)
        if space is not None and space != model.state_space:
            raise InputError(f"sensor: {sensor.name!r} was built for another model than {model.name!r}")
        if method not in INITIATIONS:
            raise InputError(f"method: expected one of {', '.join(INITIATIONS)}, got {method!r}")
        detection_positions(sensor, np.zeros((0, sensor.dim)))  # refuses a sensor without a position
        if method == "two_point" and not hasattr(model.kernels, "from_motion"):
            raise ModelError(f"two-point initialisation needs the target model {model.dynamics.target.name!r} to "
                             "define from_motion (the state for a position and velocity over ground)")
        self.model, self.sensor, self.method = model, sensor, method
        self.to_state = to_state or (lambda g: g)
        self._to_state_takes_ego = to_state is not None and takes_ego(to_state)

    @property
    def cartesian(self) -> bool:
        """The sensor measures the position directly (x, y, ...)."""
        return tuple(self.sensor.component_names[:2]) == ("x", "y")

    @property
    def two_point(self) -> bool:
        return self.method == "two_point"

    def start(self, z: np.ndarray, x_ego: np.ndarray | None, *, z_previous: np.ndarray | None = None,
              dt: float | None = None, P_ego: np.ndarray | None = None):
        """New tracks at the time of detections *z* (B, m): from them alone (``"paper"``) or with
        their partners *z_previous* (B, m) of the scan *dt* seconds earlier (``"two_point"``);
        *x_ego* (B, n_ego) is the ego estimate now (None for a model without ego), *P_ego* its
        covariance (n_ego, n_ego) or (B, n_ego, n_ego), for a ``to_state`` that takes it."""
        z = check.batch("z", z, self.sensor.dim)
        b = z.shape[0]
        if x_ego is not None:
            x_ego = check.batch("x_ego", x_ego, self.model.n_ego, b)
        previous = None
        if self.two_point:
            previous = detection_positions(self.sensor, check.batch("z_previous", z_previous, self.sensor.dim, b))[0]
            dt = float(check.steps("dt", dt, 1)[0])
        return self.start_at(*detection_positions(self.sensor, z), x_ego, previous=previous, dt=dt, P_ego=P_ego)

    def start_at(self, positions: np.ndarray, covariances: np.ndarray, x_ego: np.ndarray | None, *,
                 previous: np.ndarray | None = None, dt: float | None = None, P_ego: np.ndarray | None = None):
        """:meth:`start` from the detections' positions (B, 2) and their covariances (B, 2, 2)
        (:func:`detection_positions`), and for ``"two_point"`` the partners' positions *previous*
        (B, 2) and *dt* > 0: the tracker's births, on a scan it has checked."""
        b = positions.shape[0]
        xe = np.zeros((b, self.model.n_ego)) if x_ego is None else x_ego
        if not self.two_point:
            if self.cartesian:
                born = initialize_paper(self.model, positions, covariances[0])
            else:
                born = Gaussian.concatenate([initialize_paper(self.model, positions[i:i + 1], covariances[i])
                                             for i in range(b)])
        elif self.cartesian:
            born = two_point_estimate(self.model, previous, positions, dt, xe, covariances[0])
        else:  # radar: one covariance per detection (the later one's; the pair is close)
            born = Gaussian.concatenate([two_point_estimate(self.model, previous[i:i + 1], positions[i:i + 1], dt,
                                                            xe[i:i + 1], covariances[i]) for i in range(b)])
        # finite and positive semi-definite by construction (reset_to_prior): marked checked, so
        # the filter takes the tracks without checking every one of them again next scan
        born = frozen(born.x, born.P, self.model.state_space)
        if self._to_state_takes_ego and x_ego is not None:
            return self.to_state(born, x_ego=x_ego, P_ego=P_ego)
        return self.to_state(born)


__all__ = ["MIN_CROSS_RANGE_FRACTION", "Initiator", "can_start", "detection_positions", "pair_detections"]
