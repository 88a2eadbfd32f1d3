"""The common recording type every loader returns, and the numeric helpers they share.

Conventions (the project's, see ``egotrack.geometry``):

* times are float64 seconds from the recording's own origin (``Recording.metadata["t_origin"]``
  says what that origin is in the source's clock), strictly increasing within every array;
* the **global** frame is a flat, local, right-handed x/y plane over ground (a city frame, a local
  east-north plane, a scenario's map plane); headings are counter-clockwise from its x axis;
* the **ego** frame has x forward and y left of the ego, at the ego's reference point; a
  position p over ground is ``r(yaw) (p - p_ego)`` in it, with ``r(θ) = [[cos θ, sin θ], [-sin θ, cos θ]]``;
* a target's velocity in the ego frame is the *relative kinematics* velocity of
  ``egotrack.sensors``: target-minus-ego velocity over ground, expressed in ego axes (no
  ``-ω × p`` term).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from ..errors import EgotrackError
from ..geometry import ego_to_global, global_to_ego, wrap_angle

Frame = Literal["ego", "global"]
FRAMES_OF_TARGETS: tuple[str, ...] = ("ego", "global")


#: Target categories that count as vehicles (AV2 labels, CommonRoad obstacle types, comma2k19 radar).
VEHICLE_CATEGORIES = frozenset({
    "REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "SCHOOL_BUS", "ARTICULATED_BUS", "BOX_TRUCK", "TRUCK", "TRUCK_CAB",
    "MOTORCYCLE", "car", "truck", "bus", "motorcycle", "priorityVehicle", "radar_object",
})


class RecordingError(EgotrackError, ValueError):
    """A recording cannot be read: a file is missing, truncated, malformed or inconsistent.

    The message names the offending file (or folder) and what was wrong with it. A loader that
    raises returns nothing: there are no partial recordings."""


def fail(path: Path | str, problem: str) -> RecordingError:
    """The error for *problem* in the file or folder *path*."""
    return RecordingError(f"{path}: {problem}")


#: How far a recorded orientation quaternion's norm may be from 1 (recordings store unit
#: quaternions to ~1e-8; a norm far from 1 is a corrupt value, not a rotation).
QUATERNION_NORM_TOLERANCE = 1e-2


def check_unit_quaternions(path: Path | str, q: np.ndarray, what: str = "quaternion") -> None:
    """Refuse rows of the ``(N, 4)`` array *q* (w, x, y, z) that are not unit quaternions."""
    with np.errstate(over="ignore", invalid="ignore"):
        norm = np.sqrt(np.sum(np.square(np.asarray(q, dtype=float)), axis=-1))
    bad = ~(np.abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE)
    if np.any(bad):
        raise fail(path, f"{int(bad.sum())} {what}(s) are not unit quaternions (e.g. norm {norm[bad][0]:.6g}; "
                         f"expected 1 within {QUATERNION_NORM_TOLERANCE:g})")


def check_magnitude(path: Path | str, what: str, values: np.ndarray, limit: float) -> None:
    """Refuse *values* whose magnitude exceeds *limit* (beyond anything a recording holds)."""
    values = np.asarray(values, dtype=float)
    bad = np.abs(values) > limit
    if np.any(bad):
        raise fail(path, f"{what}: {int(bad.sum())} value(s) out of range (e.g. {values[bad][0]:.6g}; "
                         f"|{what}| <= {limit:g} expected)")


# --------------------------------------------------------------------------------------------
# numeric helpers
# --------------------------------------------------------------------------------------------

def yaw_from_quaternion(qw, qx, qy, qz) -> np.ndarray:
    """Yaw (rotation about z, counter-clockwise) of Hamilton quaternions (w, x, y, z), as the
    z-y-x Euler angle: ``atan2(2 (w z + x y), 1 - 2 (y² + z²))``. Inputs need not be normalised."""
    qw, qx, qy, qz = (np.asarray(q, dtype=float) for q in (qw, qx, qy, qz))
    n = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotation matrices of ``(N, 4)`` Hamilton quaternions (w, x, y, z)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def dedupe_times(t: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Indices that sort *t* and drop duplicate stamps, deterministically.

    The sort is stable, so among samples with equal stamps the first in file order is kept. With
    ``tol > 0`` a sample is also dropped when its stamp is within *tol* seconds of the previously
    *kept* one (near-duplicates, as in AV2's pose files). Returns the kept indices into *t*, in
    increasing time."""
    t = np.asarray(t, dtype=float)
    order = np.argsort(t, kind="stable")
    ts = t[order]
    if ts.size == 0:
        return order
    if tol <= 0:
        keep = np.r_[True, np.diff(ts) > 0]
        return order[keep]
    keep = np.zeros(ts.size, dtype=bool)
    last = -np.inf
    for i, v in enumerate(ts):  # a chain of near-duplicates collapses onto its first sample
        if v - last > tol:
            keep[i] = True
            last = v
    return order[keep]


