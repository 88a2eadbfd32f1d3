"""On-disk cache of derived expressions and generated code, keyed by model definition.

The folder is ``$EGOTRACK_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/egotrack`` or
``~/.cache/egotrack``. Entries are plain text files written atomically (write to a temporary
file, then rename), so concurrent processes never read half an entry. Set
``EGOTRACK_CACHE_DIR`` to an empty string to disable the disk cache.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def cache_dir() -> Path | None:
    """The cache folder, or None when caching is disabled."""
    env = os.environ.get("EGOTRACK_CACHE_DIR")
    if env is not None:
        return Path(env) if env else None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "egotrack"


def cached_text(key: str, suffix: str, build: Callable[[], str]) -> str:
    """Return the cached text for *key*, building and storing it on a miss."""
    folder = cache_dir()
    path = folder / f"{key}{suffix}" if folder is not None else None
    if path is not None and path.is_file():
        return path.read_text(encoding="utf-8")
    text = build()
    if path is not None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=suffix)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only cache folder only costs speed
    return text
