"""The tracker's output as a tidy table, in the ego frame and optionally the recording's global frame.

:func:`tracks_table` has one row per (scan, confirmed track): ``scan``, ``t``, ``track_id``,
the state components by name and the covariance's upper triangle ``cov_<a>_<b>`` — what a
benchmark evaluator reads (Parquet or CSV, written by the experiments layer).

:func:`global_positions` adds the position over ground: with the ego pose (x_e, y_e, ψ) in the
global frame, ``p_g = p_e + r(ψ)ᵀ p`` (:func:`egotrack.geometry.ego_to_global`) and, to first
order, ``cov(p_g) = r(ψ)ᵀ P_pp r(ψ) + J P_pose Jᵀ`` with ``J = [I₂ | ∂(r(ψ)ᵀ p)/∂ψ]`` and
P_pose the pose's covariance: the ego pose's uncertainty is added (the relative estimate and the
pose are taken as independent — the relative filter never sees the pose).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import InputError
from ..geometry import ego_to_global


def tracks_table(results: Sequence, state_names: Sequence[str]) -> dict[str, np.ndarray]:
    """Columns (name -> (R,) array) of every confirmed track at every scan.

    Parameters
    ----------
    results : sequence of ScanResult
        :meth:`egotrack.tracking.Tracker.run`'s output.
    state_names : sequence of str
        The filter state's component names (e.g. ``RelativeModel.state_names``).

    Returns
    -------
    dict
        ``scan``, ``t``, ``track_id``, one column per state component, ``cov_<a>_<b>`` for a <= b.
    """
    names = list(state_names)
    n = len(names)
    counts = np.array([r.ids.size for r in results], dtype=np.int64)
    x = np.concatenate([r.x for r in results]) if results else np.zeros((0, n))
    P = np.concatenate([r.P for r in results]) if results else np.zeros((0, n, n))
    if x.shape[1:] != (n,):
        raise InputError(f"state_names: {n} names for states with {x.shape[1]} components")
    out = {"scan": np.repeat(np.arange(len(results)), counts),
           "t": np.repeat(np.array([r.t for r in results], dtype=float), counts),
           "track_id": np.concatenate([r.ids for r in results]) if results else np.zeros(0, dtype=np.int64)}
    for i, a in enumerate(names):
        out[a] = x[:, i]
    for i, a in enumerate(names):
        for j in range(i, n):
            out[f"cov_{a}_{names[j]}"] = P[:, i, j]
    return out


def global_positions(p_rel: np.ndarray, P_rel: np.ndarray, pose: np.ndarray,
                     P_pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positions over ground (R, 2) and their covariance (R, 2, 2) (module docstring).

    Parameters
    ----------
    p_rel : numpy.ndarray, shape (R, 2)
        Relative positions (ego axes, m).
    P_rel : numpy.ndarray, shape (R, 2, 2)
        Their covariance.
    pose : numpy.ndarray, shape (R, 3)
        The ego pose (x, y, ψ) over ground at each row's time.
    P_pose : numpy.ndarray, shape (R, 3, 3) or (3, 3), optional
        The pose's covariance (default: none).
    """
    p_rel, pose = np.asarray(p_rel, dtype=float), np.asarray(pose, dtype=float)
    if p_rel.ndim != 2 or p_rel.shape[1] != 2 or pose.shape != (p_rel.shape[0], 3):
        raise InputError(f"p_rel, pose: expected (R, 2) and (R, 3), got {p_rel.shape} and {pose.shape}")
    psi = pose[:, 2]
    gx, gy = ego_to_global(p_rel[:, 0], p_rel[:, 1], pose[:, 0], pose[:, 1], psi)
    c, s = np.cos(psi), np.sin(psi)
    Rt = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # r(ψ)ᵀ
    cov = Rt @ np.asarray(P_rel, dtype=float) @ np.swapaxes(Rt, 1, 2)
    if P_pose is not None:
        x, y = p_rel[:, 0], p_rel[:, 1]
        J = np.zeros((p_rel.shape[0], 2, 3))
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, 0, 2] = -s * x - c * y
        J[:, 1, 2] = c * x - s * y
        cov = cov + J @ np.broadcast_to(P_pose, (p_rel.shape[0], 3, 3)) @ np.swapaxes(J, 1, 2)
    return np.column_stack([gx, gy]), cov


__all__ = ["global_positions", "tracks_table"]
