"""Simulation: reference trajectories and a runner over any Executor."""

from .runner import map_tasks
from .scenarios import Trajectories, cartesian, generate

__all__ = ["Trajectories", "cartesian", "generate", "map_tasks"]
