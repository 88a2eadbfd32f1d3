"""Files replaced whole: what the on-disk caches (:mod:`egotrack.codegen.cache`, and the records
of numba's files in :mod:`egotrack._jit`) write, so that a reader never sees part of a file."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def replace_atomically(path: Path, text: str) -> None:
    """*text* written to *path* through a temporary file in its folder and ``os.replace``, so
    that a reader sees the old file or the new one, never a part; the temporary file is removed
    whatever happens, and an OSError (no folder, a read-only or full disk) is the caller's."""
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=path.suffix)
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
        tmp = None
    finally:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


__all__ = ["replace_atomically"]
