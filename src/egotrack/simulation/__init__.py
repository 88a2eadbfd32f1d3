"""Simulation: reference trajectories of the study's scenarios."""

from .scenarios import Trajectories, cartesian, generate

__all__ = ["Trajectories", "cartesian", "generate"]
