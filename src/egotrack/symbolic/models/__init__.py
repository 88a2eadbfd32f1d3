"""Global vehicle models (eq_target_vector_field) and their registry."""

from __future__ import annotations

from ...errors import unknown
from .base import KINEMATIC_NAMES, GlobalModel, Kinematics, Layout, is_angle_name, lie_series_solution
from .cartesian import WHITE_NOISE_ACCELERATION, WHITE_NOISE_JERK, cartesian_chain
from .ctra import CTRA, CTRV, closed_form_displacement, ctra_to_cartesian

MODELS: dict[str, GlobalModel] = {m.name: m for m in (WHITE_NOISE_JERK, WHITE_NOISE_ACCELERATION, CTRA, CTRV)}


def get_model(name: str | GlobalModel) -> GlobalModel:
    """Return the registered model called *name* (a GlobalModel passes through)."""
    if isinstance(name, GlobalModel):
        return name
    try:
        return MODELS[name]
    except (KeyError, TypeError):
        raise unknown("vehicle model", name, list(MODELS)) from None


__all__ = [
    "CTRA", "CTRV", "KINEMATIC_NAMES", "MODELS", "WHITE_NOISE_ACCELERATION", "WHITE_NOISE_JERK",
    "GlobalModel", "Kinematics", "Layout", "cartesian_chain", "closed_form_displacement",
    "ctra_to_cartesian", "get_model", "is_angle_name", "lie_series_solution",
]
