"""comma2k19 segments: CAN, IMU and GNSS logs, a fused global camera pose, and the car's radar object list.

A segment folder holds ``processed_log/<group>/<signal>/{t,value}`` and ``global_pose/frame_*``,
every file a NumPy ``.npy`` array without extension (read with ``allow_pickle=False``).
See docs/recordings.md for the mapping.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import (
    EgoMotion,
    Recording,
    Track,
    check_magnitude,
    check_unit_quaternions,
    dedupe_times,
    fail,
    local_poly_derivatives,
    rotation_from_quaternion,
)

#: signals the recording cannot do without (the ego's speed and yaw rate, the targets)
REQUIRED_SIGNALS = ("CAN/speed", "IMU/gyro", "CAN/radar")
POSE_FILES = ("frame_times", "frame_positions", "frame_orientations", "frame_velocities")
#: folders under processed_log that are not (t, value) pairs
SKIPPED_SIGNALS = ("CAN/raw_can",)
#: a radar slot silent for longer than this starts a new target even without the new_track flag
RADAR_MAX_GAP_S = 1.0
#: Toyota radar: a forward distance of 255 m (or more) means "no object" in the slot
RADAR_INVALID_DISTANCE = 255.0
#: half-width of the local quadratic fit that differentiates the CAN speed into accel_lon
DERIVATIVE_HALF_WINDOW_S = 0.25
#: the largest |speed| (m/s) of the car and its pose velocities; beyond it a value is corrupt
MAX_SPEED_MPS = 1e3
#: the ego's signals: (column read, what it is, largest magnitude); the value array needs more
#: columns than the one read
EGO_SIGNALS = {"CAN/speed": (0, "speed", MAX_SPEED_MPS), "IMU/gyro": (2, "yaw rate (gyro z)", 1e2)}

#: distance of an ECEF position from the Earth's centre that counts as on (or near) the surface, m
ECEF_RADIUS_RANGE_M = (6.2e6, 6.5e6)

_WGS84_A = 6378137.0
_WGS84_E2 = 6.69437999014e-3


def detect(path: Path) -> bool:
    """A folder holding ``processed_log/`` and ``global_pose/``."""
    return path.is_dir() and (path / "processed_log").is_dir() and (path / "global_pose").is_dir()


def _npy(path: Path) -> np.ndarray:
    """A numeric NumPy array from *path* (a .npy file, with or without extension)."""
    if not path.is_file():
        raise fail(path, "file not found")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise fail(path, f"not a readable .npy array ({type(exc).__name__}: {exc})") from exc
    if not isinstance(arr, np.ndarray):
        raise fail(path, f"holds a {type(arr).__name__}, expected one .npy array")
    if arr.dtype.kind not in "iufb":
        raise fail(path, f"holds {arr.dtype} values, expected numbers")
    return arr


def _signal(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(t, value)`` of one signal folder, checked: 1-D finite times, one value row per time."""
    t = _npy(folder / "t")
    value = _npy(folder / "value")
    if t.ndim != 1:
        raise fail(folder / "t", f"has shape {t.shape}, expected (N,)")
    if t.size == 0:
        raise fail(folder / "t", "is empty")
    if value.ndim < 1 or value.shape[0] != t.size:
        raise fail(folder / "value", f"has shape {value.shape}; expected {t.size} rows, one per stamp in t")
    if not np.all(np.isfinite(t)):
        raise fail(folder / "t", f"has {int(np.sum(~np.isfinite(t)))} non-finite stamp(s)")
    return t.astype(np.float64), value


def _signals(root: Path) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[str]]:
    log = root / "processed_log"
    streams: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    skipped: list[str] = []
    for folder in sorted(p for p in log.glob("*/*") if p.is_dir()):
        name = f"{folder.parent.name}/{folder.name}"
        if name in SKIPPED_SIGNALS:
            skipped.append(name)
            continue
        if not (folder / "t").exists() and not (folder / "value").exists():
            skipped.append(name)  # not a (t, value) signal
            continue
        streams[name] = _signal(folder)
    for name in REQUIRED_SIGNALS:
        if name not in streams:
            raise fail(log / name, "required signal folder (with t and value) not found")
    return streams, skipped


def _ego_column(root: Path, name: str, value: np.ndarray) -> np.ndarray:
    """The ego signal *name*'s column (see EGO_SIGNALS) as float64, checked: the column exists and
    holds at least two finite samples."""
    column, what, limit = EGO_SIGNALS[name]
    path = root / "processed_log" / name / "value"
    if value.ndim > 2 or value.reshape(value.shape[0], -1).shape[1] <= column:
        raise fail(path, f"has shape {value.shape}; the ego's {what} is column {column}, so it needs at least "
                         f"{column + 1} column(s)")
    v = value.reshape(value.shape[0], -1)[:, column].astype(np.float64)
    check_magnitude(path, f"column {column} ({what})", v[np.isfinite(v)], limit)
    finite = int(np.sum(np.isfinite(v)))
    if finite < 2:
        raise fail(path, f"column {column} ({what}) has {finite} finite sample(s) of {v.size}; the ego needs at "
                         "least 2")
    return v


