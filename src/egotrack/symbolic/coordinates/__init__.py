"""Coordinate maps m (eq_general_relative_state) and their registry."""

from __future__ import annotations

from ...errors import unknown
from .base import CoordinateMap, FunctionMap, rotation
from .mixed import Mixed, MixedCTRA
from .pure_relative import PureRelative

COORDINATE_MAPS: dict[str, CoordinateMap] = {f.name: f for f in (PureRelative(), Mixed(), MixedCTRA())}


def get_coordinate_map(name: str | CoordinateMap) -> CoordinateMap:
    """Return the registered coordinate map called *name* (a CoordinateMap passes through)."""
    if isinstance(name, CoordinateMap):
        return name
    try:
        return COORDINATE_MAPS[name]
    except (KeyError, TypeError):
        raise unknown("coordinate map", name, list(COORDINATE_MAPS)) from None


__all__ = [
    "COORDINATE_MAPS", "CoordinateMap", "FunctionMap", "Mixed", "MixedCTRA", "PureRelative", "get_coordinate_map",
    "rotation",
]
