"""How the package's compiled functions are compiled and kept: ``numba.njit(cache=True)``, numba
writing the machine code beside the source in ``__pycache__`` (or in its user-wide cache
folder), or, where neither is writable (numba raises RuntimeError), for this process only.

numba loads what it finds there without a check: a garbage index raises on every run (at import,
for a function compiled when its module is imported), and an object file edited so that it still
unpickles runs with wrong numbers. So every function compiled here has its cache guarded
(:class:`_CacheGuard`): the SHA-256 of its index and object files, and of its source file, is
recorded whenever numba saves them, and checked before numba loads them. Files that do not match
their record, or that numba cannot load, are removed with a
:class:`~egotrack.errors.KernelCacheWarning` and the function is compiled again; files
recorded for another text of the source are removed without a warning (numba would compile
again itself, unless the new text had the old one's size and modification time, which is all
numba compares). Files without a record (written before records were kept) are loaded as numba
would, and recorded then.

Both forms use ``error_model="numpy"`` unless told otherwise: :func:`cached_njit` compiles one
explicit signature now (and no other), :func:`cached_jit` is the lazy decorator (one compilation
per new argument types, on first call).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numba

from ._files import replace_atomically
from .errors import KernelCacheWarning


def cached_jit(fn: Callable | None = None, **options):
    """``numba.njit(cache=True, error_model="numpy", **options)`` of *fn*, its disk cache guarded
    (:class:`_CacheGuard`); usable as ``@cached_jit`` or ``@cached_jit(inline="always")``.

    Parameters
    ----------
    fn : callable, optional
        The Python function (None: return the decorator).
    **options
        numba.njit's options (``cache`` is always True where numba can cache).

    Returns
    -------
    numba dispatcher
        Compiled on its first call for each new set of argument types.
    """
    if fn is None:
        return lambda f: cached_jit(f, **options)
    options.setdefault("error_model", "numpy")
    try:
        dispatcher = numba.njit(cache=True, **options)(fn)
    except RuntimeError:  # no writable place for numba's cache: this process only
        return numba.njit(**options)(fn)
    _CacheGuard(dispatcher._cache, f"{fn.__module__}.{fn.__qualname__}", Path(fn.__code__.co_filename))
    return dispatcher


def cached_njit(signature, fn: Callable, **options):
    """*fn* compiled now for *signature* alone (as ``numba.njit(signature, ...)`` does), from
    its guarded disk cache where it is there (:func:`cached_jit`)."""
    dispatcher = cached_jit(fn, **options)
    dispatcher.compile(signature)
    dispatcher.disable_compile()
    return dispatcher


def _sha256(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:  # removed meanwhile (by another process): not there to check
        return None


class _CacheGuard:
    """Checks one function's numba cache files against the hashes recorded when they were
    written: installed on its ``numba.core.caching.FunctionCache`` in place of the cache's
    ``load_overload`` and ``save_overload`` (numba calls them once per new signature: to load
    before compiling, to save after)."""

    def __init__(self, cache, label: str, source: Path):
        self.label = label
        self.source = source
        self.folder = Path(cache.cache_path)
        self.base = cache._impl.filename_base  # numba's "<file stem>.<function>-<line>.py<version>"
        self.record = self.folder / f"{self.base}.sha256"
        self._load, self._save = cache.load_overload, cache.save_overload
        cache.load_overload, cache.save_overload = self.load_overload, self.save_overload

    def files(self) -> list[Path]:
        """The function's index and object files (numba's temporary ``.tmp.*`` files excluded)."""
        index = self.folder / f"{self.base}.nbi"
        return ([index] if index.exists() else []) + sorted(self.folder.glob(f"{self.base}.*.nbc"))

    def hashes(self) -> dict[str, str]:
        return {p.name: h for p in self.files() if (h := _sha256(p)) is not None}

    def recorded(self) -> dict | None:
        try:
            record = json.loads(self.record.read_text(encoding="utf-8"))
        except (OSError, ValueError):  # none yet, or unreadable: recorded afresh
            return None
        return record if isinstance(record, dict) else None

    def write_record(self) -> None:
        """The source's and the files' hashes now, written atomically (a failure only costs the
        check next time)."""
        with contextlib.suppress(OSError):
            replace_atomically(self.record, json.dumps({"source": _sha256(self.source), "files": self.hashes()},
                                                       sort_keys=True))

    def purge(self, why: str | None) -> None:
        """Remove the files and their record; *why* is said in a warning (None: silently)."""
        removed = 0
        for p in [*self.files(), self.record]:
            with contextlib.suppress(OSError):
                p.unlink()
                removed += 1
        if why is not None:
            warnings.warn(KernelCacheWarning(f"numba cache of {self.label} {why}; removed {removed} file(s), "
                                             "compiling again"), stacklevel=6)

    def load_overload(self, sig, target_context):
        """numba's load, after the files are checked: None (compile) where they are not there,
        not as recorded, or cannot be loaded."""
        now = self.hashes()
        if not now:
            return None
        record = self.recorded()
        if record is not None and record.get("source") != _sha256(self.source):
            self.purge(None)  # compiled from another text of the source
            return None
        if record is not None and record.get("files") != now:
            self.purge("does not match the hashes recorded when it was written (edited or corrupted)")
            return None
        try:
            loaded = self._load(sig, target_context)
        except Exception as exc:  # garbage in the index or an object file: numba's own errors vary
            self.purge(f"could not be loaded ({type(exc).__name__}: {exc})")
            return None
        if record is None:
            self.write_record()
        return loaded

    def save_overload(self, sig, data) -> None:
        self._save(sig, data)
        self.write_record()


__all__ = ["cached_jit", "cached_njit"]