def _ecef_to_geodetic(p: np.ndarray) -> tuple[float, float, float]:
    x, y, z = p
    lon = np.arctan2(y, x)
    r = np.hypot(x, y)
    lat = np.arctan2(z, r * (1 - _WGS84_E2))
    h = 0.0
    for _ in range(8):
        n = _WGS84_A / np.sqrt(1 - _WGS84_E2 * np.sin(lat) ** 2)
        h = r / np.cos(lat) - n
        lat = np.arctan2(z, r * (1 - _WGS84_E2 * n / (n + h)))
    return float(lat), float(lon), float(h)


def _enu_rotation(lat: float, lon: float) -> np.ndarray:
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def _pose(root: Path) -> dict[str, np.ndarray]:
    folder = root / "global_pose"
    arrays = {name: _npy(folder / name) for name in POSE_FILES}
    t = arrays["frame_times"]
    if t.ndim != 1 or t.size < 3:
        raise fail(folder / "frame_times", f"has shape {t.shape}, expected (N,) with N >= 3")
    for name, width in (("frame_positions", 3), ("frame_orientations", 4), ("frame_velocities", 3)):
        a = arrays[name]
        if a.shape != (t.size, width):
            raise fail(folder / name, f"has shape {a.shape}, expected ({t.size}, {width}) to match frame_times")
    for name, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise fail(folder / name, f"has {int(np.sum(~np.isfinite(a)))} non-finite value(s)")
    check_unit_quaternions(folder / "frame_orientations", arrays["frame_orientations"])
    check_magnitude(folder / "frame_velocities", "velocity", arrays["frame_velocities"], MAX_SPEED_MPS)
    with np.errstate(over="ignore"):  # a corrupt 1e300 is refused below, as inf
        radius = np.linalg.norm(arrays["frame_positions"], axis=1)
    lo, hi = ECEF_RADIUS_RANGE_M
    if np.any((radius < lo) | (radius > hi)):
        raise fail(folder / "frame_positions", f"a position is {radius[(radius < lo) | (radius > hi)][0]:.4g} m from "
                                              f"the Earth's centre; ECEF positions near the surface lie within "
                                              f"{lo:.3g}..{hi:.3g} m")
    return {k: v.astype(np.float64) for k, v in arrays.items()}


def _radar(t: np.ndarray, value: np.ndarray, path: Path, max_gap: float) -> tuple[dict[str, Track], dict[str, int]]:
    if value.ndim != 2 or value.shape[1] < 7:
        raise fail(path / "value", f"has shape {value.shape}, expected (N, 7) radar rows "
                                   "[forward, left, rel_speed, nan, nan, address, new_track]")
    value = value.astype(np.float64)
    fwd, left, rel, addr, new = value[:, 0], value[:, 1], value[:, 2], value[:, 5], value[:, 6]
    if not np.all(np.isfinite(addr)):
        raise fail(path / "value", "a radar row has a non-finite address (column 5)")
    valid = np.isfinite(fwd) & np.isfinite(left) & (fwd < RADAR_INVALID_DISTANCE)
    counts = {"invalid_rows": int(np.sum(~valid)), "duplicate_slot_stamps": 0}
    tracks: list[Track] = []
    for a in np.unique(addr[valid]):
        rows = np.flatnonzero(valid & (addr == a))
        keep = rows[dedupe_times(t[rows])]  # equal stamps in one slot: the first row in file order wins
        counts["duplicate_slot_stamps"] += int(rows.size - keep.size)
        ts = t[keep]
        starts = np.r_[True, (new[keep][1:] != 0) | (np.diff(ts) > max_gap)]
        seg = np.cumsum(starts) - 1
        for k in range(int(seg[-1]) + 1):
            idx = keep[seg == k]
            n = idx.size
            tracks.append(Track(
                id=f"{int(a)}:{k}", category="radar_object", frame="ego", t=t[idx], x=fwd[idx], y=left[idx],
                yaw=np.full(n, np.nan), vx=np.full(n, np.nan), vy=np.full(n, np.nan),
                extra={"rel_speed": rel[idx], "address": np.full(n, int(a)), "new_track": new[idx] != 0}))
    if not tracks:
        raise fail(path / "value", "no valid radar rows (every row is empty or flagged invalid)")
    tracks.sort(key=lambda tr: (tr.t[0], tr.id))
    return {tr.id: tr for tr in tracks}, counts