def local_poly_derivatives(t: np.ndarray, y: np.ndarray, half_window: float) -> tuple[np.ndarray, np.ndarray]:
    """First and second time derivatives of samples ``y(t)`` by local quadratic least squares.

    At every sample a parabola in ``τ = t_j - t_i`` is fitted to the samples within
    ``|τ| <= half_window`` (at least the 3 nearest ones), which handles irregular stamps and
    one-sided windows at the ends; its coefficients give ``y'`` and ``y''`` at ``t_i``. With fewer
    than 3 samples, or where a window is degenerate (its stamps equal to rounding), the
    derivatives are NaN."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    n = t.size
    if n < 3:
        return np.full(n, np.nan), np.full(n, np.nan)
    h = float(half_window)
    lo = np.searchsorted(t, t - h * (1 + 1e-9), "left")
    hi = np.searchsorted(t, t + h * (1 + 1e-9), "right")
    short = hi - lo < 3
    if np.any(short):
        start = np.clip(np.arange(n) - 1, 0, n - 3)
        lo = np.where(short, start, lo)
        hi = np.where(short, start + 3, hi)
    width = int(np.max(hi - lo))
    idx = lo[:, None] + np.arange(width)
    mask = idx < hi[:, None]
    idx = np.minimum(idx, n - 1)
    scale = np.maximum(np.max(np.abs(t[idx] - t[:, None]) * mask, axis=1), 1e-12)
    tau = np.where(mask, (t[idx] - t[:, None]) / scale[:, None], 0.0)
    yy = np.where(mask, y[idx], 0.0)
    basis = np.stack([np.ones_like(tau), tau, tau * tau], -1) * mask[..., None]
    normal = np.einsum("nka,nkb->nab", basis, basis)
    rhs = np.einsum("nka,nk->na", basis, yy)
    try:
        coef = np.linalg.solve(normal, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:  # a degenerate window (stamps equal to rounding): NaN there only
        coef = np.full((n, 3), np.nan)
        for i in range(n):
            with contextlib.suppress(np.linalg.LinAlgError):
                coef[i] = np.linalg.solve(normal[i], rhs[i])
    return coef[:, 1] / scale, 2 * coef[:, 2] / scale**2


def _nan(n: int) -> np.ndarray:
    return np.full(n, np.nan)


def _interp(t_new: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Linear interpolation, NaN outside ``[t[0], t[-1]]`` (no extrapolation)."""
    if t.size == 0:
        return _nan(np.size(t_new))
    if t.size == 1:
        return np.where(np.asarray(t_new) == t[0], v[0], np.nan)
    return np.interp(t_new, t, v, left=np.nan, right=np.nan)


# --------------------------------------------------------------------------------------------
# the types
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Track:
    """One target's samples, in the frame named by ``frame``.

    ``t`` is strictly increasing; a track that vanishes and reappears simply has a gap in ``t``
    (nothing is interpolated). ``yaw`` is the target's heading in ``frame``; ``vx, vy`` its
    velocity over ground (``frame="global"``) or target-minus-ego velocity over ground in ego axes
    (``frame="ego"``). Quantities a format does not give are NaN. Sizes are per-track scalars
    (the median over the samples), NaN where unknown. ``extra`` holds further per-sample arrays
    (e.g. ``z``, ``num_interior_pts``, radar ``rel_speed``)."""

    id: str
    category: str
    frame: Frame
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: float = float("nan")
    width: float = float("nan")
    height: float = float("nan")
    extra: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        n = np.size(self.t)
        for name in ("t", "x", "y", "yaw", "vx", "vy", *(f"extra[{k!r}]" for k in self.extra)):
            value = self.extra[name[7:-2]] if name.startswith("extra[") else getattr(self, name)
            if np.ndim(value) < 1 or np.shape(value)[0] != n:
                raise RecordingError(f"track {self.id!r}: {name} has shape {np.shape(value)}, expected ({n}, ...)")
        if n == 0:
            raise RecordingError(f"track {self.id!r} has no samples")
        if n > 1 and not np.all(np.diff(self.t) > 0):
            raise RecordingError(f"track {self.id!r}: timestamps are not strictly increasing")
        if self.frame not in FRAMES_OF_TARGETS:
            raise RecordingError(f"track {self.id!r}: frame {self.frame!r} is not one of {FRAMES_OF_TARGETS}")

    def __len__(self) -> int:
        return int(np.size(self.t))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def select(self, keep: np.ndarray) -> Track:
        """The track restricted to the samples where the boolean/index array *keep* selects."""
        return replace(self, t=self.t[keep], x=self.x[keep], y=self.y[keep], yaw=self.yaw[keep],
                       vx=self.vx[keep], vy=self.vy[keep], extra={k: v[keep] for k, v in self.extra.items()})


