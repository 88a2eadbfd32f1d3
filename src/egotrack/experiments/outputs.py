"""Publishing an experiment's output files: the folder is checked before any work, and a run's
files appear as a whole set or not at all (docs/reliability.md).

Several commands may share one output folder (``reproduce`` and ``observability`` both default to
``egotrack-results/``), so a run cannot swap the whole folder. Instead every *family* of outputs
(``reproduce``, ``observability``, ``evaluate``, ``sweep``) keeps a manifest,
``<family>-manifest.json``, written last, that lists its files with their SHA-256; readers trust
a set only when its manifest says ``"complete": true`` and the hashes match (:func:`published`).
:func:`write_atomically` publishes like this:

1. the files are written into a fresh hidden folder ``.partial-<family>-<pid>-*`` inside the
   output folder (a folder left by a writer that has ended, killed while it wrote, is removed by
   the next run that writes into that output folder); every name is checked to be one plain file
   name, and every target name not to be blocked (a folder in the way) nor to belong to another
   family's set, before anything in the output folder changes;
2. the manifest is replaced by one that says ``"complete": false`` and lists the old and the new
   names, then each file is moved into place, the old one moved aside first; the files of the
   previous set of the family that this run does not write (old figures after
   ``--no-figures``) are moved aside too;
3. the manifest is replaced by the complete one, and what was moved aside is deleted.

An error or an interrupt (Ctrl-C) during step 2 moves everything back: the folder holds the old
set and its manifest again. Only a hard kill or a power cut in step 2 can leave a mixed set, and
that set's manifest then says it is incomplete; the family's next run removes what is left of it.
"""

from __future__ import annotations

import fnmatch
import json
import math
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .._files import sha256_of
from ..errors import EgotrackError

try:
    import fcntl
except ImportError:  # not POSIX: no folder is taken for an orphan
    fcntl = None

MANIFEST_SUFFIX = "-manifest.json"
_MAX_NAME = 100


class OutputError(EgotrackError, OSError):
    """The output folder cannot be created or written, or a run's files cannot be published."""


def safe_name(text: object, fallback: str = "recording") -> str:
    """One safe path component made of *text* (e.g. a recording's name for a default folder).

    Every run of characters other than letters, digits, ``_``, ``-`` and ``.`` becomes ``_``
    (``/``, ``\\``, NUL, spaces, ...); leading and trailing dots and underscores are stripped, so
    the result is never ``.``, ``..`` or hidden; an empty result is *fallback*. At most 100
    characters.

    >>> from egotrack.experiments.outputs import safe_name
    >>> safe_name("../../etc"), safe_name(".."), safe_name("route/segment 40")
    ('etc', 'recording', 'route_segment_40')
    """
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(text)).strip("._")[:_MAX_NAME].strip("._")
    return name or fallback


def json_text(data: Any) -> str:
    """*data* as JSON text (indent 2, keys in their order) that is valid JSON: every NaN or
    infinity becomes ``null`` — JSON has no token for them, and ``NaN``/``Infinity`` break strict
    readers — and, when *data* is a mapping, ``"non_finite"`` lists the path and the value of
    every such entry (e.g. ``{"models.C.anis": "inf"}``), so a null is never unexplained."""
    found: dict[str, str] = {}

    def clean(x: Any, path: str) -> Any:
        if isinstance(x, np.generic):
            x = x.item()
        if isinstance(x, float) and not math.isfinite(x):
            found[path] = repr(x)
            return None
        if isinstance(x, dict):
            return {k: clean(v, f"{path}.{k}" if path else str(k)) for k, v in x.items()}
        if isinstance(x, list | tuple | np.ndarray):
            return [clean(v, f"{path}[{i}]") for i, v in enumerate(x)]
        return x

    out = clean(data, "")
    if found and isinstance(out, dict):
        out["non_finite"] = found
    return json.dumps(out, indent=2, allow_nan=False) + "\n"


def _manifest_path(out: Path, family: str) -> Path:
    return out / f"{family}{MANIFEST_SUFFIX}"


def _read_manifest(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get("files"), dict):
        return None
    return data


def _other_sets(out: Path, family: str) -> dict[str, set[str]]:
    """Files claimed by the other families' manifests in *out*."""
    sets = {}
    for path in out.glob(f"*{MANIFEST_SUFFIX}"):
        other = path.name[:-len(MANIFEST_SUFFIX)]
        if other != family and (data := _read_manifest(path)) is not None:
            sets[other] = set(data["files"])
    return sets


def _conflicts(out: Path, family: str, names: Iterable[str]) -> str | None:
    patterns = list(names)
    for other, files in sorted(_other_sets(out, family).items()):
        taken = sorted(f for f in files if any(fnmatch.fnmatchcase(f, p) for p in patterns))
        if taken:
            return (f"{out} holds the files of an earlier '{other}' run ({', '.join(taken)}), which this "
                    f"'{family}' run would overwrite; use another --out folder, or delete them and "
                    f"{_manifest_path(out, other).name}")
    return None


