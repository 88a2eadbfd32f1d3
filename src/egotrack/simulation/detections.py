"""Detections from truth: a sensor's field of view, detection probability, noise and clutter.

Per scan, every true target inside the field of view is detected with probability P_D; its
detection is the true measurement plus white Gaussian noise; on top come false detections,
Poisson-distributed in number (mean ``clutter_per_scan``) and uniform over the field of view.
The detections of a scan are shuffled, so a tracker cannot read the truth from their order.

Two sensors (:attr:`DetectionSettings.sensor`), the two of :mod:`egotrack.sensors`:

* ``"position"`` — relative position (x forward, y left) in ego axes, σ per axis;
  clutter uniform in area over the field of view, so its density is
  λ = clutter_per_scan / area (per m²);
* ``"radar"`` — range ρ, azimuth φ (from the ego's x axis, left positive) and range rate
  ρ̇ = p·Δv/|p| with Δv the target-minus-ego velocity over ground in ego axes (the radar of
  :func:`egotrack.sensors.radar`: it depends on the ego's motion). Clutter is uniform in
  (ρ, φ, ρ̇) over [min_range, range] × field of view × [-max_clutter_range_rate,
  +max_clutter_range_rate], so its density is constant in measurement space.

Everything is drawn from one ``numpy.random.Generator`` seeded by the caller, scan after scan in
a fixed order: the same seed gives the same detections.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._records import ArrayRecord
from ..errors import InputError
from ..geometry import wrap_angle
from ..settings import Settings, choice, positive, setting

SENSOR_KINDS = ("position", "radar")


def _opening(v) -> float:
    x = positive()(v)
    if x > 360.0:
        raise ValueError(f"expected an angle in (0, 360] degrees, got {v!r}")
    return x


@dataclass(frozen=True)
class DetectionSettings(Settings):
    """The simulated sensor: field of view, detection probability, clutter and noise."""

    title = "simulated detections: field of view, Pd, clutter, noise"
    sensor: str = setting("position", '"position": relative (x, y); "radar": range, azimuth, range rate',
                          choice(SENSOR_KINDS))
    pd: float = setting(0.9, "detection probability inside the field of view", positive(below=1.0 + 1e-12))
    clutter_per_scan: float = setting(5.0, "mean number of false detections per scan (Poisson)",
                                      positive(allow_zero=True))
    fov_deg: float = setting(120.0, "opening angle of the field of view, centred on the ego's x axis (<= 360)",
                             _opening)
    range_m: float = setting(80.0, "maximum range", positive())
    min_range_m: float = setting(1.0, "minimum range", positive(allow_zero=True))
    position_std_m: float = setting(0.5, "position sensor: noise per axis", positive())
    range_std_m: float = setting(0.5, "radar: range noise", positive())
    azimuth_std_rad: float = setting(0.01, "radar: azimuth noise", positive())
    range_rate_std_mps: float = setting(0.2, "radar: range-rate noise", positive())
    max_clutter_range_rate_mps: float = setting(40.0, "radar: clutter range rates uniform in +-this", positive())

    def validate(self) -> None:
        if self.min_range_m >= self.range_m:
            raise ValueError(f"min_range_m: must be below range_m = {self.range_m}, got {self.min_range_m}")

    @property
    def field_of_view(self) -> FieldOfView:
        return FieldOfView(self.range_m, self.fov_deg, self.min_range_m)

    @property
    def dim(self) -> int:
        return 2 if self.sensor == "position" else 3

    @property
    def clutter_density(self) -> float:
        """λ: false detections per unit measurement volume (1/m² for positions, 1/(m rad m/s) for
        radar) — what a tracker should assume (module docstring)."""
        fov = self.field_of_view
        if self.sensor == "position":
            return self.clutter_per_scan / fov.area
        volume = (fov.range_m - fov.min_range_m) * fov.angle_rad * 2 * self.max_clutter_range_rate_mps
        return self.clutter_per_scan / volume


@dataclass(frozen=True)
class FieldOfView:
    """A sector in the ego frame: ranges in [min_range_m, range_m], bearings within ±fov_deg/2 of
    the ego's x axis."""

    range_m: float
    fov_deg: float
    min_range_m: float = 0.0

    @property
    def angle_rad(self) -> float:
        return float(np.radians(self.fov_deg))

    @property
    def area(self) -> float:
        """Its area (m²)."""
        return 0.5 * self.angle_rad * (self.range_m**2 - self.min_range_m**2)

    def contains(self, positions) -> np.ndarray:
        """(N,) bool: which positions (N, 2) (ego frame; NaN counts as outside) lie inside."""
        p = np.asarray(positions, dtype=float)
        r = np.hypot(p[:, 0], p[:, 1])
        inside = (r <= self.range_m) & (r >= self.min_range_m)
        if self.fov_deg < 360.0:
            inside &= np.abs(np.arctan2(p[:, 1], p[:, 0])) <= 0.5 * self.angle_rad
        return inside & np.isfinite(r)

    def sample(self, n: int, rng: np.random.Generator, *, uniform_in: str = "area") -> np.ndarray:
        """*n* positions (n, 2) uniform over the sector's area (``"area"``) or uniform in range and
        bearing (``"polar"``)."""
        u = rng.uniform(size=n)
        if uniform_in == "area":
            r = np.sqrt(self.min_range_m**2 + u * (self.range_m**2 - self.min_range_m**2))
        else:
            r = self.min_range_m + u * (self.range_m - self.min_range_m)
        phi = (rng.uniform(size=n) - 0.5) * self.angle_rad
        return np.column_stack([r * np.cos(phi), r * np.sin(phi)])


