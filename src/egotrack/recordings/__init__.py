"""Real driving recordings, loaded into one common type.

>>> from egotrack.recordings import load
>>> rec = load("../shared/data/commonroad-ngsim/USA_US101-3_3_T-1.xml")   # doctest: +SKIP
>>> rec = rec.with_ego(rec.target_ids[0]).in_frame("ego")                  # doctest: +SKIP

Formats (``FORMATS``): ``av2`` (Argoverse 2 sensor log folder; needs pyarrow), ``comma2k19``
(segment folder), ``commonroad`` (XML scenario). :func:`load` detects the format from the
path's contents. Everything is documented in docs/recordings.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..errors import unknown
from . import av2, comma2k19, commonroad
from .av2 import load_av2
from .base import (
    VEHICLE_CATEGORIES,
    EgoMotion,
    Recording,
    RecordingError,
    Track,
    dedupe_times,
    local_poly_derivatives,
    yaw_from_quaternion,
)
from .comma2k19 import load_comma2k19
from .commonroad import load_commonroad


@dataclass(frozen=True)
class Format:
    """A recording format: its name, what it reads, how to recognise it and the loader."""

    name: str
    description: str
    detect: Callable[[Path], bool]
    load: Callable[..., Recording]


FORMATS: dict[str, Format] = {
    "av2": Format("av2", "Argoverse 2 sensor log folder: annotations*.feather + city_SE3_egovehicle.feather",
                  av2.detect, load_av2),
    "comma2k19": Format("comma2k19", "comma2k19 segment folder: processed_log/ + global_pose/",
                        comma2k19.detect, load_comma2k19),
    "commonroad": Format("commonroad", "CommonRoad XML scenario (2018b, 2020a) with dynamic obstacles",
                         commonroad.detect, load_commonroad),
}


def detect_format(path: str | Path) -> str:
    """The name of the format *path* holds, judged from its contents (not its name alone)."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder")
    found = [name for name, fmt in FORMATS.items() if fmt.detect(path)]
    if len(found) != 1:
        what = "matches several formats: " + ", ".join(found) if found else "is not a recording this library reads"
        kinds = "; ".join(f"{f.name}: {f.description}" for f in FORMATS.values())
        raise RecordingError(f"{path}: {what} ({kinds})")
    return found[0]


def load(path: str | Path, format: str | None = None, **options) -> Recording:
    """Load a real recording into one :class:`Recording`, whatever its format.

    Parameters
    ----------
    path : str or Path
        An Argoverse 2 sensor-log folder, a comma2k19 segment folder or a CommonRoad XML file.
    format : str, optional
        A key of :data:`FORMATS` (``"av2"``, ``"comma2k19"``, ``"commonroad"``); detected from the
        path's contents when None.
    **options
        Passed to the format's loader (e.g. ``radar_max_gap`` for comma2k19).

    Returns
    -------
    Recording
        Times in seconds from the recording's origin, the ego's motion (if the format has one)
        and the target tracks, in the frame the format gives (``Recording.target_frame``).

    Raises
    ------
    RecordingError
        Naming the file (and field) when it cannot be read: missing, truncated, malformed or
        inconsistent. A loader never returns a partial recording.
    UnknownNameError
        For an unknown *format*.

    Examples
    --------
    >>> from egotrack.recordings import load
    >>> rec = load("../shared/data/commonroad-ngsim/USA_US101-4_1_T-1.xml")   # doctest: +SKIP
    >>> rec.format, rec.target_frame                                           # doctest: +SKIP
    ('commonroad', 'global')
    """
    if format is None:
        format = detect_format(path)
    elif format not in FORMATS:
        raise unknown("recording format", format, list(FORMATS))
    return FORMATS[format].load(path, **options)


__all__ = [
    "FORMATS", "VEHICLE_CATEGORIES", "EgoMotion", "Format", "Recording", "RecordingError", "Track", "dedupe_times",
    "detect_format", "load", "load_av2", "load_comma2k19", "load_commonroad", "local_poly_derivatives",
    "yaw_from_quaternion",
]
