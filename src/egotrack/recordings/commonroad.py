"""CommonRoad XML scenarios (2018b and 2020a): dynamic obstacles with exact-state trajectories.

Read with the standard library's ElementTree: ``dynamicObstacle`` elements (2020a) or
``obstacle`` elements with ``<role>dynamic</role>`` (2018b), each an ``initialState`` and a
``trajectory`` of ``state`` elements at integer time steps of ``timeStepSize`` seconds.
There is no ego: :meth:`Recording.with_ego` makes one of any vehicle. See docs/recordings.md.
"""

from __future__ import annotations

import contextlib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .base import Recording, RecordingError, Track, dedupe_times, fail

ROOT_TAG = "commonRoad"
#: The largest magnitude of each field, far beyond any road user's (positions in m, angles in rad,
#: speeds in m/s, ...): a value above it is a corrupt file whose arithmetic would overflow
#: downstream, and is refused here, naming the file, the obstacle, the state and the field.
LIMITS = {"time": 1e9, "position x": 1e7, "position y": 1e7, "orientation": 1e4, "velocity": 1e3,
          "acceleration": 1e3, "yawRate": 1e2, "length": 1e3, "width": 1e3, "radius": 1e3}
#: timeStepSize bounds (s)
TIME_STEP_RANGE_S = (1e-6, 3600.0)


