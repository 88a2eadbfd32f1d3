"""Argoverse 2 sensor logs: lidar-labelled 3-D cuboid tracks in the ego frame, ego pose in the city frame.

A log folder holds ``annotations.feather`` (or ``annotations_with_ego.feather``) and
``city_SE3_egovehicle.feather``; both are Arrow IPC ("feather") tables read with pyarrow.
See docs/recordings.md for the column mapping.
"""

from __future__ import annotations

import itertools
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
    yaw_from_quaternion,
)

POSE_FILE = "city_SE3_egovehicle.feather"
ANNOTATION_FILES = ("annotations.feather", "annotations_with_ego.feather")
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m")
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
                      "qw", "qx", "qy", "qz", "tx_m", "ty_m")
STRING_COLUMNS = ("track_uuid", "category")
EGO_CATEGORY = "EGO_VEHICLE"
#: pose stamps closer than this to the previously kept one are duplicates (AV2 pose files hold
#: pairs a few microseconds apart with the same pose)
POSE_DUPLICATE_S = 1e-3
#: half-width of the local quadratic fit that differentiates the ego pose
DERIVATIVE_HALF_WINDOW_S = 0.25
#: the longest span of stamps a log may have (AV2 sensor logs last about 15 s); a stamp far outside
#: it (0, INT64_MAX, a wrapped counter) is a corrupt file, not a recording of a day or more
MAX_SPAN_S = 86400.0
#: the largest |position| (m) in a city or ego frame; beyond it a value is corrupt
MAX_POSITION_M = 1e7


def detect(path: Path) -> bool:
    """A folder holding ``city_SE3_egovehicle.feather`` and an annotations feather file."""
    return path.is_dir() and (path / POSE_FILE).is_file() and any((path / f).is_file() for f in ANNOTATION_FILES)


