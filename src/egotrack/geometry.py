"""Planar geometry shared by every module: angle wrapping, rotations, ego-frame transforms.

Conventions (the paper's, app_rotations):

* angles are radians, counter-clockwise; :func:`wrap_angle` maps them to (-pi, pi], the one
  convention of egotrack (filters, metrics, sensors and recordings all use it);
* the ego frame has x forward and y left of the ego's reference point; a position p over ground
  is ``r(psi) (p - p_ego)`` in it, with ``r(theta) = [[cos, sin], [-sin, cos]]``
  (eq_2d_rotation, :func:`rotation`).

All functions are NumPy-vectorised over any leading axes; the symbolic rotation used by the
derivation is :func:`egotrack.symbolic.coordinates.rotation`.
"""

from __future__ import annotations

import functools

import numpy as np


def wrap_angle(angle):
    """Angles wrapped to (-pi, pi].

    Parameters
    ----------
    angle : float or array_like
        Angles in radians, any shape.

    Returns
    -------
    numpy.ndarray or float
        The same angles in (-pi, pi]; ``pi`` stays ``pi`` and ``-pi`` becomes ``pi``.

    Examples
    --------
    >>> import numpy as np
    >>> from egotrack.geometry import wrap_angle
    >>> float(wrap_angle(3 * np.pi / 2))
    -1.5707963267948966
    """
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2 * np.pi)


@functools.cache
def angle_mask(n: int, angle_indices: tuple[int, ...]) -> np.ndarray:
    """(n,) bool, read-only, made once per layout: True at the angle components."""
    mask = np.zeros(n, dtype=bool)
    mask[list(angle_indices)] = True
    mask.setflags(write=False)
    return mask


def rotation(theta) -> np.ndarray:
    """The rotation r(theta) of eq_2d_rotation: global axes into axes at heading theta.

    Parameters
    ----------
    theta : float or array_like
        Headings in radians, shape ``(...)``.

    Returns
    -------
    numpy.ndarray
        Shape ``(..., 2, 2)``: ``[[cos theta, sin theta], [-sin theta, cos theta]]``.
    """
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)], axis=-2)


def global_to_ego(x, y, ego_x, ego_y, ego_yaw) -> tuple[np.ndarray, np.ndarray]:
    """Positions over ground into the ego frame: ``r(yaw) (p - p_ego)``.

    Parameters
    ----------
    x, y : array_like
        Positions over ground (m); any shapes that broadcast with the ego's.
    ego_x, ego_y, ego_yaw : array_like
        The ego's position (m) and heading (rad) over ground.

    Returns
    -------
    tuple of numpy.ndarray
        ``(x_ego, y_ego)``: forward and left of the ego (m).

    Examples
    --------
    >>> import numpy as np
    >>> from egotrack.geometry import global_to_ego
    >>> [round(float(v), 12) for v in global_to_ego(0.0, 5.0, 0.0, 0.0, np.pi / 2)]
    [5.0, 0.0]
    """
    dx = np.asarray(x, dtype=float) - ego_x
    dy = np.asarray(y, dtype=float) - ego_y
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    return c * dx + s * dy, -s * dx + c * dy


def ego_to_global(x, y, ego_x, ego_y, ego_yaw) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame positions over ground: ``p_ego + r(yaw)^T p``, the inverse of :func:`global_to_ego`.

    Parameters
    ----------
    x, y : array_like
        Positions forward and left of the ego (m).
    ego_x, ego_y, ego_yaw : array_like
        The ego's position (m) and heading (rad) over ground.

    Returns
    -------
    tuple of numpy.ndarray
        ``(x_global, y_global)`` (m).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    return ego_x + c * x - s * y, ego_y + s * x + c * y


__all__ = ["angle_mask", "ego_to_global", "global_to_ego", "rotation", "wrap_angle"]