def load_comma2k19(path: str | Path, *, radar_max_gap: float = RADAR_MAX_GAP_S) -> Recording:
    """Load a comma2k19 segment folder (``processed_log/`` + ``global_pose/``).

    The ego is the fused camera pose in a local east-north-up plane at the segment's first
    position, with the CAN speed, the gyro yaw rate and the derived accelerations interpolated
    at the pose times; targets are the radar objects in the ego frame (x forward, y left); every
    processed signal is kept in ``streams``. A radar slot starts a new target on its new_track
    flag or after a silence longer than *radar_max_gap* seconds."""
    path = Path(path)
    if not path.is_dir():
        raise fail(path, "not a folder (expected a comma2k19 segment folder)")
    for sub in ("processed_log", "global_pose"):
        if not (path / sub).is_dir():
            raise fail(path / sub, "folder not found (expected a comma2k19 segment)")
    raw, skipped = _signals(path)
    pose = _pose(path)
    t0 = float(min(pose["frame_times"].min(), *(t.min() for t, _ in raw.values())))
    streams = {name: (t - t0, v) for name, (t, v) in raw.items()}
    pose_t = pose["frame_times"] - t0
    for name in ("frame_positions", "frame_orientations", "frame_velocities"):
        streams[f"global_pose/{name}"] = (pose_t, pose[name])

    keep = dedupe_times(pose_t)
    if keep.size < 3:
        raise fail(path / "global_pose" / "frame_times", f"has {keep.size} distinct stamp(s); the ego needs at least 3")
    t = pose_t[keep]
    lat, lon, h = _ecef_to_geodetic(pose["frame_positions"][keep[0]])
    r_enu = _enu_rotation(lat, lon)
    enu = (pose["frame_positions"][keep] - pose["frame_positions"][keep[0]]) @ r_enu.T
    vel = pose["frame_velocities"][keep] @ r_enu.T
    forward = rotation_from_quaternion(pose["frame_orientations"][keep])[:, :, 0] @ r_enu.T  # camera x axis
    yaw = np.arctan2(forward[:, 1], forward[:, 0])

    ego_values = {name: _ego_column(path, name, streams[name][1]) for name in EGO_SIGNALS}

    def at_pose(name: str, sign: float = 1.0) -> np.ndarray:
        ts, v = streams[name][0], ego_values[name] * sign
        k = dedupe_times(ts)  # equal stamps: the first sample wins
        ok = np.isfinite(v[k])
        return np.interp(t, ts[k][ok], v[k][ok], left=np.nan, right=np.nan)

    speed = at_pose("CAN/speed")
    yaw_rate = at_pose("IMU/gyro", sign=-1.0)  # gyro z is about the down axis
    ts = streams["CAN/speed"][0]
    k = dedupe_times(ts)
    dv, _ = local_poly_derivatives(ts[k], ego_values["CAN/speed"][k], DERIVATIVE_HALF_WINDOW_S)
    accel_lon = np.interp(t, ts[k], dv, left=np.nan, right=np.nan)
    interp = "linearly interpolated at the pose times (NaN outside the stream's span)"
    prov = {
        "x": "recorded: global_pose/frame_positions, east of the first position (local ENU plane)",
        "y": "recorded: global_pose/frame_positions, north of the first position (local ENU plane)",
        "yaw": "recorded: heading of the camera's forward axis (global_pose/frame_orientations) in the ENU plane",
        "vx": "recorded: global_pose/frame_velocities, east", "vy": "recorded: global_pose/frame_velocities, north",
        "speed": f"recorded: CAN/speed, {interp}",
        "yaw_rate": f"recorded: -IMU/gyro[:, 2] (device down axis; device not calibrated to the car body), {interp}",
        "accel_lon": f"derived: local quadratic fit over ±{DERIVATIVE_HALF_WINDOW_S} s of CAN/speed, {interp}",
        "accel_lat": "derived: speed * yaw_rate",
    }
    ego = EgoMotion(t=t, x=enu[:, 0], y=enu[:, 1], yaw=yaw, speed=speed, yaw_rate=yaw_rate, accel_lon=accel_lon,
                    accel_lat=speed * yaw_rate, vx=vel[:, 0], vy=vel[:, 1], provenance=prov)

    radar_t, radar_v = streams["CAN/radar"]
    targets, counts = _radar(radar_t, radar_v, path / "processed_log" / "CAN" / "radar", radar_max_gap)
    meta = {
        "t_origin": "earliest stamp of the segment's signals and poses, in seconds since device boot",
        "t_origin_boot_s": t0,
        "route": path.parent.name, "segment": path.name,
        "enu_origin": {"lat_deg": float(np.degrees(lat)), "lon_deg": float(np.degrees(lon)), "h_m": h},
        "dropped": {"global_pose/frame_times: duplicate stamps": int(pose_t.size - keep.size),
                    f"CAN/radar: rows with no object (forward distance >= {RADAR_INVALID_DISTANCE:g} or NaN)":
                        counts["invalid_rows"],
                    "CAN/radar: duplicate (address, t) rows": counts["duplicate_slot_stamps"]},
        "skipped_streams": skipped,
        "radar_max_gap_s": radar_max_gap,
        "notes": ["radar positions are from the radar (front of the car), the ego pose is the camera's; "
                  "the offset between them is not in the data and is not applied"],
    }
    return Recording(format="comma2k19", path=path, name=f"{path.parent.name}/{path.name}", target_frame="ego",
                     targets=targets, ego=ego, streams=streams, metadata=meta)
