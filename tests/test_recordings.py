"""Loaders of real recordings (AV2, comma2k19, CommonRoad) into one Recording type.

The real data lives beside the checkout (``../shared/data``, or ``$EGOTRACK_DATA_DIR``) and is
never copied into the repository; tests that need it skip when it is absent. Corruption tests
build small synthetic files, or corrupt a copy of one real file, under pytest's tmp_path.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from egotrack.errors import EgotrackError, UnknownNameError
from egotrack.geometry import ego_to_global, global_to_ego
from egotrack.recordings import (
    FORMATS,
    EgoMotion,
    Recording,
    RecordingError,
    Track,
    dedupe_times,
    detect_format,
    load,
    load_av2,
    load_comma2k19,
    load_commonroad,
    local_poly_derivatives,
    yaw_from_quaternion,
)
from shared_data import AV2_LOGS, COMMA, HAS_PYARROW
from shared_data import NGSIM_DIR as NGSIM

needs_pyarrow = pytest.mark.skipif(not HAS_PYARROW, reason="pyarrow is not installed (AV2 .feather files need it)")


def needs(path: Path):
    why = f"real recording not found at {path} (expected ../shared/data beside the checkout, or set EGOTRACK_DATA_DIR)"
    return pytest.mark.skipif(not path.exists(), reason=why)


def deg(a) -> float:
    return float(np.degrees(a))


def check_common(rec: Recording) -> None:
    """Invariants every loaded recording keeps."""
    assert rec.format in FORMATS
    assert rec.t.dtype == np.float64 and rec.t.ndim == 1 and rec.t.size > 1
    assert np.all(np.diff(rec.t) > 0)
    assert len(rec.targets) > 0
    for tid, tr in rec.targets.items():
        assert tr.id == tid and tr.frame == rec.target_frame
        assert np.all(np.diff(tr.t) > 0)
        assert np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.y))
        assert rec.t[0] <= tr.t[0] and tr.t[-1] <= rec.t[-1]
    if rec.ego is not None:
        e = rec.ego
        assert np.all(np.diff(e.t) > 0)
        for name in ("x", "y", "yaw", "vx", "vy"):
            assert np.all(np.isfinite(getattr(e, name))), name
        speed = e.speed[np.isfinite(e.speed)]
        assert speed.size > 0.9 * len(e) and np.all(speed >= -0.5) and np.all(speed <= 50)
        assert set(e.provenance) >= set(EgoMotion.FIELDS)


# ---------------------------------------------------------------------------------------------
# real data, end to end
# ---------------------------------------------------------------------------------------------

AV2_EXPECTED = {  # log id: (annotation file, documented turn deg, max speed range m/s, targets)
    "3b3570b4-7b0b-3268-a571-b0889dbf40b6": ("annotations_with_ego.feather", 90.0, (4.0, 8.5), 119),
    "7fab2350-7eaf-3b7e-a39d-6937a4c1bede": ("annotations.feather", 63.0, (9.0, 13.5), 114),
}


@needs_pyarrow
@needs(AV2_LOGS)
@pytest.mark.parametrize("log_id", sorted(AV2_EXPECTED))
def test_av2_log_end_to_end(log_id):
    ann_file, turn, (vmin, vmax), n_targets = AV2_EXPECTED[log_id]
    rec = load(AV2_LOGS / log_id)
    check_common(rec)
    assert rec.format == "av2" and rec.target_frame == "ego" and rec.metadata["annotation_file"] == ann_file
    e = rec.ego
    assert 15.5 < e.duration < 16.5
    rate = (len(e) - 1) / e.duration
    assert 140 < rate < 210  # ~200 Hz raw, ~150 Hz once the microsecond near-duplicates are dropped
    assert rec.metadata["dropped"]["city_SE3_egovehicle.feather: duplicate stamps (within 0.001 s)"] > 250
    yaw = np.unwrap(e.yaw)
    assert abs(deg(yaw[-1] - yaw[0]) - turn) < 3  # the README's documented turn
    assert vmin < np.max(e.speed) < vmax and np.min(e.speed) < 0.5
    assert np.max(np.abs(e.yaw_rate)) < 1.0 and np.max(np.abs(e.accel_lon)) < 6
    # targets: 10 Hz lidar sweeps over ~15.5 s, ego rows removed
    assert len(rec.targets) == n_targets
    assert 150 <= rec.t.size <= 160 and abs(np.median(np.diff(rec.t)) - 0.1) < 0.005
    cats = {tr.category for tr in rec.targets.values()}
    assert "REGULAR_VEHICLE" in cats and "PEDESTRIAN" in cats and "EGO_VEHICLE" not in cats
    for tr in rec.targets.values():
        assert 0 < tr.length < 25 and 0 < tr.width < 5 and 0 < tr.height < 6
        assert np.all(np.abs(tr.x) < 300) and np.all(np.abs(tr.y) < 300) and np.all(np.isfinite(tr.yaw))
    tr = rec.target_track(rec.target_ids[0])
    assert tr is rec.targets[rec.target_ids[0]] and "z" in tr.extra and "num_interior_pts" in tr.extra
    t_raw, v_raw = rec.streams["city_SE3_egovehicle"]
    assert v_raw.shape == (t_raw.size, 7) and t_raw.size > len(e)


@needs_pyarrow
@needs(AV2_LOGS)
def test_av2_static_objects_stay_put_over_ground():
    """Bollards and cones sweep tens of metres through the turning ego's frame but stay within
    centimetres once converted over ground: the pose, the yaw and the frame conversion agree."""
    for log_id in AV2_EXPECTED:
        rec = load_av2(AV2_LOGS / log_id)
        glob = rec.in_frame("global")
        assert glob.target_frame == "global" and glob.metadata["frame_conversion"]["dropped_tracks"] == []
        static = [tid for tid, tr in rec.targets.items() if tr.category in ("BOLLARD", "CONSTRUCTION_CONE")
                  and len(tr) > 20]
        assert static
        for tid in static:
            g, r = glob.targets[tid], rec.targets[tid]
            assert np.hypot(np.std(g.x), np.std(g.y)) < 0.2 < np.hypot(np.std(r.x), np.std(r.y))
        back = glob.in_frame("ego")
        for tid, tr in rec.targets.items():
            np.testing.assert_allclose(back.targets[tid].x, tr.x, atol=1e-9)
            np.testing.assert_allclose(back.targets[tid].yaw, tr.yaw, atol=1e-9)


NGSIM_EXPECTED = {  # file: (dynamic obstacles, longest track in samples, XML version)
    "USA_US101-4_1_T-1.xml": (22, 101, "2020a"),
    "USA_Peach-4_8_T-1.xml": (9, 61, "2020a"),
    "USA_Lanker-1_1_T-1.xml": (24, 41, "2018b"),
    "USA_US101-3_3_T-1.xml": (12, 32, "2018b"),
}


@needs(NGSIM)
@pytest.mark.parametrize("name", sorted(NGSIM_EXPECTED))
def test_commonroad_scenario_end_to_end(name):
    n_obs, longest, version = NGSIM_EXPECTED[name]
    rec = load(NGSIM / name)
    check_common(rec)
    assert rec.format == "commonroad" and rec.ego is None and rec.target_frame == "global"
    assert rec.metadata["commonroad_version"] == version and rec.metadata["time_step_s"] == 0.1
    assert len(rec.targets) == n_obs and max(len(tr) for tr in rec.targets.values()) == longest
    np.testing.assert_allclose(np.diff(rec.t), 0.1, atol=1e-9)
    for tr in rec.targets.values():
        assert tr.category == "car" and 2 < tr.length < 20 and 1 < tr.width < 4
        speed = tr.extra["speed"]
        assert np.all((speed >= 0) & (speed < 50))
        # the positions move the way the recorded speed and heading say (10 Hz, ~1 m per step)
        if len(tr) > 5:
            step = np.hypot(np.diff(tr.x), np.diff(tr.y)) / np.diff(tr.t)
            assert np.median(np.abs(step - speed[1:])) < 1.5
    # any vehicle can play the ego; the others then convert to its frame and back
    tid = max(rec.targets, key=lambda k: len(rec.targets[k]))
    ego_rec = rec.with_ego(tid)
    assert tid not in ego_rec.targets and len(ego_rec.targets) == n_obs - 1
    e = ego_rec.ego
    np.testing.assert_allclose(e.speed, rec.targets[tid].extra["speed"])
    assert e.provenance["yaw_rate"].startswith("derived") and np.all(np.abs(e.yaw_rate) < 1.5)
    rel = ego_rec.in_frame("ego")
    check_common(rel)
    back = rel.in_frame("global")
    for k, tr in back.targets.items():
        orig = rec.targets[k]
        m = np.isin(orig.t, tr.t)
        np.testing.assert_allclose(tr.x, orig.x[m], atol=1e-9)
        np.testing.assert_allclose(tr.vy, orig.vy[m], atol=1e-9)
    # at a shared stamp the ego frame puts the ego's own position at the origin
    e_at = ego_rec.ego.at(rel.t)
    assert np.all(np.isfinite(e_at["x"]))


@needs(COMMA)
def test_comma2k19_segment_end_to_end():
    rec = load(COMMA)
    check_common(rec)
    assert rec.format == "comma2k19" and rec.target_frame == "ego"
    e = rec.ego
    assert 59 < e.duration < 61 and abs((len(e) - 1) / e.duration - 20) < 0.5
    assert np.nanmin(e.speed) > 7 and np.nanmax(e.speed) < 21  # README: 8 to 20 m/s on the highway
    yaw = np.unwrap(e.yaw)
    assert abs(deg(yaw[-1] - yaw[0])) < 3  # nearly straight (README: ~1 deg)
    # the path length over ground matches the integrated CAN speed
    path_len = np.sum(np.hypot(np.diff(e.x), np.diff(e.y)))
    ok = np.isfinite(e.speed)
    assert abs(path_len / np.trapezoid(e.speed[ok], e.t[ok]) - 1) < 0.03
    # the gyro's yaw rate (down axis, sign flipped) follows the pose's heading rate
    k = np.ones(20) / 20
    heading_rate = np.convolve(np.gradient(yaw, e.t), k, "same")
    assert np.corrcoef(np.convolve(np.nan_to_num(e.yaw_rate), k, "same")[20:-20], heading_rate[20:-20])[0, 1] > 0.8
    # raw streams, as recorded
    t_speed, v_speed = rec.streams["CAN/speed"]
    assert v_speed.shape == (4974, 1) and np.all(np.diff(t_speed) > 0)
    t_gyro, v_gyro = rec.streams["IMU/gyro"]
    assert v_gyro.shape[1] == 3 and 95 < (t_gyro.size - 1) / (t_gyro[-1] - t_gyro[0]) < 110
    assert {"CAN/radar", "CAN/wheel_speed", "CAN/steering_angle", "IMU/accelerometer",
            "GNSS/live_gnss_ublox", "global_pose/frame_positions"} <= set(rec.streams)
    # radar: 14 slots (addresses 528..541), each a sequence of objects split at new_track or silence
    assert rec.streams["CAN/radar"][1].shape == (10100, 7)
    addresses = {int(tr.extra["address"][0]) for tr in rec.targets.values()}
    assert addresses == set(range(528, 542))
    assert 100 < len(rec.targets) < 200
    for tr in rec.targets.values():
        assert np.all((tr.x > 0) & (tr.x < 255)) and np.all(np.abs(tr.y) < 30)
        assert np.all(np.abs(tr.extra["rel_speed"]) < 50)
        if len(tr) > 1:
            assert np.max(np.diff(tr.t)) <= rec.metadata["radar_max_gap_s"]
    long = max(rec.targets.values(), key=len)
    assert long.duration > 30 and abs(np.median(np.diff(long.t)) - 0.05) < 0.005  # ~20 Hz per track
    glob = rec.in_frame("global")
    assert glob.metadata["frame_conversion"]["dropped_samples_outside_ego_span"] < 20


def test_formats_and_detection(tmp_path):
    assert set(FORMATS) == {"av2", "comma2k19", "commonroad"}
    with pytest.raises(RecordingError, match="no such file"):
        detect_format(tmp_path / "nothing")
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(RecordingError, match="notes.txt: is not a recording"):
        load(tmp_path / "notes.txt")
    with pytest.raises(RecordingError, match="is not a recording"):
        load(tmp_path)
    with pytest.raises(UnknownNameError, match="valid recording formats: av2, comma2k19, commonroad"):
        load(tmp_path, format="rosbag")
    assert issubclass(RecordingError, EgotrackError) and issubclass(RecordingError, ValueError)


@needs(NGSIM)
@needs(COMMA)
def test_detection_on_real_data():
    assert detect_format(NGSIM / "USA_US101-3_3_T-1.xml") == "commonroad"
    assert detect_format(COMMA) == "comma2k19"
    if AV2_LOGS.exists():
        for log_id in AV2_EXPECTED:
            assert detect_format(AV2_LOGS / log_id) == "av2"


# ---------------------------------------------------------------------------------------------
# the common type and its helpers
# ---------------------------------------------------------------------------------------------

def test_dedupe_times_is_stable_and_deterministic():
    t = np.array([0.3, 0.1, 0.2, 0.1, 0.30000001, 0.5])
    keep = dedupe_times(t)
    np.testing.assert_array_equal(keep, [1, 2, 0, 4, 5])  # the first 0.1 in file order wins
    keep = dedupe_times(t, tol=1e-3)
    np.testing.assert_array_equal(keep, [1, 2, 0, 5])  # 0.30000001 is a near-duplicate of 0.3
    # a chain of near-duplicates collapses onto its first sample
    np.testing.assert_array_equal(dedupe_times(np.array([0.0, 0.0006, 0.0012, 0.01]), tol=1e-3), [0, 2, 3])


def test_local_poly_derivatives_exact_on_a_parabola_with_irregular_stamps():
    rng = np.random.default_rng(3)
    t = np.sort(rng.uniform(0, 2, 300))
    y = 1.5 - 2.0 * t + 0.7 * t**2
    d1, d2 = local_poly_derivatives(t, y, 0.1)
    np.testing.assert_allclose(d1, -2.0 + 1.4 * t, atol=1e-6)
    np.testing.assert_allclose(d2, 1.4, atol=1e-4)
    d1, _ = local_poly_derivatives(np.array([0.0, 1.0]), np.array([0.0, 1.0]), 0.5)
    assert np.all(np.isnan(d1))


def test_frame_helpers():
    rng = np.random.default_rng(0)
    x, y, ex, ey, eyaw = rng.normal(size=(5, 50)) * [[10], [10], [5], [5], [3]]
    rx, ry = global_to_ego(x, y, ex, ey, eyaw)
    np.testing.assert_allclose(np.hypot(rx, ry), np.hypot(x - ex, y - ey))
    gx, gy = ego_to_global(rx, ry, ex, ey, eyaw)
    np.testing.assert_allclose(gx, x)
    np.testing.assert_allclose(gy, y)
    # a point straight ahead of an ego heading north is at +x; one to its west at +y (left)
    np.testing.assert_allclose(global_to_ego(0.0, 5.0, 0.0, 0.0, np.pi / 2), (5.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(global_to_ego(-3.0, 0.0, 0.0, 0.0, np.pi / 2), (0.0, 3.0), atol=1e-12)
    psi = np.array([-3.0, -1.0, 0.0, 0.5, 3.1])
    np.testing.assert_allclose(yaw_from_quaternion(np.cos(psi / 2), 0, 0, np.sin(psi / 2)), psi)
    np.testing.assert_allclose(yaw_from_quaternion(2 * np.cos(0.25), 0, 0, 2 * np.sin(0.25)), 0.5)  # unnormalised


def _track(tid, t, x, y, frame="global", **kw):
    n = len(t)
    t, x, y = (np.asarray(a, dtype=float) for a in (t, x, y))
    return Track(id=tid, category="car", frame=frame, t=t, x=x, y=y, yaw=kw.pop("yaw", np.zeros(n)),
                 vx=kw.pop("vx", np.zeros(n)), vy=kw.pop("vy", np.zeros(n)), **kw)


def test_track_and_recording_checks(tmp_path):
    with pytest.raises(RecordingError, match="not strictly increasing"):
        _track("a", [0.0, 0.2, 0.1], [0, 1, 2], [0, 0, 0])
    with pytest.raises(RecordingError, match="no samples"):
        _track("a", [], [], [])
    with pytest.raises(RecordingError, match="shape"):
        Track(id="a", category="car", frame="global", t=np.zeros(1), x=np.zeros(2), y=np.zeros(1),
              yaw=np.zeros(1), vx=np.zeros(1), vy=np.zeros(1))
    a = _track("a", [0.0, 0.1, 0.5], [0, 1, 5], [0, 0, 0], yaw=np.zeros(3), vx=np.full(3, 10.0))
    b = _track("b", [0.1, 0.2], [3, 4], [1, 1])
    rec = Recording(format="commonroad", path=tmp_path, name="x", target_frame="global", targets={"a": a, "b": b})
    np.testing.assert_array_equal(rec.t, [0.0, 0.1, 0.2, 0.5])  # the union of the tracks' stamps
    assert rec.target_track("b") is b and rec.target_ids == ["a", "b"]
    with pytest.raises(RecordingError, match="no target 'zz'"):
        rec.target_track("zz")
    with pytest.raises(RecordingError, match="no ego"):
        rec.in_frame("ego")
    snap = rec.targets_at(0.1)
    assert list(snap["id"]) == ["a", "b"] and list(snap["x"]) == [1.0, 3.0]
    assert rec.targets_at(0.3)["id"].size == 0
    # the gap in a (0.1 -> 0.5) is kept; the ego made of a spans only its own stamps
    rel = rec.with_ego("a").in_frame("ego")
    assert rel.metadata["frame_conversion"]["dropped_samples_outside_ego_span"] == 0
    np.testing.assert_allclose(rel.targets["b"].x, [2.0, 2.0])  # b relative to a, a interpolated at 0.2
    np.testing.assert_allclose(rel.targets["b"].vx, [-10.0, -10.0])  # target-minus-ego velocity, ego axes
    with pytest.raises(RecordingError, match="ego frame"):
        rel.with_ego("b")
    with pytest.raises(RecordingError, match="frame 'car'"):
        rec.in_frame("car")
    assert "2 in the global frame" in rec.summary()


# ---------------------------------------------------------------------------------------------
# AV2: synthetic logs and corrupted copies
# ---------------------------------------------------------------------------------------------

def _write_feather(path: Path, columns: dict) -> None:
    import pyarrow as pa
    import pyarrow.feather as feather

    feather.write_feather(pa.table(columns), str(path))


T0_NS = 315_966_253_000_000_000


def _av2_pose(t_s: np.ndarray, speed=5.0, yaw_rate=0.2) -> dict:
    """An ego on a circle at constant speed and yaw rate, sampled at *t_s* (any order)."""
    yaw = 0.3 + yaw_rate * t_s
    radius = speed / yaw_rate
    x = 100 + radius * (np.sin(yaw) - np.sin(0.3))
    y = 50 - radius * (np.cos(yaw) - np.cos(0.3))
    return {"timestamp_ns": (T0_NS + np.round(t_s * 1e9)).astype(np.int64), "qw": np.cos(yaw / 2),
            "qx": np.zeros_like(t_s), "qy": np.zeros_like(t_s), "qz": np.sin(yaw / 2),
            "tx_m": x, "ty_m": y, "tz_m": np.zeros_like(t_s)}


def _av2_annotations(rows: list[tuple]) -> dict:
    """rows: (t_s, uuid, category, x, y)"""
    n = len(rows)
    return {"timestamp_ns": np.array([T0_NS + round(r[0] * 1e9) for r in rows], dtype=np.int64),
            "track_uuid": [r[1] for r in rows], "category": [r[2] for r in rows],
            "length_m": np.full(n, 4.5), "width_m": np.full(n, 1.9), "height_m": np.full(n, 1.5),
            "qw": np.ones(n), "qx": np.zeros(n), "qy": np.zeros(n), "qz": np.zeros(n),
            "tx_m": np.array([r[3] for r in rows], dtype=float), "ty_m": np.array([r[4] for r in rows], dtype=float),
            "tz_m": np.zeros(n), "num_interior_pts": np.full(n, 10, dtype=np.int64)}


def _av2_log(tmp_path: Path, pose: dict | None = None, ann: dict | None = None, name="annotations.feather") -> Path:
    log = tmp_path / "log"
    log.mkdir(exist_ok=True)
    rng = np.random.default_rng(1)
    if pose is None:
        pose = _av2_pose(np.sort(rng.uniform(0, 3, 400)))
    if ann is None:
        rows = [(0.1 * k, "car-1", "REGULAR_VEHICLE", 10 + k, 2.0) for k in range(25)]
        ann = _av2_annotations(rows)
    _write_feather(log / "city_SE3_egovehicle.feather", pose)
    _write_feather(log / name, ann)
    return log


@needs_pyarrow
def test_av2_synthetic_irregular_duplicate_and_gappy(tmp_path):
    rng = np.random.default_rng(7)
    t = np.cumsum(rng.uniform(0.002, 0.009, 600))  # irregular stamps, 2 to 9 ms apart ...
    t = rng.permutation(t * 3.0 / t[-1])  # ... over 3 s, in shuffled file order
    pose = _av2_pose(t)
    # exact duplicates with a conflicting pose (the first in file order must win) and near-duplicates
    dup_at = np.array([10, 20, 30])
    for k, arr in pose.items():
        extra = arr[dup_at].copy()
        if k == "tx_m":
            extra = extra + 1000.0
        near = arr[dup_at + 5].copy()
        if k == "timestamp_ns":
            near = near + 4000  # 4 µs later
        pose[k] = np.r_[arr, extra, near]
    rows = [(0.1 * k, "car-1", "REGULAR_VEHICLE", 10 + k, 2.0) for k in range(25) if not 8 <= k < 15]  # a gap
    rows += [(0.1 * k, "ped-2", "PEDESTRIAN", -5.0, 3 + 0.1 * k) for k in range(5, 9)]  # appears and vanishes
    rows += [(0.1 * k, "ego", "EGO_VEHICLE", 0.0, 0.0) for k in range(25)]
    rows = [rows[i] for i in rng.permutation(len(rows))]  # file order is not time order
    rows += [(0.5, "car-1", "REGULAR_VEHICLE", 999.0, 999.0)]  # a later duplicate (track, stamp): dropped
    log = _av2_log(tmp_path, pose=pose, ann=_av2_annotations(rows))
    rec = load(log)
    check_common(rec)
    e = rec.ego
    assert len(e) == 600  # 3 conflicting duplicates and 3 near-duplicates dropped
    assert rec.metadata["dropped"]["city_SE3_egovehicle.feather: duplicate stamps (within 0.001 s)"] == 6
    assert np.all(e.x < 500)  # the conflicting +1000 m copies lost to the first rows
    inner = (e.t > 0.3) & (e.t < 2.7)
    assert e.t[0] == pytest.approx(t.min(), abs=1e-8) and e.duration == pytest.approx(3.0 - t.min(), abs=1e-8)
    # the local quadratic fit over ±0.25 s is biased on a circle by a few 1e-4 (the cubic term)
    np.testing.assert_allclose(e.speed[inner], 5.0, rtol=1e-3)
    np.testing.assert_allclose(e.yaw_rate[inner], 0.2, rtol=1e-6)
    np.testing.assert_allclose(e.accel_lat[inner], 1.0, rtol=1e-2)  # v²/r = v ω
    np.testing.assert_allclose(e.accel_lon[inner], 0.0, atol=1e-2)
    assert set(rec.targets) == {"car-1", "ped-2"} and rec.target_ids[0] == "car-1"  # by first appearance
    car = rec.target_track("car-1")
    assert len(car) == 18 and np.max(np.diff(car.t)) == pytest.approx(0.8)  # the gap is kept, not filled
    assert 999.0 not in car.x
    assert rec.metadata["dropped"]["annotations.feather: duplicate (track_uuid, timestamp_ns) rows"] == 1
    assert rec.metadata["dropped"]["annotations.feather: EGO_VEHICLE rows"] == 25
    ped = rec.target_track("ped-2")
    np.testing.assert_allclose(ped.t, [0.5, 0.6, 0.7, 0.8], atol=1e-9)
    # over ground and back: a target fixed in the world stays fixed
    glob = rec.in_frame("global")
    assert glob.target_track("ped-2").x.shape == (4,)


@needs_pyarrow
def test_av2_missing_and_corrupt_files(tmp_path):
    log = _av2_log(tmp_path)
    assert load(log).format == "av2"
    pose_file, ann_file = log / "city_SE3_egovehicle.feather", log / "annotations.feather"
    good = ann_file.read_bytes()

    ann_file.write_bytes(good[: len(good) // 2])  # truncated
    with pytest.raises(RecordingError, match=r"annotations\.feather: cannot read the feather file"):
        load(log)
    ann_file.write_bytes(b"")
    with pytest.raises(RecordingError, match=r"annotations\.feather: cannot read"):
        load(log)

    cols = _av2_annotations([(0.1, "a", "CAR", 1.0, 2.0)])
    del cols["tx_m"]
    _write_feather(ann_file, cols)
    with pytest.raises(RecordingError, match=r"annotations\.feather: missing column\(s\) tx_m"):
        load(log)

    _write_feather(ann_file, {k: v[:0] for k, v in _av2_annotations([(0.1, "a", "CAR", 1.0, 2.0)]).items()})
    with pytest.raises(RecordingError, match=r"annotations\.feather: the table has no rows"):
        load(log)

    _write_feather(ann_file, _av2_annotations([(0.1, "e", "EGO_VEHICLE", 0.0, 0.0)]))
    with pytest.raises(RecordingError, match=r"annotations\.feather: no target rows"):
        load(log)

    cols = _av2_annotations([(0.1, "a", "CAR", 1.0, 2.0), (0.2, "a", "CAR", np.nan, 2.0)])
    _write_feather(ann_file, cols)
    with pytest.raises(RecordingError, match=r"annotations\.feather: column 'tx_m' has 1 non-finite"):
        load(log)

    cols = _av2_annotations([(0.1, "a", "CAR", 1.0, 2.0)])
    cols["timestamp_ns"] = ["yesterday"]
    _write_feather(ann_file, cols)
    with pytest.raises(RecordingError, match=r"annotations\.feather: column 'timestamp_ns' holds string"):
        load(log)

    import pyarrow as pa

    cols = _av2_annotations([(0.1, "a", "CAR", 1.0, 2.0), (0.2, "a", "CAR", 1.0, 2.0)])
    cols["category"] = pa.array(["CAR", None])
    _write_feather(ann_file, cols)
    with pytest.raises(RecordingError, match=r"annotations\.feather: column 'category' has 1 null"):
        load(log)

    ann_file.write_bytes(good)
    pose = _av2_pose(np.array([0.0, 0.0000001, 0.0000002]))
    _write_feather(pose_file, pose)
    with pytest.raises(RecordingError, match=r"city_SE3_egovehicle\.feather: only 1 distinct pose stamp"):
        load(log)
    pose_file.unlink()
    with pytest.raises(RecordingError, match="is not a recording"):  # detection needs the pose file
        load(log)
    with pytest.raises(RecordingError, match=r"city_SE3_egovehicle\.feather: file not found"):
        load(log, format="av2")
    ann_file.unlink()
    with pytest.raises(RecordingError, match="no annotations file"):
        load_av2(log)


@needs_pyarrow
@needs(AV2_LOGS)
def test_av2_truncated_copy_of_a_real_file(tmp_path):
    src = AV2_LOGS / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    log = tmp_path / "7fab2350"
    log.mkdir()
    (log / "annotations.feather").symlink_to(src / "annotations.feather")
    data = (src / "city_SE3_egovehicle.feather").read_bytes()
    (log / "city_SE3_egovehicle.feather").write_bytes(data[: len(data) - 300])
    with pytest.raises(RecordingError, match=r"city_SE3_egovehicle\.feather: cannot read the feather file"):
        load(log)


# ---------------------------------------------------------------------------------------------
# comma2k19: synthetic segments and corrupted copies
# ---------------------------------------------------------------------------------------------

def _save(path: Path, arr) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:  # np.save(str) would append ".npy"; comma2k19 files have no extension
        np.save(f, np.asarray(arr))


def _signal(root: Path, name: str, t, value) -> None:
    _save(root / "processed_log" / name / "t", t)
    _save(root / "processed_log" / name / "value", value)


def _quat_from_matrix(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    xyzw = Rotation.from_matrix(r).as_quat()
    return np.column_stack([xyzw[:, 3], xyzw[:, :3]])


def _comma_segment(tmp_path: Path, *, speed=10.0, yaw_rate=0.1, radar_rows=None) -> Path:
    """A 5 s segment: a car turning left at *yaw_rate* and *speed*, in an ENU plane near San Francisco."""
    root = tmp_path / "route" / "7"
    boot = 1000.0
    t = boot + np.arange(0, 5, 0.05)
    heading = np.radians(30) + yaw_rate * (t - boot)
    radius = speed / yaw_rate
    east = radius * (np.sin(heading) - np.sin(heading[0]))
    north = -radius * (np.cos(heading) - np.cos(heading[0]))
    lat, lon = np.radians(37.7), np.radians(-122.4)
    a, e2 = 6378137.0, 6.69437999014e-3
    n = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    origin = np.array([n * np.cos(lat) * np.cos(lon), n * np.cos(lat) * np.sin(lon), n * (1 - e2) * np.sin(lat)])
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    enu_from_ecef = np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])
    ecef = origin + np.column_stack([east, north, np.zeros_like(t)]) @ enu_from_ecef
    fwd = np.column_stack([np.cos(heading), np.sin(heading), np.zeros_like(t)])
    right = np.column_stack([np.sin(heading), -np.cos(heading), np.zeros_like(t)])
    down = np.tile([0.0, 0.0, -1.0], (t.size, 1))
    r_ecef = np.stack([fwd @ enu_from_ecef, right @ enu_from_ecef, down @ enu_from_ecef], axis=-1)
    gp = root / "global_pose"
    _save(gp / "frame_times", t)
    _save(gp / "frame_positions", ecef)
    _save(gp / "frame_orientations", _quat_from_matrix(r_ecef))
    _save(gp / "frame_velocities", (speed * fwd) @ enu_from_ecef)
    rng = np.random.default_rng(5)
    ts = np.sort(boot - 0.1 + rng.uniform(0, 5.2, 450))  # irregular CAN stamps
    ts = np.r_[ts[:100], ts[99], ts[100:]]  # one duplicate stamp
    _signal(root, "CAN/speed", ts, np.full((ts.size, 1), speed))
    tg = boot - 0.1 + np.arange(0, 5.2, 0.01)
    _signal(root, "IMU/gyro", tg, np.column_stack([np.zeros_like(tg), np.zeros_like(tg), np.full_like(tg, -yaw_rate)]))
    _signal(root, "CAN/steering_angle", ts, np.zeros(ts.size))
    if radar_rows is None:
        radar_rows = _radar_rows(boot)
    rt, rv = radar_rows
    _signal(root, "CAN/radar", rt, rv)
    (root / "processed_log" / "CAN" / "raw_can").mkdir(parents=True)  # present in real segments, not (t, value)
    _save(root / "processed_log" / "CAN" / "raw_can" / "t", ts)
    return root


def _radar_rows(boot: float) -> tuple[np.ndarray, np.ndarray]:
    rows = []
    for k in range(40):  # slot 528: object A for 2 s
        rows.append((boot + 0.05 * k, 40 - 0.1 * k, 1.0, -2.0, 528, 0))
    for k in range(20):  # slot 528: new_track at 2.0 s, object B
        rows.append((boot + 2.0 + 0.05 * k, 80.0, -3.5, 0.5, 528, int(k == 0)))
    for k in range(10):  # slot 528: after 1.5 s of silence, unflagged: object C
        rows.append((boot + 4.5 + 0.05 * k, 20.0, 3.5, 0.0, 528, 0))
    for k in range(30):  # slot 529, with a gap of 0.5 s (kept) and a conflicting duplicate stamp
        if 10 <= k < 20:
            continue
        rows.append((boot + 0.05 * k, 60.0 + k, 0.0, 0.0, 529, 0))
    rows.append((boot + 0.05 * 25, 9.0, 0.0, 0.0, 529, 0))  # duplicate of (529, t=1.25): dropped
    for k in range(5):  # slot 530: "no object" rows
        rows.append((boot + 0.05 * k, 255.0, 0.0, 0.0, 530, 0))
    rows = np.array(rows)
    t = rows[:, 0]
    value = np.column_stack([rows[:, 1], rows[:, 2], rows[:, 3], np.full(len(rows), np.nan), np.full(len(rows), np.nan),
                             rows[:, 4], rows[:, 5]])
    order = np.argsort(t, kind="stable")  # file order by time, as the real log
    return t[order], value[order]


def test_comma2k19_synthetic_segment(tmp_path):
    root = _comma_segment(tmp_path)
    assert detect_format(root) == "comma2k19"
    rec = load(root)
    check_common(rec)
    e = rec.ego
    np.testing.assert_allclose(e.speed, 10.0)
    np.testing.assert_allclose(e.yaw_rate, 0.1)
    np.testing.assert_allclose(np.degrees(e.yaw), 30 + np.degrees(0.1 * e.t) - np.degrees(0.1 * e.t[0]), atol=1e-6)
    np.testing.assert_allclose(np.hypot(e.vx, e.vy), 10.0, rtol=1e-9)
    np.testing.assert_allclose(e.accel_lon, 0.0, atol=1e-9)
    np.testing.assert_allclose(e.accel_lat, 1.0)
    assert e.x[0] == pytest.approx(0, abs=1e-6) and e.y[0] == pytest.approx(0, abs=1e-6)
    assert e.x[-1] > 0 and e.y[-1] > 0  # heading north-east, turning left
    assert rec.metadata["enu_origin"]["lat_deg"] == pytest.approx(37.7, abs=1e-6)
    assert set(rec.targets) == {"528:0", "528:1", "528:2", "529:0"}
    assert len(rec.target_track("528:0")) == 40 and len(rec.target_track("528:1")) == 20
    gap = rec.target_track("529:0")
    assert len(gap) == 20 and np.max(np.diff(gap.t)) == pytest.approx(0.55) and 9.0 not in gap.x
    assert rec.metadata["dropped"]["CAN/radar: duplicate (address, t) rows"] == 1
    assert rec.metadata["dropped"]["CAN/radar: rows with no object (forward distance >= 255 or NaN)"] == 5
    assert rec.metadata["skipped_streams"] == ["CAN/raw_can"]
    np.testing.assert_allclose(rec.target_track("528:0").extra["rel_speed"], -2.0)
    # stricter splitting: the 0.55 s gap of slot 529 now starts a new object
    assert "529:1" in load(root, radar_max_gap=0.3).targets


def test_comma2k19_missing_and_corrupt_files(tmp_path):
    root = _comma_segment(tmp_path)
    log = root / "processed_log"

    (log / "CAN" / "speed" / "value").unlink()
    with pytest.raises(RecordingError, match=r"CAN/speed/value: file not found"):
        load(root)
    _save(log / "CAN" / "speed" / "value", np.ones((10, 1)))
    with pytest.raises(RecordingError, match=r"CAN/speed/value: has shape \(10, 1\); expected 451 rows"):
        load(root)
    _save(log / "CAN" / "speed" / "value", np.ones((451, 1)))
    assert load(root).ego is not None

    good = (log / "IMU" / "gyro" / "t").read_bytes()
    (log / "IMU" / "gyro" / "t").write_bytes(good[:200])
    with pytest.raises(RecordingError, match=r"IMU/gyro/t: not a readable \.npy array"):
        load(root)
    (log / "IMU" / "gyro" / "t").write_bytes(b"not numpy at all")
    with pytest.raises(RecordingError, match=r"IMU/gyro/t: not a readable"):
        load(root)
    _save(log / "IMU" / "gyro" / "t", np.array([{"t": 1}], dtype=object))  # needs pickle: refused
    with pytest.raises(RecordingError, match=r"IMU/gyro/t: not a readable"):
        load(root)
    (log / "IMU" / "gyro" / "t").write_bytes(good)

    t = np.load(log / "IMU" / "gyro" / "t")
    t[3] = np.nan
    _save(log / "IMU" / "gyro" / "t", t)
    with pytest.raises(RecordingError, match=r"IMU/gyro/t: has 1 non-finite stamp"):
        load(root)
    shutil.rmtree(log / "IMU")
    with pytest.raises(RecordingError, match=r"IMU/gyro: required signal folder"):
        load(root)


def test_comma2k19_corrupt_radar_and_pose(tmp_path):
    boot = 1000.0
    t, v = _radar_rows(boot)
    root = _comma_segment(tmp_path / "a", radar_rows=(t, v[:, :3]))
    with pytest.raises(RecordingError, match=r"CAN/radar/value: has shape \(\d+, 3\), expected \(N, 7\)"):
        load(root)
    v_empty = v.copy()
    v_empty[:, 0] = 255.0
    root = _comma_segment(tmp_path / "b", radar_rows=(t, v_empty))
    with pytest.raises(RecordingError, match=r"CAN/radar/value: no valid radar rows"):
        load(root)
    root = _comma_segment(tmp_path / "c", radar_rows=(t[:0], v[:0]))
    with pytest.raises(RecordingError, match=r"CAN/radar/t: is empty"):
        load(root)

    root = _comma_segment(tmp_path / "d")
    gp = root / "global_pose"
    (gp / "frame_orientations").unlink()
    with pytest.raises(RecordingError, match=r"global_pose/frame_orientations: file not found"):
        load(root)
    _save(gp / "frame_orientations", np.ones((5, 4)))
    with pytest.raises(RecordingError, match=r"frame_orientations: has shape \(5, 4\), expected \(100, 4\)"):
        load(root)
    shutil.rmtree(gp)
    with pytest.raises(RecordingError, match=r"global_pose: folder not found"):
        load(root, format="comma2k19")


@needs(COMMA)
def test_comma2k19_truncated_copy_of_a_real_file(tmp_path):
    """A symlinked mirror of the real segment with one real file truncated."""
    root = tmp_path / "segment"
    for src in COMMA.rglob("*"):
        dst = root / src.relative_to(COMMA)
        if src.is_dir():
            dst.mkdir(parents=True, exist_ok=True)
        else:
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.symlink_to(src)
    assert len(load(root).targets) > 100
    victim = root / "processed_log" / "CAN" / "radar" / "value"
    data = victim.read_bytes()
    victim.unlink()
    victim.write_bytes(data[: len(data) // 3])
    with pytest.raises(RecordingError, match=r"CAN/radar/value: not a readable \.npy array"):
        load(root)


# ---------------------------------------------------------------------------------------------
# CommonRoad: synthetic scenarios and corrupted copies
# ---------------------------------------------------------------------------------------------

def _state_xml(step, x, y, orientation=0.0, velocity=10.0, tag="state"):
    return (f"<{tag}><position><point><x>{x}</x><y>{y}</y></point></position>"
            f"<orientation><exact>{orientation}</exact></orientation><time><exact>{step}</exact></time>"
            f"<velocity><exact>{velocity}</exact></velocity></{tag}>")


def _obstacle_xml(oid, states, version="2020a", length=4.5, width=1.8):
    head = "dynamicObstacle" if version == "2020a" else "obstacle"
    role = "" if version == "2020a" else "<role>dynamic</role>"
    init, *rest = states
    traj = "" if not rest else "<trajectory>" + "".join(_state_xml(*s) for s in rest) + "</trajectory>"
    return (f'<{head} id="{oid}">{role}<type>car</type><shape><rectangle><length>{length}</length>'
            f"<width>{width}</width></rectangle></shape>{_state_xml(*init, tag='initialState')}{traj}</{head}>")


def _scenario(path: Path, obstacles: str, version="2020a") -> Path:
    path.write_text(f'<?xml version="1.0"?>\n<commonRoad timeStepSize="0.1" commonRoadVersion="{version}" '
                    f'benchmarkID="TEST-1">{obstacles}</commonRoad>')
    return path


@pytest.mark.parametrize("version", ["2018b", "2020a"])
def test_commonroad_synthetic_gaps_and_duplicates(tmp_path, version):
    steady = [(k, 10.0 * k * 0.1, 0.0) for k in range(20)]
    gappy = [(k, 5.0, 3.5, 0.0, 0.0) for k in range(10) if k not in (4, 5, 6)]  # standing; vanishes for 0.3 s
    late = [(8, 0.0, -3.5), (9, 1.0, -3.5), (9, 99.0, 99.0), (10, 2.0, -3.5)]  # appears late, duplicate step 9
    xml = (_obstacle_xml("1", steady, version) + _obstacle_xml("2", gappy, version)
           + _obstacle_xml("3", late, version))
    if version == "2018b":
        xml += '<obstacle id="9"><role>static</role><type>parkedVehicle</type></obstacle>'
    rec = load(_scenario(tmp_path / "s.xml", xml, version))
    check_common(rec)
    assert rec.target_ids == ["1", "2", "3"] and rec.name == "TEST-1"
    g = rec.target_track("2")
    np.testing.assert_allclose(g.t, [0.0, 0.1, 0.2, 0.3, 0.7, 0.8, 0.9])
    late_tr = rec.target_track("3")
    np.testing.assert_allclose(late_tr.t, [0.8, 0.9, 1.0])
    assert 99.0 not in late_tr.x and rec.metadata["dropped"]["duplicate time steps"] == 1
    np.testing.assert_allclose(rec.target_track("1").vx, 10.0)
    rel = rec.with_ego("1").in_frame("ego")
    np.testing.assert_allclose(rel.target_track("2").x, 5.0 - 10.0 * g.t)
    np.testing.assert_allclose(rel.target_track("2").vx, -10.0)  # a standing car seen from the moving ego
    np.testing.assert_allclose(rel.target_track("3").y, -3.5)


def test_commonroad_malformed_and_incomplete(tmp_path):
    ok = _obstacle_xml("1", [(0, 0.0, 0.0), (1, 1.0, 0.0)])
    p = tmp_path / "bad.xml"
    p.write_text('<?xml version="1.0"?>\n<commonRoad timeStepSize="0.1"><dynamicObstacle id="1"><type>car')
    with pytest.raises(RecordingError, match=r"bad\.xml: malformed XML"):
        load(p)
    p.write_text('<?xml version="1.0"?><scenario timeStepSize="0.1"/>')
    with pytest.raises(RecordingError, match="is not a recording"):
        load(p)
    with pytest.raises(RecordingError, match=r"bad\.xml: root element is <scenario>"):
        load(p, format="commonroad")
    with pytest.raises(RecordingError, match=r"bad\.xml: no dynamic obstacles"):
        load(_scenario(p, ""))
    with pytest.raises(RecordingError, match=r"obstacle 2: <trajectory> has no <state>: empty track"):
        load(_scenario(p, ok + '<dynamicObstacle id="2"><type>car</type>'
                       + _state_xml(0, 0, 0, tag="initialState") + "<trajectory/></dynamicObstacle>"))
    with pytest.raises(RecordingError, match=r"obstacle 2: no <initialState>"):
        load(_scenario(p, ok + '<dynamicObstacle id="2"><type>car</type></dynamicObstacle>'))
    no_pos = _obstacle_xml("2", [(0, 0.0, 0.0), (1, 1.0, 0.0)]).replace("<position><point><x>1.0</x><y>0.0</y>"
                                                                        "</point></position>", "")
    with pytest.raises(RecordingError, match=r"obstacle 2 state 1: no <position><point>"):
        load(_scenario(p, ok + no_pos))
    interval = ok.replace('id="1"', 'id="3"').replace("<time><exact>1</exact></time>",
                                                      "<time><intervalStart>1</intervalStart>"
                                                      "<intervalEnd>2</intervalEnd></time>")
    with pytest.raises(RecordingError, match=r"obstacle 3 state 1: time is not exact"):
        load(_scenario(p, ok + interval))
    with pytest.raises(RecordingError, match=r"obstacle id 1 appears twice"):
        load(_scenario(p, ok + ok))
    nan_x = ok.replace("<x>1.0</x>", "<x>abc</x>")
    with pytest.raises(RecordingError, match=r"position x 'abc' is not a number"):
        load(_scenario(p, nan_x))
    with pytest.raises(RecordingError, match=r"missing\.xml: file not found"):
        load_commonroad(tmp_path / "missing.xml")


@needs(NGSIM)
def test_commonroad_truncated_copy_of_a_real_file(tmp_path):
    data = (NGSIM / "USA_Peach-4_8_T-1.xml").read_bytes()
    p = tmp_path / "USA_Peach-4_8_T-1.xml"
    p.write_bytes(data[: len(data) // 2])
    assert detect_format(p) == "commonroad"
    with pytest.raises(RecordingError, match=r"USA_Peach-4_8_T-1\.xml: malformed XML"):
        load(p)


def test_comma2k19_loader_rejects_a_file(tmp_path):
    p = tmp_path / "x.xml"
    p.write_text("<commonRoad/>")
    with pytest.raises(RecordingError, match="not a folder"):
        load_comma2k19(p)
    with pytest.raises(RecordingError, match="not a folder"):
        load_av2(p)