@dataclass(frozen=True, eq=False)
class EgoMotion:
    """The ego's motion over ground, in the global frame.

    ``t, x, y, yaw`` are the pose samples; ``speed`` is the speed over ground (>= 0 where
    derived from positions, as signed by the source where recorded); ``yaw_rate`` is
    counter-clockwise positive; ``accel_lon`` / ``accel_lat`` are the acceleration along /
    across the heading; ``vx, vy`` the velocity over ground in global axes. NaN where not
    available. ``provenance`` says for each field whether it was recorded or derived, and how."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray
    accel_lon: np.ndarray
    accel_lat: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    provenance: Mapping[str, str] = field(default_factory=dict)

    FIELDS = ("x", "y", "yaw", "speed", "yaw_rate", "accel_lon", "accel_lat", "vx", "vy")

    def __post_init__(self):
        n = np.size(self.t)
        if n < 2:
            raise RecordingError(f"ego motion needs at least 2 samples, got {n}")
        for name in ("t", *self.FIELDS):
            if np.shape(getattr(self, name)) != (n,):
                raise RecordingError(f"ego {name} has shape {np.shape(getattr(self, name))}, expected ({n},)")
        if not np.all(np.diff(self.t) > 0):
            raise RecordingError("ego timestamps are not strictly increasing")

    def __len__(self) -> int:
        return int(np.size(self.t))

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def at(self, t) -> dict[str, np.ndarray]:
        """Every field linearly interpolated at the times *t* (yaw unwrapped first, then wrapped
        back); NaN outside the ego's time span — there is no extrapolation."""
        t = np.asarray(t, dtype=float)
        out = {name: _interp(t, self.t, getattr(self, name)) for name in self.FIELDS if name != "yaw"}
        out["yaw"] = wrap_angle(_interp(t, self.t, np.unwrap(self.yaw)))
        return out

    def pose_at(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, y, yaw)`` interpolated at *t* (NaN outside the ego's time span)."""
        s = self.at(t)
        return s["x"], s["y"], s["yaw"]

    @classmethod
    def from_track(cls, track: Track, *, speed: np.ndarray | None = None, accel_lon: np.ndarray | None = None,
                   yaw_rate: np.ndarray | None = None) -> EgoMotion:
        """An ego made of a global-frame *track* (any vehicle can play the ego).

        Pose is the track's; the velocity is the track's ``vx, vy`` where finite, else derived
        by central differences of the positions; the speed is *speed* when given (and finite), else
        ``hypot(vx, vy)``; the yaw rate is the central difference (``numpy.gradient``) of the
        unwrapped heading unless *yaw_rate* is given; ``accel_lon`` is *accel_lon* when given,
        else the central difference of the speed; ``accel_lat = speed * yaw_rate``."""
        if track.frame != "global":
            raise RecordingError(f"track {track.id!r} is in the {track.frame} frame; an ego needs a global track")
        if len(track) < 2:
            raise RecordingError(f"track {track.id!r} has {len(track)} sample(s); an ego needs at least 2")
        if not np.all(np.isfinite(track.yaw)):
            raise RecordingError(f"track {track.id!r} has no heading for every sample; it cannot be the ego")
        t = track.t
        prov = {"x": f"recorded: track {track.id} x", "y": f"recorded: track {track.id} y",
                "yaw": f"recorded: track {track.id} heading"}
        if np.all(np.isfinite(track.vx)) and np.all(np.isfinite(track.vy)):
            vx, vy = track.vx, track.vy
            prov["vx"] = prov["vy"] = f"from track {track.id}'s vx, vy"
        else:
            vx, vy = np.gradient(track.x, t), np.gradient(track.y, t)
            prov["vx"] = prov["vy"] = "derived: numpy.gradient of x, y (central differences)"
        if speed is None or not np.all(np.isfinite(speed)):
            speed = np.hypot(vx, vy)
            prov["speed"] = "derived: hypot(vx, vy)"
        else:
            prov["speed"] = f"recorded: track {track.id}'s speed"
        if yaw_rate is None or not np.all(np.isfinite(yaw_rate)):
            yaw_rate = np.gradient(np.unwrap(track.yaw), t)
            prov["yaw_rate"] = "derived: numpy.gradient of the unwrapped heading (central differences)"
        else:
            yaw_rate = np.asarray(yaw_rate, dtype=float)
            prov["yaw_rate"] = f"recorded: track {track.id}'s yaw rate"
        if accel_lon is None or not np.all(np.isfinite(accel_lon)):
            accel_lon = np.gradient(speed, t)
            prov["accel_lon"] = "derived: numpy.gradient of the speed (central differences)"
        else:
            prov["accel_lon"] = f"recorded: track {track.id}'s acceleration"
        prov["accel_lat"] = "derived: speed * yaw_rate"
        return cls(t=t, x=track.x, y=track.y, yaw=track.yaw, speed=np.asarray(speed, dtype=float),
                   yaw_rate=yaw_rate, accel_lon=np.asarray(accel_lon, dtype=float), accel_lat=speed * yaw_rate,
                   vx=vx, vy=vy, provenance=prov)


def _union_times(tracks: Iterable[Track]) -> np.ndarray:
    arrays = [tr.t for tr in tracks]
    return np.unique(np.concatenate(arrays)) if arrays else np.zeros(0)


@dataclass(frozen=True, eq=False)
class Recording:
    """One recording in the common form, whatever file format it came from.

    ``format`` names the loader (a key of ``egotrack.recordings.FORMATS``), ``path`` the folder
    or file read, ``name`` a short id. ``t`` is the recording's frame times: the sorted union of
    the targets' stamps (the ego's when there are no targets). ``ego`` is the ego's motion
    over ground, or None where the source has no ego (CommonRoad: pick one with
    :meth:`with_ego`). ``targets`` maps track id -> :class:`Track`, all in ``target_frame``
    ("ego" or "global"). ``streams`` holds raw sensor streams as ``name -> (t, values)``,
    times on the recording's clock, values as recorded. ``metadata`` holds the time origin,
    counts of what cleaning dropped, and format-specific facts."""

    format: str
    path: Path
    name: str
    target_frame: Frame
    targets: Mapping[str, Track]
    ego: EgoMotion | None = None
    streams: Mapping[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    metadata: Mapping[str, object] = field(default_factory=dict)
    t: np.ndarray = field(default=None)  # filled from the targets (or the ego) when not given

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))
        if self.target_frame not in FRAMES_OF_TARGETS:
            raise RecordingError(f"{self.path}: target frame {self.target_frame!r} is not one of {FRAMES_OF_TARGETS}")
        for tid, tr in self.targets.items():
            if tr.id != tid:
                raise RecordingError(f"{self.path}: target key {tid!r} holds track {tr.id!r}")
            if tr.frame != self.target_frame:
                raise RecordingError(f"{self.path}: track {tid!r} is in the {tr.frame} frame, "
                                     f"the recording's targets are in the {self.target_frame} frame")
        if self.t is None:
            t = _union_times(self.targets.values())
            if t.size == 0 and self.ego is not None:
                t = self.ego.t
            object.__setattr__(self, "t", t)
        if self.t.size > 1 and not np.all(np.diff(self.t) > 0):
            raise RecordingError(f"{self.path}: recording timestamps are not strictly increasing")

    # -- access -------------------------------------------------------------------------------

    @property
    def target_ids(self) -> list[str]:
        return list(self.targets)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if self.t.size else 0.0

    def target_track(self, track_id: str) -> Track:
        """The track called *track_id* (a KeyError-like RecordingError listing a few ids if unknown)."""
        try:
            return self.targets[track_id]
        except KeyError:
            some = ", ".join(list(self.targets)[:5])
            raise RecordingError(f"{self.path}: no target {track_id!r} (of {len(self.targets)}; e.g. {some})") from None

    def targets_at(self, t: float, tol: float = 1e-6) -> dict[str, np.ndarray]:
        """The targets observed within *tol* seconds of time *t*: arrays ``id, x, y, yaw, vx, vy``
        (one entry per target, its sample nearest to *t*)."""
        ids, rows = [], []
        for tid, tr in self.targets.items():
            i = int(np.clip(np.searchsorted(tr.t, t), 0, len(tr) - 1))
            if i > 0 and abs(tr.t[i - 1] - t) < abs(tr.t[i] - t):
                i -= 1
            if abs(tr.t[i] - t) <= tol:
                ids.append(tid)
                rows.append((tr.x[i], tr.y[i], tr.yaw[i], tr.vx[i], tr.vy[i]))
        cols = np.array(rows, dtype=float).reshape(-1, 5)
        return {"id": np.array(ids, dtype=object), "x": cols[:, 0], "y": cols[:, 1], "yaw": cols[:, 2],
                "vx": cols[:, 3], "vy": cols[:, 4]}

    def summary(self) -> str:
        """A few lines: format, name, duration, ego samples and rate, targets and their frame."""
        lines = [f"{self.format} recording {self.name!r} ({self.path})",
                 f"  frames: {self.t.size} over {self.duration:.2f} s"]
        if self.ego is not None:
            rate = (len(self.ego) - 1) / self.ego.duration if self.ego.duration > 0 else float("nan")
            lines.append(f"  ego: {len(self.ego)} samples over {self.ego.duration:.2f} s ({rate:.1f} Hz), "
                         f"speed {np.nanmin(self.ego.speed):.2f}..{np.nanmax(self.ego.speed):.2f} m/s")
        else:
            lines.append("  ego: none (pick a target with with_ego)")
        lines.append(f"  targets: {len(self.targets)} in the {self.target_frame} frame")
        if self.streams:
            lines.append(f"  streams: {', '.join(self.streams)}")
        return "\n".join(lines)

    # -- frames -------------------------------------------------------------------------------

    def in_frame(self, frame: Frame) -> Recording:
        """The recording with its targets expressed in *frame* ("ego" or "global").

        Needs the ego. The ego's pose (and velocity, for target velocities) is linearly
        interpolated at each target stamp; samples outside the ego's time span cannot be
        converted and are dropped (counted in ``metadata["frame_conversion"]``), and a track
        left with no samples is dropped. Headings are rotated by the ego's yaw; velocities are
        ``r(yaw) (v - v_ego)`` into the ego frame and ``r(yaw)ᵀ v + v_ego`` out of it."""
        if frame not in FRAMES_OF_TARGETS:
            raise RecordingError(f"frame {frame!r} is not one of {FRAMES_OF_TARGETS}")
        if frame == self.target_frame:
            return self
        if self.ego is None:
            raise RecordingError(f"{self.path}: no ego to convert targets to the {frame} frame; "
                                 "pick one with with_ego(track_id)")
        out: dict[str, Track] = {}
        dropped_samples = 0
        dropped_tracks = []
        for tid, tr in self.targets.items():
            e = self.ego.at(tr.t)
            ok = np.isfinite(e["x"]) & np.isfinite(e["y"]) & np.isfinite(e["yaw"])
            dropped_samples += int(np.sum(~ok))
            if not np.any(ok):
                dropped_tracks.append(tid)
                continue
            tr = tr.select(ok)
            e = {k: v[ok] for k, v in e.items()}
            c, s = np.cos(e["yaw"]), np.sin(e["yaw"])
            if frame == "ego":
                x, y = global_to_ego(tr.x, tr.y, e["x"], e["y"], e["yaw"])
                dvx, dvy = tr.vx - e["vx"], tr.vy - e["vy"]
                vx, vy = c * dvx + s * dvy, -s * dvx + c * dvy
                yaw = wrap_angle(tr.yaw - e["yaw"])
            else:
                x, y = ego_to_global(tr.x, tr.y, e["x"], e["y"], e["yaw"])
                vx, vy = c * tr.vx - s * tr.vy + e["vx"], s * tr.vx + c * tr.vy + e["vy"]
                yaw = wrap_angle(tr.yaw + e["yaw"])
            out[tid] = replace(tr, frame=frame, x=x, y=y, yaw=yaw, vx=vx, vy=vy)
        meta = dict(self.metadata)
        meta["frame_conversion"] = {"to": frame, "dropped_samples_outside_ego_span": dropped_samples,
                                    "dropped_tracks": dropped_tracks}
        return replace(self, target_frame=frame, targets=out, metadata=meta, t=None)

    def with_ego(self, track_id: str) -> Recording:
        """The recording with the global-frame target *track_id* as the ego (removed from the
        targets); see :meth:`EgoMotion.from_track` for what is derived and how. The other
        targets stay in the global frame: follow with ``.in_frame("ego")``."""
        if self.target_frame != "global":
            raise RecordingError(f"{self.path}: targets are in the {self.target_frame} frame; "
                                 "with_ego needs global targets")
        tr = self.target_track(track_id)
        speed = tr.extra.get("speed")
        accel = tr.extra.get("acceleration")
        ego = EgoMotion.from_track(tr, speed=speed, accel_lon=accel, yaw_rate=tr.extra.get("yaw_rate"))
        rest = {k: v for k, v in self.targets.items() if k != track_id}
        meta = dict(self.metadata)
        meta["ego_track"] = track_id
        return replace(self, ego=ego, targets=rest, metadata=meta, t=None)
