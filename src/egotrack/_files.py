"""Files for the on-disk caches (:mod:`egotrack.codegen.cache`, and numba's files guarded by
:mod:`egotrack._jit`): replaced whole, so that a reader never sees part of one, and kept only in
folders nobody else can write, since what is cached there is run."""

from __future__ import annotations

import contextlib
import hashlib
import os
import stat
import tempfile
from pathlib import Path

#: Set to 1 to accept a cache folder that others can write (see :func:`folder_problems`).
SHARED_ENV = "EGOTRACK_CACHE_SHARED"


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


def sha256_of(path: Path) -> str:
    """The SHA-256 of the file at *path*, read in blocks (an OSError is the caller's)."""
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _private_group(gid: int, uid: int) -> bool:
    """Whether *gid* is the user-private group of *uid* (the Debian/Ubuntu convention behind umask
    002: a group of the user's name with no other members), so that group-writable is private."""
    try:
        import grp
        import pwd

        group, user = grp.getgrgid(gid), pwd.getpwuid(uid)
    except (ImportError, KeyError):
        return False
    return group.gr_name == user.pw_name and user.pw_gid == gid and set(group.gr_mem) <= {user.pw_name}


def folder_problems(folder: Path) -> list[str]:
    """Why *folder* cannot be trusted with code that will be run: it belongs to another user, or
    others (or a group that is not the user's private one) can write it. Empty where it can, where
    it does not exist, on Windows, and with ``EGOTRACK_CACHE_SHARED=1``.

    Raises
    ------
    NotADirectoryError
        If *folder* exists and is not a folder.
    OSError
        If it cannot be inspected."""
    if os.environ.get(SHARED_ENV, "") == "1" or os.name == "nt":
        return []
    try:
        st = os.stat(folder)
    except FileNotFoundError:
        return []
    if not stat.S_ISDIR(st.st_mode):
        raise NotADirectoryError(str(folder))
    problems = []
    if st.st_uid != os.getuid():
        problems.append(f"it belongs to user id {st.st_uid}, not to you ({os.getuid()})")
    if st.st_mode & stat.S_IWOTH:
        problems.append(f"it is writable by others (mode {stat.filemode(st.st_mode)})")
    elif st.st_mode & stat.S_IWGRP and not _private_group(st.st_gid, st.st_uid):
        problems.append(f"it is writable by its group, gid {st.st_gid} (mode {stat.filemode(st.st_mode)})")
    return problems


__all__ = ["SHARED_ENV", "folder_problems", "replace_atomically", "sha256_of"]