def _read_table(path: Path, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The *required* (and present *optional*) columns of a feather file as NumPy arrays, checked:
    readable, non-empty, no nulls, numbers where numbers are expected, finite floats."""
    try:
        import pyarrow as pa
        import pyarrow.feather as feather
    except ImportError as exc:  # pragma: no cover - pyarrow is a dependency of this loader
        raise fail(path, "reading AV2 .feather files needs pyarrow (pip install 'egotrack[data]')") from exc
    if not path.is_file():
        raise fail(path, "file not found")
    try:
        table = feather.read_table(str(path))
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise fail(path, f"cannot read the feather file ({type(exc).__name__}: {exc})") from exc
    names = table.column_names
    missing = [c for c in required if c not in names]
    if missing:
        raise fail(path, f"missing column(s) {', '.join(missing)}; the file has {', '.join(names)}")
    if table.num_rows == 0:
        raise fail(path, "the table has no rows")
    out: dict[str, np.ndarray] = {}
    for name in (*required, *(c for c in optional if c in names)):
        try:  # a corrupt file may read lazily: a column's buffers fail only here
            col = table.column(name)
            nulls = col.null_count
            arr = np.asarray(col.to_numpy()) if not nulls else None
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise fail(path, f"cannot read column {name!r} ({type(exc).__name__}: {exc})") from exc
        if nulls:
            raise fail(path, f"column {name!r} has {nulls} null value(s)")
        if name in STRING_COLUMNS:
            out[name] = arr.astype(str)
            continue
        if arr.dtype.kind not in "iuf":
            raise fail(path, f"column {name!r} holds {col.type}, expected numbers")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            bad = int(np.sum(~np.isfinite(arr)))
            raise fail(path, f"column {name!r} has {bad} non-finite value(s)")
        out[name] = arr
    stamps = out["timestamp_ns"]
    if stamps.dtype.kind not in "iu":
        raise fail(path, f"column 'timestamp_ns' holds {stamps.dtype}, expected integer nanoseconds")
    if stamps.dtype.kind == "u" and int(stamps.max()) > np.iinfo(np.int64).max:
        raise fail(path, f"column 'timestamp_ns' has stamp {int(stamps.max())} >= 2^63, beyond the int64 "
                         "nanoseconds of AV2 (a wrapped or corrupt stamp)")
    if int(stamps.min()) < 0:
        raise fail(path, f"column 'timestamp_ns' has a negative stamp {int(stamps.min())}; expected nanoseconds >= 0")
    out["timestamp_ns"] = stamps.astype(np.int64)
    _check_span(path, out["timestamp_ns"])
    check_unit_quaternions(path, np.column_stack([out[k] for k in ("qw", "qx", "qy", "qz")]),
                           "quaternion (columns qw, qx, qy, qz)")
    for name in ("tx_m", "ty_m", "tz_m"):
        if name in out:
            check_magnitude(path, f"column {name!r}", out[name], MAX_POSITION_M)
    return out


def _check_span(path: Path, stamps: np.ndarray) -> None:
    """Refuse stamps spanning more than :data:`MAX_SPAN_S` (naming the outermost ones)."""
    lo, hi = int(stamps.min()), int(stamps.max())
    if (hi - lo) * 1e-9 > MAX_SPAN_S:
        raise fail(path, f"column 'timestamp_ns' spans {(hi - lo) * 1e-9:.3g} s (from {lo} to {hi}); a log "
                         f"spans at most {MAX_SPAN_S:g} s, so a stamp is corrupt")


def _ego(pose: dict[str, np.ndarray], t: np.ndarray, path: Path) -> tuple[EgoMotion, int]:
    keep = dedupe_times(t, POSE_DUPLICATE_S)
    if keep.size < 3:
        raise fail(path, f"only {keep.size} distinct pose stamp(s); the ego needs at least 3")
    t = t[keep]
    x, y = pose["tx_m"][keep].astype(float), pose["ty_m"][keep].astype(float)
    q = [pose[k][keep].astype(float) for k in ("qw", "qx", "qy", "qz")]
    yaw = yaw_from_quaternion(*q)
    h = DERIVATIVE_HALF_WINDOW_S
    vx, ax = local_poly_derivatives(t, x, h)
    vy, ay = local_poly_derivatives(t, y, h)
    yaw_rate, _ = local_poly_derivatives(t, np.unwrap(yaw), h)
    c, s = np.cos(yaw), np.sin(yaw)
    how = f"derived: local quadratic least-squares fit over ±{h} s of the pose"
    prov = {"x": f"recorded: {POSE_FILE} tx_m", "y": f"recorded: {POSE_FILE} ty_m",
            "yaw": f"recorded: yaw of the {POSE_FILE} quaternion (roll and pitch dropped)",
            "vx": f"{how} x", "vy": f"{how} y", "speed": f"{how} x, y: hypot(vx, vy)",
            "yaw_rate": f"{how} unwrapped yaw",
            "accel_lon": f"{how} x, y: second derivative projected on the heading",
            "accel_lat": f"{how} x, y: second derivative projected across the heading (left +)"}
    ego = EgoMotion(t=t, x=x, y=y, yaw=yaw, speed=np.hypot(vx, vy), yaw_rate=yaw_rate,
                    accel_lon=c * ax + s * ay, accel_lat=-s * ax + c * ay, vx=vx, vy=vy, provenance=prov)
    return ego, int(len(pose["timestamp_ns"]) - keep.size)


def _tracks(ann: dict[str, np.ndarray], t: np.ndarray, path: Path) -> tuple[dict[str, Track], dict[str, int]]:
    is_ego = ann["category"] == EGO_CATEGORY
    counts = {"ego_rows": int(np.sum(is_ego)), "duplicate_track_stamps": 0}
    rows = np.flatnonzero(~is_ego)
    if rows.size == 0:
        raise fail(path, "no target rows (every row is empty or the ego's)")
    uuids = ann["track_uuid"][rows]
    _, inverse = np.unique(uuids, return_inverse=True)
    order = np.lexsort((t[rows], inverse))  # by track, then time; stable within equal stamps
    bounds = np.flatnonzero(np.r_[True, np.diff(inverse[order]) != 0, True])
    tracks: list[Track] = []
    for a, b in itertools.pairwise(bounds):
        idx = rows[order[a:b]]
        keep = idx[dedupe_times(t[idx])]  # equal stamps: the first row in file order wins
        counts["duplicate_track_stamps"] += int(idx.size - keep.size)
        tid = str(ann["track_uuid"][keep[0]])
        n = keep.size
        extra = {}
        if "tz_m" in ann:
            extra["z"] = ann["tz_m"][keep].astype(float)
        if "num_interior_pts" in ann:
            extra["num_interior_pts"] = ann["num_interior_pts"][keep]
        tracks.append(Track(
            id=tid, category=str(ann["category"][keep[0]]), frame="ego", t=t[keep],
            x=ann["tx_m"][keep].astype(float), y=ann["ty_m"][keep].astype(float),
            yaw=yaw_from_quaternion(*(ann[k][keep] for k in ("qw", "qx", "qy", "qz"))),
            vx=np.full(n, np.nan), vy=np.full(n, np.nan),
            length=float(np.median(ann["length_m"][keep])), width=float(np.median(ann["width_m"][keep])),
            height=float(np.median(ann["height_m"][keep])), extra=extra))
    tracks.sort(key=lambda tr: (tr.t[0], tr.id))  # by first appearance, then id
    return {tr.id: tr for tr in tracks}, counts


def load_av2(path: str | Path) -> Recording:
    """Load an AV2 sensor log folder (``annotations*.feather`` + ``city_SE3_egovehicle.feather``).

    Targets are in the ego frame, as labelled; the ego is the city-frame pose with speed, yaw
    rate and accelerations derived from it. Raises :class:`RecordingError` naming the file for
    a missing, unreadable or inconsistent file."""
    path = Path(path)
    if not path.is_dir():
        raise fail(path, "not a folder (expected an AV2 sensor log folder)")
    ann_files = [path / f for f in ANNOTATION_FILES if (path / f).is_file()]
    if not ann_files:
        raise fail(path, f"no annotations file ({' or '.join(ANNOTATION_FILES)})")
    if len(ann_files) > 1:
        raise fail(path, f"both {ANNOTATION_FILES[0]} and {ANNOTATION_FILES[1]}: ambiguous, keep one")
    ann_path, pose_path = ann_files[0], path / POSE_FILE
    pose = _read_table(pose_path, POSE_COLUMNS, ("tz_m",))
    ann = _read_table(ann_path, ANNOTATION_COLUMNS, ("tz_m", "num_interior_pts"))
    _check_span(path, np.r_[pose["timestamp_ns"], ann["timestamp_ns"]])
    t0 = int(min(pose["timestamp_ns"].min(), ann["timestamp_ns"].min()))
    t_pose = (pose["timestamp_ns"].astype(np.int64) - t0).astype(np.float64) * 1e-9  # exact integer offset first
    t_ann = (ann["timestamp_ns"].astype(np.int64) - t0).astype(np.float64) * 1e-9
    ego, pose_dupes = _ego(pose, t_pose, pose_path)
    targets, counts = _tracks(ann, t_ann, ann_path)
    outside = sum(int(np.sum((tr.t < ego.t[0]) | (tr.t > ego.t[-1]))) for tr in targets.values())
    order = np.argsort(t_pose, kind="stable")
    raw = np.column_stack([pose[k] for k in ("qw", "qx", "qy", "qz", "tx_m", "ty_m")]
                          + ([pose["tz_m"]] if "tz_m" in pose else []))
    meta = {
        "t_origin": "earliest timestamp_ns of the pose and annotation files",
        "t_origin_ns": t0,
        "log_id": path.name,
        "annotation_file": ann_path.name,
        "dropped": {f"{POSE_FILE}: duplicate stamps (within {POSE_DUPLICATE_S} s)": pose_dupes,
                    f"{ann_path.name}: {EGO_CATEGORY} rows": counts["ego_rows"],
                    f"{ann_path.name}: duplicate (track_uuid, timestamp_ns) rows": counts["duplicate_track_stamps"]},
        "target_samples_outside_ego_span": outside,
        "stream_columns": {"city_SE3_egovehicle": ["qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"][:raw.shape[1]]},
    }
    return Recording(format="av2", path=path, name=path.name, target_frame="ego", targets=targets, ego=ego,
                     streams={"city_SE3_egovehicle": (t_pose[order], raw[order])}, metadata=meta)
