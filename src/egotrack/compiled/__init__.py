"""Compiled models: the numeric objects the filters consume, built from the symbolic layer."""

from .global_model import GlobalTransition
from .relative import RelativeModel, relative_model

__all__ = ["GlobalTransition", "RelativeModel", "relative_model"]