def detect(path: Path) -> bool:
    """An .xml file whose root element is ``<commonRoad ...>`` (judged from its first 4 kB)."""
    if not (path.is_file() and path.suffix.lower() == ".xml"):
        return False
    try:
        with path.open("rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return b"<" + ROOT_TAG.encode() in head


def _number(elem: ET.Element | None, what: str, where: str, path: Path) -> float | None:
    """The float in *elem*'s ``<exact>`` child (or its own text); None when *elem* is None."""
    if elem is None:
        return None
    exact = elem.find("exact")
    if exact is None and (elem.find("intervalStart") is not None or len(elem) > 0):
        raise fail(path, f"{where}: {what} is not exact (intervals and distributions are not supported)")
    text = (exact.text if exact is not None else elem.text) or ""
    try:
        value = float(text)
    except ValueError:
        raise fail(path, f"{where}: {what} {text.strip()!r} is not a number") from None
    if not np.isfinite(value):
        raise fail(path, f"{where}: {what} is {value}")
    limit = LIMITS.get(what, np.inf)
    if abs(value) > limit:
        raise fail(path, f"{where}: {what} {value:g} is out of range (|{what}| <= {limit:g} expected)")
    return value


def _state(state: ET.Element, where: str, path: Path) -> tuple[int, float, float, float, float, float, float]:
    """``(step, x, y, orientation, velocity, acceleration, yaw_rate)``; NaN for absent optional fields."""
    step = _number(state.find("time"), "time", where, path)
    if step is None:
        raise fail(path, f"{where}: no <time>")
    if step != round(step):
        raise fail(path, f"{where}: time step {step} is not an integer")
    point = state.find("position/point")
    if point is None:
        raise fail(path, f"{where}: no <position><point> (shape positions are not supported)")
    x = _number(point.find("x"), "position x", where, path)
    y = _number(point.find("y"), "position y", where, path)
    if x is None or y is None:
        raise fail(path, f"{where}: position needs <x> and <y>")
    opt = [_number(state.find(tag), tag, where, path) for tag in ("orientation", "velocity", "acceleration", "yawRate")]
    return (int(step), x, y, *(np.nan if v is None else v for v in opt))


def _size(obstacle: ET.Element, where: str, path: Path) -> tuple[float, float]:
    rect = obstacle.find("shape/rectangle")
    if rect is not None:
        length = _number(rect.find("length"), "length", where, path)
        width = _number(rect.find("width"), "width", where, path)
        return (np.nan if length is None else length), (np.nan if width is None else width)
    circle = obstacle.find("shape/circle")
    if circle is not None:
        r = _number(circle.find("radius"), "radius", where, path)
        return (np.nan, np.nan) if r is None else (2 * r, 2 * r)
    return np.nan, np.nan


def _dynamic_obstacles(root: ET.Element) -> list[ET.Element]:
    return [e for e in root if e.tag == "dynamicObstacle"
            or (e.tag == "obstacle" and (e.findtext("role") or "").strip() == "dynamic")]


def load_commonroad(path: str | Path) -> Recording:
    """Load a CommonRoad XML scenario: every dynamic obstacle a global-frame track, no ego.

    Positions and headings are as recorded; velocities over ground are the recorded speed along
    the recorded orientation. Raises :class:`RecordingError` naming the file for malformed XML,
    a scenario without dynamic obstacles, an obstacle without states, or a state without an
    exact time or position."""
    path = Path(path)
    if not path.is_file():
        raise fail(path, "file not found (expected a CommonRoad .xml scenario)")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise fail(path, f"malformed XML ({exc})") from exc
    except OSError as exc:
        raise fail(path, f"cannot read ({exc})") from exc
    if root.tag != ROOT_TAG:
        raise fail(path, f"root element is <{root.tag}>, expected <{ROOT_TAG}>")
    try:
        dt = float(root.get("timeStepSize", ""))
    except ValueError:
        raise fail(path, f"timeStepSize {root.get('timeStepSize')!r} is not a number") from None
    lo, hi = TIME_STEP_RANGE_S
    if not (np.isfinite(dt) and lo <= dt <= hi):
        raise fail(path, f"timeStepSize must be between {lo:g} s and {hi:g} s, got {dt:g}")
    obstacles = _dynamic_obstacles(root)
    if not obstacles:
        raise fail(path, "no dynamic obstacles (dynamicObstacle, or obstacle with role dynamic)")
    tracks: list[Track] = []
    duplicates = 0
    seen: set[str] = set()
    for obs in obstacles:
        oid = obs.get("id")
        if not oid:
            raise fail(path, "a dynamic obstacle has no id attribute")
        if oid in seen:
            raise fail(path, f"obstacle id {oid} appears twice")
        seen.add(oid)
        where = f"obstacle {oid}"
        init = obs.find("initialState")
        if init is None:
            raise fail(path, f"{where}: no <initialState>")
        traj = obs.find("trajectory")
        states = [init] + ([] if traj is None else traj.findall("state"))
        if traj is not None and len(states) == 1:
            raise fail(path, f"{where}: <trajectory> has no <state>: empty track")
        rows = np.array([_state(s, f"{where} state {i}", path) for i, s in enumerate(states)], dtype=float)
        keep = dedupe_times(rows[:, 0])  # a repeated time step: the first state in file order wins
        duplicates += int(rows.shape[0] - keep.size)
        rows = rows[keep]
        step, x, y, yaw, speed, accel, yaw_rate = rows.T
        length, width = _size(obs, where, path)
        extra = {"step": step.astype(np.int64), "speed": speed, "acceleration": accel}
        if np.any(np.isfinite(yaw_rate)):
            extra["yaw_rate"] = yaw_rate
        tracks.append(Track(
            id=oid, category=(obs.findtext("type") or "unknown").strip(), frame="global", t=step * dt,
            x=x, y=y, yaw=yaw, vx=speed * np.cos(yaw), vy=speed * np.sin(yaw), length=length, width=width,
            extra=extra))
    tracks.sort(key=lambda tr: (tr.t[0], tr.id))
    meta: dict[str, object] = {
        "t_origin": "time step 0 of the scenario",
        "time_step_s": dt,
        "benchmark_id": root.get("benchmarkID"),
        "commonroad_version": root.get("commonRoadVersion"),
        "source": root.get("source"),
        "dropped": {"duplicate time steps": duplicates},
    }
    planning = root.find("planningProblem/initialState")
    if planning is not None:
        with contextlib.suppress(RecordingError):  # informative only, never fatal
            _, px, py, po, pv, _, _ = _state(planning, "planningProblem initialState", path)
            meta["planning_problem_initial_state"] = {"x": px, "y": py, "orientation": po, "velocity": pv}
    name = root.get("benchmarkID") or path.stem
    return Recording(format="commonroad", path=path, name=name, target_frame="global",
                     targets={tr.id: tr for tr in tracks}, ego=None, metadata=meta)
