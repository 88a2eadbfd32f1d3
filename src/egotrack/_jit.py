"""How the package's hand-written compiled functions with an explicit signature are compiled:
``numba.njit(signature, cache=True, error_model="numpy")``, numba keeping the machine code beside
the source in ``__pycache__`` or in its user-wide cache folder, or, where neither is writable
(numba raises RuntimeError), compiled for this process only."""

from __future__ import annotations

from collections.abc import Callable

import numba


def cached_njit(signature, fn: Callable) -> Callable:
    """*fn* compiled for *signature* (error_model="numpy"), cached on disk where numba can."""
    try:
        return numba.njit(signature, cache=True, error_model="numpy")(fn)
    except RuntimeError:  # no writable place for numba's cache
        return numba.njit(signature, error_model="numpy")(fn)