@dataclass(frozen=True, eq=False)
class Detections(ArrayRecord):
    """One scan's detections: ``z`` (D, m) and ``origin`` (D,), the index of the true target a
    detection came from (into the scan's truth), -1 for clutter."""

    z: np.ndarray
    origin: np.ndarray


def radar_measurement(positions: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """Noise-free radar (ρ, φ, ρ̇) (N, 3) of relative positions (N, 2) and target-minus-ego
    velocities over ground in ego axes (N, 2)."""
    rho = np.hypot(positions[:, 0], positions[:, 1])
    rate = np.sum(positions * velocities, axis=1) / np.maximum(rho, 1e-12)
    return np.column_stack([rho, np.arctan2(positions[:, 1], positions[:, 0]), rate])


def simulate_scan(positions, settings: DetectionSettings, rng: np.random.Generator, velocities=None) -> Detections:
    """One scan of detections from the true targets at *positions* (N, 2) (ego frame; NaN rows
    are absent targets) and, for radar, their *velocities* (N, 2) (module docstring)."""
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    fov = settings.field_of_view
    seen = fov.contains(p)
    detected = np.flatnonzero(seen & (rng.uniform(size=p.shape[0]) < settings.pd))
    n_clutter = int(rng.poisson(settings.clutter_per_scan))
    if settings.sensor == "position":
        z_true = p[detected] + rng.standard_normal((detected.size, 2)) * settings.position_std_m
        clutter = fov.sample(n_clutter, rng)
    else:
        if velocities is None:
            raise InputError("velocities: the radar's range rate needs the targets' velocities")
        v = np.asarray(velocities, dtype=float).reshape(-1, 2)
        if v.shape != p.shape:
            raise InputError(f"velocities: expected shape {p.shape}, got {v.shape}")
        sig = np.array([settings.range_std_m, settings.azimuth_std_rad, settings.range_rate_std_mps])
        z_true = radar_measurement(p[detected], v[detected]) + rng.standard_normal((detected.size, 3)) * sig
        z_true[:, 1] = wrap_angle(z_true[:, 1])
        if np.any(~np.isfinite(z_true[:, 2])):
            raise InputError("velocities: a detected target has no finite velocity")
        cp = fov.sample(n_clutter, rng, uniform_in="polar")
        rate = rng.uniform(-1, 1, size=n_clutter) * settings.max_clutter_range_rate_mps
        clutter = np.column_stack([np.hypot(cp[:, 0], cp[:, 1]), np.arctan2(cp[:, 1], cp[:, 0]), rate])
    z = np.concatenate([z_true, clutter])
    origin = np.concatenate([detected, np.full(n_clutter, -1)])
    order = rng.permutation(z.shape[0])
    return Detections(z[order], origin[order])


__all__ = ["SENSOR_KINDS", "DetectionSettings", "Detections", "FieldOfView", "radar_measurement", "simulate_scan"]