#: The file in a ``.partial-*`` folder that its writer holds locked while it lives.
WRITER_LOCK = ".writer.lock"


def _locked(path: Path, flags: int) -> int | None:
    """A descriptor of *path* (opened with *flags*) that holds its exclusive ``flock``, or None
    where it cannot be opened or locked now (held by another; no ``fcntl``; no locks there)."""
    if fcntl is None:
        return None
    try:
        fd = os.open(path, flags, 0o600)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _hold_writer_lock(folder: Path) -> int | None:
    """Lock *folder* as its writer's: an exclusive ``flock`` on a new file, renamed to
    ``WRITER_LOCK`` once held (the lock stays with the file), so that no other process finds the
    file unlocked (a cleaner had, between the creation and the lock; review). Returns the
    descriptor, held until closed (the kernel lets go of it when the process ends, however it
    ends), or None where no lock can be had (no ``fcntl``; a file system without locks): then
    the folder is never taken for an orphan."""
    fresh = folder / (WRITER_LOCK + ".new")
    fd = _locked(fresh, os.O_RDWR | os.O_CREAT | os.O_EXCL)
    if fd is not None:
        try:
            os.replace(fresh, folder / WRITER_LOCK)
        except OSError:
            os.close(fd)
            return None
    return fd


def _take_writer_lock(folder: Path) -> int | None:
    """The lock of *folder*'s ``WRITER_LOCK`` where its writer has ended (nobody holds it), else
    None (a live writer; no lock file; no ``fcntl``)."""
    return _locked(folder / WRITER_LOCK, os.O_RDWR)


def _remove_orphans(out: Path) -> None:
    """Delete the ``.partial-*`` folders in *out* whose writer has ended: a hard kill while its
    files were written (before the manifest named the folder) left them for good, each a set of
    complete-looking files (found by review). A writer holds its folder's ``WRITER_LOCK`` locked
    while it lives, so a folder is an orphan where that lock can be taken. A process id in the
    name was the first test; it fails across PID namespaces (containers, or hosts sharing the
    folder over NFS, whose locks the server keeps) and on Windows (review). A folder without the
    lock file (an older egotrack's, or one whose writer has not yet made it) is left alone."""
    for entry in out.glob(".partial-*"):
        if not entry.is_symlink() and entry.is_dir():
            _remove_if_ended(entry, unlocked=False)


def _remove_if_ended(folder: Path, *, unlocked: bool) -> None:
    """Delete *folder* unless its writer lives (holds its ``WRITER_LOCK``). A folder without the
    lock file, or anywhere without ``fcntl``, is deleted only if *unlocked*."""
    if fcntl is None or not (folder / WRITER_LOCK).is_file():
        if unlocked:
            shutil.rmtree(folder, ignore_errors=True)
        return
    fd = _take_writer_lock(folder)
    if fd is not None:  # taken: its writer has ended (it is removed while this process holds the lock)
        try:
            shutil.rmtree(folder, ignore_errors=True)
        finally:
            os.close(fd)


def _blocked(path: Path, names: Iterable[str]) -> list[str]:
    """The entries of *path* matching one of *names* (file names or glob patterns) that are not
    plain files: a folder or a link where a file is to be published."""
    patterns = list(names)
    return sorted(e.name for e in path.iterdir() if any(fnmatch.fnmatchcase(e.name, p) for p in patterns)
                  and (e.is_symlink() or not e.is_file()))


def check_output_dir(out: str | Path, family: str | None = None, names: Iterable[str] = ()) -> Path:
    """Create *out* if needed and prove it writable, before any work is done.

    With *family* and the *names* (file names or glob patterns) its run may write, also refuse a
    folder where another family's published set holds one of those names, or where something
    that is not a plain file stands in the way of one (found only when publishing, after the
    whole run, before).

    Raises
    ------
    OutputError
        If *out* is empty, cannot be created or written, holds another family's files or has a
        name blocked."""
    if not str(out).strip():
        raise OutputError("--out: empty folder name; give a folder (e.g. --out results)")
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".egotrack-probe-"):
            pass
    except OSError as exc:
        raise OutputError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    if family is not None and (problem := _conflicts(path, family, names)):
        raise OutputError(f"--out {out}: {problem}")
    if family is not None and (blocked := _blocked(path, names)):
        raise OutputError(f"--out {out}: {', '.join(blocked)} in the way (not a plain file); move or delete "
                          f"{'it' if len(blocked) == 1 else 'them'}")
    return path


def _write_manifest(out: Path, family: str, data: dict, scratch: Path) -> None:
    tmp = scratch / ".manifest.tmp"
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, _manifest_path(out, family))


def published(out: str | Path, family: str) -> dict[str, Path] | None:
    """The files of *family*'s set in *out* (name -> path, in publishing order) if its manifest
    says complete and every file matches its hash; None otherwise (no set, or an incomplete or
    altered one)."""
    out = Path(out)
    data = _read_manifest(_manifest_path(out, family))
    if data is None or data.get("complete") is not True or data.get("family") != family:
        return None
    files = {}
    for name, digest in data["files"].items():
        path = out / name
        try:
            if not path.is_file() or sha256_of(path) != digest:
                return None
        except OSError:
            return None
        files[name] = path
    return files


