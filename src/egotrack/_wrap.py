"""One angle wrapped to (-pi, pi], compiled (numba) for the hand-written compiled loops: the
formula of :func:`egotrack.geometry.wrap_angle`, so that both give the same bits."""

from __future__ import annotations

import math

from ._jit import cached_jit


@cached_jit(inline="always")
def wrap(a):  # pragma: no cover - compiled
    """*a* (rad) wrapped to (-pi, pi], as :func:`egotrack.geometry.wrap_angle`."""
    return math.pi - (math.pi - a) % (2 * math.pi)
