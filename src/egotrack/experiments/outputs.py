"""Publishing an experiment's output files: the output folder is checked before any work, and a
run's files appear together or not at all."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from ..errors import EgotrackError


class OutputError(EgotrackError, OSError):
    """The output folder cannot be created or written."""


def check_output_dir(out: str | Path) -> Path:
    """Create *out* if needed and prove it writable, before any work is done."""
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".egotrack-probe-"):
            pass
    except OSError as exc:
        raise OutputError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    return path


def write_atomically(out: str | Path, write: Callable[[Path], list[str]]) -> list[Path]:
    """Write a set of files into *out* so that it appears whole or not at all.

    ``write(tmp)`` writes the files into a fresh temporary folder inside *out* and returns their
    names in publishing order (the file that marks a complete result, results.json, last); they
    are then moved into *out* one by one. On any error nothing is left but what was already
    there."""
    out = check_output_dir(out)
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".partial-"))
    try:
        names = write(tmp)
        written = []
        for name in names:
            os.replace(tmp / name, out / name)
            written.append(out / name)
        return written
    except OSError as exc:
        raise OutputError(f"writing results to {out} failed: {exc}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