def write_atomically(out: str | Path, write: Callable[[Path], list[str]], family: str | None = None) -> list[Path]:
    """Publish the files ``write(tmp)`` writes as *family*'s set in *out*: whole or not at all.

    ``write(tmp)`` writes the files into a fresh temporary folder and returns their names in
    publishing order (the file that marks a complete result, e.g. results.json, last). *family*
    names the kind of run (``reproduce``, ``evaluate``, ...; default: the stem of the last
    name, e.g. ``tracks`` for tracks.json); two families may share a folder but not a file. The steps
    are in the module docstring: nothing in *out* changes until every file is written and every
    target name is free; an error or an interrupt while files are moved puts the old set back;
    files of the family's previous set that this run does not write are removed; the manifest
    ``<family>-manifest.json`` is written last.

    Returns
    -------
    list of Path
        The published files in publishing order, then the manifest.

    Raises
    ------
    OutputError
        If the folder cannot be written, a name is not a plain file name, a target name is
        blocked or belongs to another family's set, or a move fails (the old set is restored)."""
    if family is not None and safe_name(family, "") != family:
        raise OutputError(f"output family {family!r}: expected a plain name such as 'reproduce'")
    out = check_output_dir(out)
    _remove_orphans(out)
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=f".partial-{family or 'run'}-{os.getpid()}-"))
    lock = None
    try:
        lock = _hold_writer_lock(tmp)  # held until the folder is gone: while it is held, it is no orphan
        names = list(write(tmp))
        family = family or safe_name(Path(names[-1]).stem if names else "", "outputs")
        manifest = _manifest_path(out, family)
        old = _read_manifest(manifest)
        if old is not None and old.get("complete") is not True and isinstance(old.get("partial"), str):
            left = out / old["partial"]  # what an interrupted run of this family left behind
            if re.fullmatch(r"\.partial-[A-Za-z0-9_.-]+", old["partial"]) and left.is_dir() and left != tmp:
                _remove_if_ended(left, unlocked=True)  # (not while a writer of it lives)
        for name in names:
            if safe_name(name, "") != name or not (tmp / name).is_file() or name == manifest.name:
                raise OutputError(f"output file name {name!r}: not a plain file name that was written")
        if len(set(names)) != len(names):
            raise OutputError(f"output file names repeat: {names}")
        for name in names:
            target = out / name
            if target.is_symlink() or (target.exists() and not target.is_file()):
                raise OutputError(f"cannot publish {name}: {target} is not a plain file and is in the way; "
                                  "nothing was changed")
        if problem := _conflicts(out, family, names):
            raise OutputError(problem + "; nothing was changed")
        digests = {name: sha256_of(tmp / name) for name in names}
        previous = [n for n in (old or {}).get("files", {}) if safe_name(n, "") == n and n != manifest.name]
        stale = [n for n in previous if n not in digests and (out / n).is_file() and not (out / n).is_symlink()]
        _publish(out, family, tmp, names, stale, digests, old)
        return [out / n for n in names] + [manifest]
    except OSError as exc:
        if isinstance(exc, OutputError):
            raise
        raise OutputError(f"writing results to {out} failed: {exc}") from None
    finally:
        try:
            shutil.rmtree(tmp, ignore_errors=True)
        finally:
            if lock is not None:
                os.close(lock)


def _publish(out: Path, family: str, tmp: Path, names: list[str], stale: list[str], digests: dict[str, str],
             old: dict | None) -> None:
    """Steps 2 and 3 of the module docstring, undone on any error or interrupt."""
    aside = tmp / ".previous"
    aside.mkdir()
    moved_aside: list[str] = []
    placed: list[str] = []
    everything = list(dict.fromkeys([*(old or {}).get("files", {}), *names]))
    _write_manifest(out, family, {"family": family, "complete": False, "partial": tmp.name,
                                  "files": dict.fromkeys(everything)}, tmp)
    try:
        for name in names:
            if (out / name).is_file():
                os.replace(out / name, aside / name)
                moved_aside.append(name)
            os.replace(tmp / name, out / name)
            placed.append(name)
        for name in stale:
            os.replace(out / name, aside / name)
            moved_aside.append(name)
        _write_manifest(out, family, {"family": family, "complete": True, "files": digests}, tmp)
    except BaseException:
        try:
            for name in reversed(placed):
                os.replace(out / name, tmp / name)
            for name in reversed(moved_aside):
                os.replace(aside / name, out / name)
            if old is not None:
                _write_manifest(out, family, old, tmp)
            else:
                _manifest_path(out, family).unlink(missing_ok=True)
        except OSError as exc:
            raise OutputError(f"publishing to {out} failed and could not be undone ({exc}); "
                              f"{_manifest_path(out, family).name} marks the set as incomplete") from None
        raise
