"""The guarded numba cache of the hand-written compiled functions (egotrack._jit): what numba
finds on disk is loaded only when it matches the hashes recorded when it was written."""

from __future__ import annotations

import importlib.util
import itertools
import os
import re
import struct
import warnings
from pathlib import Path

import pytest

from egotrack.errors import KernelCacheWarning

SOURCE = '''
import numba
from egotrack._jit import cached_jit, cached_njit


@cached_jit
def add_constant(a):
    return a + 2.5


def _scaled(a):
    return a * 4.25


scaled = cached_njit(numba.float64(numba.float64), _scaled)
'''

_names = itertools.count()


def _load(path: Path):
    """The module at *path* imported afresh (new dispatchers: they read numba's files again, as a
    new process would)."""
    spec = importlib.util.spec_from_file_location(f"jit_probe_{next(_names)}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(path: Path) -> tuple[float, float]:
    module = _load(path)
    return module.add_constant(1.0), module.scaled(2.0)


@pytest.fixture
def probe(tmp_path):
    path = tmp_path / "probe.py"
    path.write_text(SOURCE, encoding="utf-8")
    assert _run(path) == (3.5, 8.5)
    return path


def _files(path: Path, function: str, suffix: str) -> list[Path]:
    return sorted((path.parent / "__pycache__").glob(f"probe.{function}-*{suffix}"))


def test_both_forms_record_their_files(probe):
    for function in ("add_constant", "_scaled"):
        assert len(_files(probe, function, ".nbi")) == 1
        assert len(_files(probe, function, ".nbc")) == 1
        assert len(_files(probe, function, ".sha256")) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # loaded from the cache, recorded: silent
        assert _run(probe) == (3.5, 8.5)


def test_an_object_file_altered_so_that_it_still_loads_is_not_run(probe):
    """The constant 2.5 changed to 3.5 in the object file: it still unpickles, and numba alone
    would return 4.5."""
    (obj,) = _files(probe, "add_constant", ".nbc")
    raw = obj.read_bytes()
    old, new = struct.pack("<d", 2.5), struct.pack("<d", 3.5)
    assert raw.count(old) == 1
    obj.write_bytes(raw.replace(old, new))
    with pytest.warns(KernelCacheWarning, match=r"jit_probe_\d+\.add_constant does not match the hashes recorded"):
        assert _run(probe) == (3.5, 8.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # compiled again and recorded
        assert _run(probe) == (3.5, 8.5)


@pytest.mark.parametrize("record", [True, False], ids=["recorded", "unrecorded"])
def test_a_garbage_index_is_removed_and_compiled_again(probe, record):
    """Garbage in the index of the function compiled at import (numba alone raises on every
    import); with its record, the hashes differ; without one (files of an older version), numba
    cannot load it. Either way: a warning, the right numbers, and silence the next time."""
    for function in ("add_constant", "_scaled"):
        (index,) = _files(probe, function, ".nbi")
        index.write_bytes(b"\x80garbage, not a pickle")
        if not record:
            _files(probe, function, ".sha256")[0].unlink()
    why = "does not match the hashes recorded" if record else "could not be loaded"
    with pytest.warns(KernelCacheWarning, match=why) as caught:
        assert _run(probe) == (3.5, 8.5)
    named = {re.search(r"jit_probe_\d+\.(\w+) ", str(w.message)).group(1) for w in caught
             if isinstance(w.message, KernelCacheWarning)}
    assert named == {"add_constant", "_scaled"}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _run(probe) == (3.5, 8.5)


def test_files_of_another_source_text_are_not_loaded(probe):
    """The source changed to a text of the same size, its modification time put back: numba,
    which compares only those, would load the old machine code (2.5 added); the record's source
    hash tells them apart. Not a corruption: no warning."""
    stat = probe.stat()
    text = SOURCE.replace("a + 2.5", "a + 7.5").replace("a * 4.25", "a * 1.25")
    assert len(text) == len(SOURCE)
    probe.write_text(text, encoding="utf-8")
    os.utime(probe, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _run(probe) == (8.5, 2.5)
        assert _run(probe) == (8.5, 2.5)


def test_every_compiled_function_of_the_package_is_guarded():
    """No numba.njit/jit outside egotrack._jit: everything compiled goes through its guard."""
    root = Path(__file__).resolve().parents[1] / "src" / "egotrack"
    direct = re.compile(r"\bnumba\.(njit|jit)\b|\bfrom numba import [^\n]*\b(njit|jit)\b")
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py")
                 if p.name != "_jit.py" and direct.search(p.read_text(encoding="utf-8"))]
    assert offenders == []
