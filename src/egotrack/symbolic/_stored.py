"""The definition texts of the built-in models and coordinate maps, kept in the cache folder.

A definition (:meth:`GlobalModel.definition`, :meth:`CoordinateMap.definition`) is the canonical
text that every derivation and kernel cache key hashes; making it prints the model's field, its
closed-form solution and kinematics with SymPy, some 0.25 s of every process that loads the
study's kernels from a warm cache (each worker of a study: measured on the paper's models). For
the models and maps egotrack defines, the text depends only on egotrack's symbolic code (it is in
the generator fingerprint, which names the entry) and on SymPy's version (also in the name), so it
is made once and read back, verified, as every cache entry is (:mod:`egotrack.codegen.cache`). A
model or map made by the user, or a built-in one altered (another object), is always printed.
"""

from __future__ import annotations

import re
from collections.abc import Callable

import sympy as sp

from ..codegen.cache import cached_text, generator_fingerprint


def stored_definition(name: str, make: Callable[[], str]) -> str:
    """The definition *name* (a built-in model's or map's, e.g. ``"model-ctra"``) from the cache
    folder, made by *make* and stored on a miss (or where there is no cache folder, made)."""
    version = re.sub(r"[^0-9A-Za-z.]", "_", sp.__version__)
    return cached_text(f"definition-{generator_fingerprint()}-sympy{version}-{name}", ".txt", make)


__all__ = ["stored_definition"]
