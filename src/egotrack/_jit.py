"""How the package's compiled functions are compiled and kept: ``numba.njit(cache=True)``, numba
writing the machine code beside the source in ``__pycache__`` (or in its user-wide cache
folder), or, where neither is writable (numba raises RuntimeError), for this process only.

numba loads what it finds there with ``pickle`` and no check of its own: a garbage index raises
on every run (at import, for a function compiled when its module is imported), and an object
file edited so that it still unpickles runs with wrong numbers. And it keys the files on the
function's own source file only, so a compiled function that calls or inlines one from another
file (the angle wrap of :mod:`egotrack._wrap`) keeps the old machine code after that file alone
changes. So every function compiled here has its cache guarded (:class:`_CacheGuard`): the
SHA-256 of its index and object files, and of its source files (its own and those of the
compiled functions it refers to, transitively, each as imported), with this module's text and
the compile options, is recorded whenever numba saves, and checked before numba loads. Files
that do not match their record, or that numba cannot load, are removed with a
:class:`~egotrack.errors.KernelCacheWarning` and the function is compiled again;
files recorded for other source texts are removed without a warning. Files without a record
(written before records were kept) are loaded as numba would, and recorded then. A lock file
beside them keeps a process from checking while another saves (shared to check and load,
exclusive to save and record; where ``fcntl`` is missing, there is no lock).

numba's cache folder is held to the rule of egotrack's own (:mod:`egotrack.codegen.cache`): one
that belongs to another user, or that others can write (a shared ``NUMBA_CACHE_DIR``), is not
used, with a :class:`~egotrack.errors.CacheWarning`, unless ``EGOTRACK_CACHE_SHARED=1``; numba's
user-wide folder is used instead where it passes the same rule.

Both forms use ``error_model="numpy"`` unless told otherwise: :func:`cached_njit` compiles one
explicit signature now (and no other), :func:`cached_jit` is the lazy decorator (one compilation
per new argument types, on first call). With ``NUMBA_DISABLE_JIT=1`` both give the Python
function itself, as numba does.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import types
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import ClassVar

import numba
from numba.core.caching import CompileResultCacheImpl, FunctionCache, NullCache, UserWideCacheLocator
from numba.core.dispatcher import Dispatcher

from ._files import SHARED_ENV, folder_problems, replace_atomically, sha256_of
from .errors import CacheWarning, KernelCacheWarning

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no lock
    fcntl = None


def cached_jit(fn: Callable | None = None, **options):
    """``numba.njit(cache=True, error_model="numpy", **options)`` of *fn*, its disk cache guarded
    (:class:`_CacheGuard`); usable as ``@cached_jit`` or ``@cached_jit(inline="always")``.

    Parameters
    ----------
    fn : callable, optional
        The Python function (None: return the decorator).
    **options
        numba.njit's options (``cache=False``: compiled for this process only).

    Returns
    -------
    numba dispatcher
        Compiled on its first call for each new set of argument types (the Python function
        itself where numba's JIT is disabled).
    """
    if fn is None:
        return lambda f: cached_jit(f, **options)
    options.setdefault("error_model", "numpy")
    if not options.pop("cache", True):
        return numba.njit(**options)(fn)
    try:
        dispatcher = numba.njit(cache=True, **options)(fn)
    except RuntimeError:  # no writable place for numba's cache: this process only
        return numba.njit(**options)(fn)
    if not isinstance(dispatcher, Dispatcher):  # NUMBA_DISABLE_JIT: the function itself
        return dispatcher
    if not _trusted_folder(Path(dispatcher._cache.cache_path)):
        # what others can write there would be run: numba's user-wide folder, else this process only
        dispatcher._cache = _user_wide_cache(fn)
    if not isinstance(dispatcher._cache, NullCache):
        _CacheGuard(dispatcher, f"{fn.__module__}.{fn.__qualname__}")
    return dispatcher


def cached_njit(signature, fn: Callable, **options):
    """*fn* compiled now for *signature* alone (as ``numba.njit(signature, ...)`` does), from
    its guarded disk cache where it is there (:func:`cached_jit`)."""
    dispatcher = cached_jit(fn, **options)
    if isinstance(dispatcher, Dispatcher):
        dispatcher.compile(signature)
        dispatcher.disable_compile()
    return dispatcher


class _UserWideImpl(CompileResultCacheImpl):
    _locator_classes: ClassVar[list] = [UserWideCacheLocator]


class _UserWideCache(FunctionCache):
    """numba's function cache in its user-wide folder only (``~/.cache/numba`` or the like)."""

    _impl_class = _UserWideImpl


def _user_wide_cache(fn: Callable):
    """A cache of *fn* in numba's user-wide folder where that can be had and trusted, else none."""
    try:
        cache = _UserWideCache(fn)
    except RuntimeError:  # no such folder can be made
        return NullCache()
    return cache if _trusted_folder(Path(cache.cache_path)) else NullCache()


_REFUSED: set[Path] = set()


def _trusted_folder(folder: Path) -> bool:
    """Whether numba's cache folder *folder* may hold code this process runs: the rule of
    egotrack's own cache folder (:func:`egotrack._files.folder_problems`); a refused folder is
    said once per process, with a CacheWarning."""
    try:
        problems = folder_problems(folder)
    except OSError as exc:
        problems = [f"it cannot be inspected ({exc})"]
    if problems and folder not in _REFUSED:
        _REFUSED.add(folder)
        warnings.warn(CacheWarning(f"numba cache folder {folder}: not used because {' and '.join(problems)} "
                                   "(whatever is cached there would be run); numba's user-wide folder is used where it "
                                   "can be trusted, else nothing is cached. Use a private folder (chmod go-w, or "
                                   f"NUMBA_CACHE_DIR), or set {SHARED_ENV}=1 to accept it"), stacklevel=4)
    return not problems


def _sha256(path: Path) -> str | None:
    try:
        return sha256_of(path)
    except OSError:  # removed meanwhile (by another process): not there to check
        return None


def _code_names(code: types.CodeType) -> Iterator[str]:
    """The global names *code* and the code nested in it (comprehensions, closures) refer to."""
    yield from code.co_names
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            yield from _code_names(const)


def compiled_dependencies(fn: Callable) -> list[Dispatcher]:
    """The numba-compiled functions *fn*'s code refers to by global name (called or inlined),
    transitively: their machine code is part of *fn*'s."""
    seen: dict[Callable, None] = {fn: None}
    found: list[Dispatcher] = []
    todo = [fn]
    while todo:
        f = todo.pop()
        for name in _code_names(f.__code__):
            value = f.__globals__.get(name)
            if isinstance(value, Dispatcher) and value.py_func not in seen:
                seen[value.py_func] = None
                found.append(value)
                todo.append(value.py_func)
    return found


#: Seconds a process waits for another's lock on a function's files before going on without it.
LOCK_WAIT_S = 30.0
#: The lock files' descriptors this process holds now: closed in a forked child (which would
#: otherwise hold the lock for its whole life, the descriptor shared with the parent's).
_HELD: set[int] = set()


def _acquire(path: Path, exclusive: bool, label: str) -> int | None:
    """The descriptor of *path* locked (shared or exclusive), or None."""
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:
        return None
    mode = (fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB
    deadline, pause = time.monotonic() + LOCK_WAIT_S, 0.001
    while True:
        try:
            fcntl.flock(fd, mode)
        except BlockingIOError:
            if time.monotonic() > deadline:
                os.close(fd)
                warnings.warn(KernelCacheWarning(f"numba cache of {label}: its lock {path} is still held after "
                                                 f"{LOCK_WAIT_S:.0f} s; going on without it"), stacklevel=6)
                return None
            time.sleep(pause)
            pause = min(2 * pause, 0.05)
            continue
        except OSError:  # no locks on this file system
            os.close(fd)
            return None
        _HELD.add(fd)
        return fd


def _close_held_in_child() -> None:
    for fd in list(_HELD):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_held_in_child)


#: This module's text, as imported: a change to how functions are compiled compiles them again.
_THIS_MODULE = _sha256(Path(__file__)) or ""


class _CacheGuard:
    """Checks one function's numba cache files against the hashes recorded when they were
    written: installed on its dispatcher's ``numba.core.caching.FunctionCache`` in place of the
    cache's ``load_overload``, ``save_overload`` and ``flush`` (numba calls the first two once per
    new signature: to load before compiling, to save after; ``flush`` on a recompile)."""

    def __init__(self, dispatcher: Dispatcher, label: str):
        cache = dispatcher._cache
        self.label = label
        self.py_func = dispatcher.py_func
        self.options = dict(dispatcher.targetoptions)
        #: The source file's hash now, as its module is imported: the text whose bytecode numba
        #: compiles, even if the file changes before the first call.
        self.source_hash = _sha256(Path(self.py_func.__code__.co_filename))
        dispatcher._egotrack_guard = self
        self.folder = Path(cache.cache_path)
        self.base = cache._impl.filename_base  # numba's "<file stem>.<function>-<line>.py<version>"
        self.record = self.folder / f"{self.base}.sha256"
        self.lock_path = self.folder / f"{self.base}.lock"
        self._load, self._save, self._flush = cache.load_overload, cache.save_overload, cache.flush
        cache.load_overload, cache.save_overload, cache.flush = self.load_overload, self.save_overload, self.flush

    def files(self) -> list[Path]:
        """The function's index and object files (numba's temporary ``.tmp.*`` files excluded)."""
        index = self.folder / f"{self.base}.nbi"
        return ([index] if index.exists() else []) + sorted(self.folder.glob(f"{self.base}.*.nbc"))

    def hashes(self) -> dict[str, str]:
        return {p.name: h for p in self.files() if (h := _sha256(p)) is not None}

    def sources(self) -> list[str]:
        """What the machine code depends on besides its own bytecode: the hash of its source file
        and of those of its :func:`compiled_dependencies` (each as its module was imported; a
        dependency without a guard, as it is now), by content only (a moved or symlinked
        checkout is the same), then this module's own text and the compile options (numba's
        index key has neither)."""
        hashes = {self.source_hash or ""}
        for dep in compiled_dependencies(self.py_func):
            guard = getattr(dep, "_egotrack_guard", None)
            hashes.add((guard.source_hash if guard is not None else _sha256(Path(dep.py_func.__code__.co_filename)))
                       or "")
        return [*sorted(hashes), _THIS_MODULE, repr(sorted(self.options.items()))]

    def recorded(self) -> dict | None:
        try:
            record = json.loads(self.record.read_text(encoding="utf-8"))
        except (OSError, ValueError):  # none yet, or unreadable: recorded afresh
            return None
        return record if isinstance(record, dict) else None

    def write_record(self) -> None:
        """The sources' and the files' hashes now, written atomically; where that fails, the old
        record is removed (it would no longer match), which only costs the check next time."""
        try:
            replace_atomically(self.record, json.dumps({"sources": self.sources(), "files": self.hashes()},
                                                       sort_keys=True))
        except OSError:
            with contextlib.suppress(OSError):
                self.record.unlink()

    @contextlib.contextmanager
    def locked(self, exclusive: bool) -> Iterator[None]:
        """An advisory lock on the function's files; none where it cannot be had, or after
        :data:`LOCK_WAIT_S` (a holder stopped for good: a warning, and on without it)."""
        fd = _acquire(self.lock_path, exclusive, self.label) if fcntl is not None else None
        try:
            yield
        finally:
            if fd is not None:
                _HELD.discard(fd)
                os.close(fd)  # (releases the lock)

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
        with self.locked(exclusive=False):
            now = self.hashes()
            if not now:
                return None
            record = self.recorded()
            if record is not None and record.get("sources") != self.sources():
                self.purge(None)  # compiled from other texts of the sources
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
        with self.locked(exclusive=True):
            self._save(sig, data)
            self.write_record()

    def flush(self) -> None:
        with self.locked(exclusive=True):
            self._flush()
            self.write_record()


__all__ = ["cached_jit", "cached_njit"]
