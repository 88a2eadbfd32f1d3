"""On-disk cache of derived expressions and generated code, trusted only when an entry proves itself.

The folder is ``$EGOTRACK_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/egotrack`` or
``~/.cache/egotrack``; ``EGOTRACK_CACHE_DIR=""`` disables the disk cache. The rules
(docs/reliability.md):

* **Every entry proves itself.** An entry is one UTF-8 text file: a header line
  ``# egotrack-cache 1 name=<file name> generator=<fingerprint> sha256=<digest>`` and the body.
  The digest is SHA-256 over the name, the generator fingerprint and the body, so an edited,
  truncated, emptied, renamed or stale entry does not match. Such an entry is never used: it is
  rebuilt, with a :class:`CacheWarning` that names the file and what was wrong. A caller may also
  pass ``check`` (e.g. "it compiles and defines these names"); an entry that fails it is rebuilt
  the same way. The header is a Python comment, so a ``.py`` entry stays an importable module.
* **The generator is part of every key.** :func:`generator_fingerprint` hashes egotrack's version
  and the source text of every module that derives or generates code (``symbolic/``,
  ``codegen/``, ``compiled/``, ``sensors.py``, and in ``filters/`` the fused kernels, the global baseline, the
  perturbation noise and the state conversions), once per process;
  ``egotrack.symbolic.derive.DERIVATION_VERSION`` *is* this fingerprint, so every cache key that
  includes it changes whenever that code changes (no hand-bumped number).
* **Writes are atomic and leave nothing behind.** The body goes to a temporary file in the
  folder that is renamed over the entry; the temporary file is removed on every failure (a
  folder in the way of the entry's name, a full disk, a read-only folder). A failed store costs
  only speed, and says so with a :class:`CacheWarning`.
* **Only a private folder is trusted.** A cache folder that is writable by others, or by a group
  other than the user's private group (umask 002 systems), or that belongs to another user, is
  refused with :class:`CacheError` before anything in it is read, since whoever can write there
  could place code that egotrack runs. egotrack creates the folder with mode 0700. To use a
  shared folder anyway, set ``EGOTRACK_CACHE_SHARED=1`` (the hash then still catches
  corruption, but not a deliberate forgery: anyone who can write the folder can also write a
  matching header).

For other writers of cached files (the numba kernels of :mod:`egotrack.codegen.generate`):
:func:`cache_dir` applies the folder rule, :func:`write_verified` stores ``text`` under the same
header rules and :func:`read_verified` returns the body of a verified file or ``None`` (with a
:class:`CacheWarning` when the file exists but does not verify).

Every change of the generators (an upgrade, an edit) changes every key, so entries of earlier
generators are never read again; :func:`survey` counts them and :func:`prune` removes them
(``egotrack cache --prune``), with the numba files of the kernel modules it removes. Only files
with an egotrack-cache header of another generator are removed: nothing else in the folder.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from .._files import SHARED_ENV, folder_problems, replace_atomically
from ..errors import CacheWarning, EgotrackError

#: The parts of the package whose source text the generator fingerprint covers.
GENERATOR_SOURCES = ("symbolic", "codegen", "compiled", "sensors.py", "filters/global_baseline.py",
                     "filters/kernels.py", "filters/perturbation.py", "filters/conversion.py")
_MAGIC = "# egotrack-cache 1"
_PACKAGE = Path(__file__).resolve().parents[1]


class CacheError(EgotrackError, OSError):
    """The cache folder cannot be trusted (writable by others, or another user's)."""


@cache
def generator_fingerprint() -> str:
    """20 hex digits of SHA-256 over egotrack's version and the source of the code generators."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        try:
            ver = version("egotrack")
        except PackageNotFoundError:
            ver = "unknown"
    except ImportError:  # pragma: no cover - importlib.metadata is in every supported Python
        ver = "unknown"
    digest = hashlib.sha256(f"egotrack {ver}\n".encode())
    files: list[Path] = []
    for part in GENERATOR_SOURCES:
        path = _PACKAGE / part
        files += sorted(path.rglob("*.py")) if path.is_dir() else [path]
    for path in files:
        digest.update(path.relative_to(_PACKAGE).as_posix().encode() + b"\0")
        try:
            digest.update(path.read_bytes())
        except OSError:  # a file that cannot be read still changes the fingerprint
            digest.update(b"<unreadable>")
        digest.update(b"\0")
    return digest.hexdigest()[:20]


def _check_folder(folder: Path) -> None:
    """Refuse a folder that others can write or that belongs to someone else (POSIX only)."""
    try:
        problems = folder_problems(folder)
    except NotADirectoryError:
        raise CacheError(f"cache folder {folder}: exists and is not a folder; set EGOTRACK_CACHE_DIR to a folder "
                         "(or to an empty string to disable the cache)") from None
    except OSError as exc:
        raise CacheError(f"cache folder {folder}: cannot inspect it ({exc.strerror or exc})") from None
    if problems:
        raise CacheError(f"cache folder {folder}: refused because {' and '.join(problems)}; egotrack runs the code "
                         f"cached there. Use a private folder (chmod go-w {folder}, or set EGOTRACK_CACHE_DIR), or "
                         f"set {SHARED_ENV}=1 to accept it")


def cache_dir() -> Path | None:
    """The cache folder (checked: see the module docstring), or None when caching is disabled.

    Raises
    ------
    CacheError
        If the folder exists and is writable by group or others or owned by another user
        (unless ``EGOTRACK_CACHE_SHARED=1``)."""
    env = os.environ.get("EGOTRACK_CACHE_DIR")
    if env is not None:
        folder = Path(env) if env else None
    else:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = Path(base) / "egotrack"
    if folder is not None:
        _check_folder(folder)
    return folder


def _digest(name: str, generator: str, body: str) -> str:
    return hashlib.sha256(f"{name}\n{generator}\n".encode() + body.encode("utf-8")).hexdigest()


#: Lines that the verification header puts before a file's text (one): a numba-backend kernel
#: module's code is compiled as importing its file compiles it, line numbers included, which
#: numba's on-disk cache keys on.
HEADER_LINES = 1


def _header(name: str, body: str) -> str:
    gen = generator_fingerprint()
    return f"{_MAGIC} name={name} generator={gen} sha256={_digest(name, gen, body)}\n"


def _warn(message: str) -> None:
    warnings.warn(message, CacheWarning, stacklevel=3)


def _header_fields(head: str) -> dict[str, str] | None:
    """The ``key=value`` fields of an entry's header line, or None if it is no egotrack header."""
    if not head.startswith(_MAGIC + " "):
        return None
    return dict(f.partition("=")[::2] for f in head[len(_MAGIC) + 1:].split())


def _verify(path: Path, raw: bytes) -> tuple[str | None, str]:
    """(body, "") for a verified entry, else (None, what is wrong)."""
    if not raw:
        return None, "the entry is empty"
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        return None, "the entry is not UTF-8 text"
    head, newline, body = text.partition("\n")
    fields = _header_fields(head) if newline else None
    if fields is None:
        return None, "the entry has no egotrack-cache header (written by another version, or edited)"
    if fields.get("name") != path.name:
        return None, f"the entry is for {fields.get('name')!r}, not {path.name!r}"
    if fields.get("generator") != generator_fingerprint():
        return None, "the entry was written by another version of the code generators"
    if fields.get("sha256") != _digest(path.name, fields["generator"], body):
        return None, "the entry's content does not match its hash (edited, truncated or corrupted)"
    return body, ""


def read_verified(path: str | Path) -> str | None:
    """The body of the cache file *path* if it verifies; None if it is missing or does not verify
    (then with a :class:`CacheWarning` naming the file and the reason). The folder is not
    checked here: get it from :func:`cache_dir`."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        _warn(f"cache entry {path}: cannot be read ({exc.strerror or exc}); rebuilding it")
        return None
    body, problem = _verify(path, raw)
    if body is None:
        _warn(f"cache entry {path}: {problem}; not used, rebuilding it")
    return body


def write_verified(path: str | Path, text: str) -> bool:
    """Store *text* at *path* with its verification header, atomically; True when stored.

    The temporary file is removed whatever happens; a failure (e.g. a folder in the way of
    *path*, a read-only or full disk) gives a :class:`CacheWarning` and False: the cache only
    costs speed. The folder is created (mode 0700) if needed."""
    path = Path(path)
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        replace_atomically(path, _header(path.name, text) + text)
        return True
    except OSError as exc:
        _warn(f"cache entry {path}: cannot be stored ({exc.strerror or exc}); it is rebuilt in every process")
        return False


def cached_text(key: str, suffix: str, build: Callable[[], str],
                check: Callable[[str], object] | None = None) -> str:
    """The cached text for *key* (file ``<key><suffix>``), built and stored on a miss.

    An entry that does not verify, or for which ``check(text)`` raises, is rebuilt with a
    :class:`CacheWarning`; *check* is not applied to freshly built text (a failure there is a
    bug in *build* and propagates from the caller's own use of the text).

    Raises
    ------
    CacheError
        If the cache folder cannot be trusted (see :func:`cache_dir`)."""
    folder = cache_dir()
    path = folder / f"{key}{suffix}" if folder is not None else None
    if path is not None and not path.is_dir():  # a folder in the way: storing it warns below
        text = read_verified(path)
        if text is not None:
            try:
                if check is not None:
                    check(text)
                return text
            except Exception as exc:  # any failure to load means: rebuild
                _warn(f"cache entry {path}: verified but fails to load ({type(exc).__name__}: {exc}); "
                      "rebuilding it")
    text = build()
    if path is not None:
        write_verified(path, text)
    return text


# -- stale entries ----------------------------------------------------------------------------------

#: The file names of the numba backend's kernel modules begin with this
#: (``egotrack_kernels_<key>.py``, :mod:`egotrack.codegen.generate`).
KERNEL_MODULE_PREFIX = "egotrack_kernels_"
#: A leftover temporary file (``.tmp-*``, from a write that was killed) older than this is removed.
_TEMP_AGE_S = 3600.0


@dataclass(frozen=True)
class CacheSurvey:
    """What a cache folder holds: ``entries`` egotrack entries (``bytes`` in all, numba's files
    of the kernel modules included), of which ``stale`` were written by other generators and are
    never read again; ``stale_bytes`` counts them, numba files of kernel modules that are gone
    and old temporary files; ``removed`` files when :func:`prune` made it."""

    folder: Path | None
    entries: int = 0
    bytes: int = 0
    stale: int = 0
    stale_bytes: int = 0
    removed: int = 0


def _entry_generator(path: Path) -> str | None:
    """The generator fingerprint in the header of *path*, or None if it is no egotrack entry."""
    try:
        with open(path, "rb") as fh:
            head = fh.readline(1024).decode("utf-8", "replace")
    except OSError:
        return None
    fields = _header_fields(head.rstrip("\n"))
    return fields.get("generator") if fields is not None and fields.get("name") == path.name else None


def numba_files(module: Path) -> list[Path]:
    """numba's cache files of the module file *module*:
    ``__pycache__/<stem>.<function>-<line>.py<version>.nbi|nbc`` beside it."""
    pycache = module.parent / "__pycache__"
    return sorted(pycache.glob(f"{module.stem}.*")) if pycache.is_dir() else []


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def survey(folder: str | Path | None = None, *, remove: bool = False) -> CacheSurvey:
    """Count the egotrack entries of the cache folder (default :func:`cache_dir`) and those of
    other generators; with ``remove``, delete the stale ones (see :func:`prune`).

    Raises
    ------
    CacheError
        If the folder cannot be trusted (see :func:`cache_dir`)."""
    if folder is None:
        folder = cache_dir()
        if folder is None:
            return CacheSurvey(None)
    else:
        folder = Path(folder)
        _check_folder(folder)
    if not folder.is_dir():
        return CacheSurvey(folder)
    current = generator_fingerprint()
    entries = size = stale = stale_size = removed = 0
    stale_paths: list[Path] = []
    for path in sorted(folder.iterdir()):
        if _temporary(path):
            if _abandoned(path):
                stale_paths.append(path)
                stale_size += _size(path)
            continue
        gen = _entry_generator(path) if path.is_file() else None
        if gen is None:
            continue  # not ours: never touched
        files = [path, *(numba_files(path) if path.name.startswith(KERNEL_MODULE_PREFIX) else [])]
        nbytes = sum(_size(f) for f in files)
        entries += 1
        size += nbytes
        if gen != current:
            stale += 1
            stale_size += nbytes
            stale_paths += files
    pycache = folder / "__pycache__"
    if pycache.is_dir():  # numba files of kernel modules that are gone (removed by hand, say)
        for path in sorted(pycache.glob(f"{KERNEL_MODULE_PREFIX}*")):
            if not (folder / (path.name.split(".", 1)[0] + ".py")).exists():
                stale_paths.append(path)
                stale_size += _size(path)
        for path in sorted(pycache.glob(".tmp-*")):  # the numba guard's records of killed writes
            if _temporary(path) and _abandoned(path):
                stale_paths.append(path)
                stale_size += _size(path)
    if remove:
        for path in stale_paths:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
                removed += 1
    return CacheSurvey(folder, entries, size, stale, stale_size, removed)


def _temporary(path: Path) -> bool:
    """Whether *path* is a temporary file of :func:`egotrack._files.replace_atomically`."""
    return path.name.startswith(".tmp-") and path.is_file()


def _abandoned(path: Path) -> bool:
    """Whether a temporary file is old enough (:data:`_TEMP_AGE_S`) to belong to a killed write
    (one that a finishing write renamed away meanwhile is not)."""
    try:
        return time.time() - path.stat().st_mtime > _TEMP_AGE_S
    except FileNotFoundError:
        return False


def prune(folder: str | Path | None = None) -> CacheSurvey:
    """Remove the entries of the cache folder (default :func:`cache_dir`) that other generators
    wrote (an earlier egotrack, an edited one), the numba files of the kernel modules among them
    (and of kernel modules that are gone) and temporary files of killed writes older than an hour;
    no other file is touched.

    Returns
    -------
    CacheSurvey
        The folder as it was, and how many files were removed.

    Raises
    ------
    CacheError
        If the folder cannot be trusted (see :func:`cache_dir`)."""
    return survey(folder, remove=True)
