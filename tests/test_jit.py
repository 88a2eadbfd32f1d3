"""The guarded numba cache of the hand-written compiled functions (egotrack._jit): what numba
finds on disk is loaded only when it matches the hashes recorded when it was written."""

from __future__ import annotations

import hashlib
import importlib.util
import itertools
import json
import os
import re
import shutil
import struct
import subprocess
import sys
import time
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


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _files(path: Path, function: str, suffix: str) -> list[Path]:
    return sorted((path.parent / "__pycache__").glob(f"{path.stem}.{function}-*{suffix}"))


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
    """The source changed to a text of the same size, its modification time put back, in the
    same process: numba keeps a file's content hash per path, size and modification time, so it
    would load the old machine code (2.5 added); the record's source hash, taken as the module
    is imported, tells them apart. Not a corruption: no warning."""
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
    """Every numba dispatcher in egotrack's modules has its cache guarded (made by egotrack._jit),
    and the source calls none of numba's decorators itself."""
    import pkgutil

    from numba.core.dispatcher import Dispatcher

    import egotrack

    root = Path(egotrack.__file__).parent
    found = 0
    for info in pkgutil.walk_packages(egotrack.__path__, "egotrack."):
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            if isinstance(value, Dispatcher) and value.py_func.__module__ == info.name:
                found += 1
                assert getattr(value, "_egotrack_guard", None) is not None, f"{info.name}.{name} is not guarded"
    assert found >= 20  # the hand-written loops (tracking/compiled.py alone has 21)
    direct = re.compile(r"\bnumba\s*\.\s*(njit|jit|vectorize|guvectorize|cfunc|jit_module|stencil)\b|"
                        r"\bimport numba as\b|\bfrom numba(\.\w+)* import\b[^\n]*(\(|\b(njit|jit|vectorize|"
                        r"guvectorize|cfunc|jit_module|stencil|register_jitable|jitclass)\b)")
    offenders = [str(p.relative_to(root)) for p in root.rglob("*.py")
                 if p.name != "_jit.py" and direct.search(p.read_text(encoding="utf-8"))]
    assert offenders == []


HELPER = '''
from egotrack._jit import cached_jit


@cached_jit(inline="always")
def shift(a):
    return a + 1.0
'''

CALLER = '''
from egotrack._jit import cached_jit
from jit_probe_helper import shift


@cached_jit
def shifted(a):
    return 2.0 * shift(a)
'''


def test_a_change_to_an_inlined_helper_in_another_file_is_compiled_again(tmp_path, monkeypatch):
    """numba keys a function's files on its own source only: after the file of a helper it inlines
    (as the hand-written loops inline egotrack._wrap) changes alone, numba would load the old
    machine code. The record holds the helper's file too: compiled again, silently."""
    (tmp_path / "jit_probe_helper.py").write_text(HELPER, encoding="utf-8")
    caller = tmp_path / "caller.py"
    caller.write_text(CALLER, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))

    def run():
        sys.modules.pop("jit_probe_helper", None)  # as a new process imports it
        return _load(caller).shifted(1.0)

    assert run() == 4.0
    (record,) = _files(caller, "shifted", ".sha256")
    helper = tmp_path / "jit_probe_helper.py"
    recorded = json.loads(record.read_text())["sources"]
    assert {_sha(caller), _sha(helper)} <= set(recorded)
    helper.write_text(HELPER.replace("a + 1.0", "a + 5.0"), encoding="utf-8")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert run() == 12.0
        assert run() == 12.0


def test_numbas_own_recompile_leaves_a_record_that_matches(probe):
    """Dispatcher.recompile flushes the index itself (past load and save): the guard records the
    files after it too, so the next load is silent."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        module = _load(probe)
        assert module.add_constant(1.0) == 3.5
        module.add_constant.recompile()
        assert module.add_constant(1.0) == 3.5
        assert _run(probe) == (3.5, 8.5)


def test_a_record_that_cannot_be_written_is_removed_not_left_stale(probe, monkeypatch):
    from egotrack import _jit

    def refuse(path, text):
        raise OSError("disk full")

    monkeypatch.setattr(_jit, "replace_atomically", refuse)
    for p in [*_files(probe, "add_constant", ".nbi"), *_files(probe, "add_constant", ".nbc")]:
        p.unlink()  # compiled anew: the old record would no longer match the new files
    (other,) = _files(probe, "_scaled", ".sha256")
    module = _load(probe)
    assert module.add_constant(1.0) == 3.5
    assert _files(probe, "add_constant", ".sha256") == []
    assert other.exists()  # the other function's, untouched
    monkeypatch.undo()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # loaded unrecorded, as numba would, and recorded now
        assert _run(probe) == (3.5, 8.5)
    assert len(_files(probe, "add_constant", ".sha256")) == 1


def test_with_numbas_jit_disabled_the_functions_are_python(monkeypatch):
    """NUMBA_DISABLE_JIT=1 (numba's debugging switch) makes numba.njit return the function itself:
    both forms then give it as it is, and egotrack imports and filters (on the NumPy backend)."""
    import numba

    from egotrack import _jit

    monkeypatch.setattr(numba.config, "DISABLE_JIT", True)

    def twice(a):
        return 2.0 * a

    assert _jit.cached_jit(twice) is twice
    assert _jit.cached_njit(numba.float64(numba.float64), twice) is twice
    script = ("import numpy as np, egotrack as et\n"
              "from egotrack.filters import relative_ekf, initialize_paper\n"
              "m = et.relative_model('C')\n"
              "ekf = relative_ekf(m, np.diag([1.0, 25.0, 1.0, 25.0]))\n"
              "s = et.sensors.relative_position(m, 0.5)\n"
              "u = ekf.step(initialize_paper(m, [[20.0, 1.5]], s.R), 0.04, [[20.3, 1.6]], s,\n"
              "             np.array([[0, 0, 0, .05, 15, 0.]]), np.eye(6) * 1e-4)\n"
              "print(float(u.nis[0]))\n")
    env = dict(os.environ, NUMBA_DISABLE_JIT="1", EGOTRACK_BACKEND="numpy")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert 0.0 <= float(out.stdout.strip().splitlines()[-1]) < 100.0


@pytest.mark.skipif(os.name == "nt", reason="no fcntl: no lock")
def test_a_load_waits_while_another_process_saves(probe):
    """The check and load take the function's lock shared, a save and its record exclusive: a
    process never checks files another is writing (found by review: a loader checking between
    numba's index write and the record removed another process's new overload as corrupted)."""
    import fcntl
    import threading

    (lock,) = _files(probe, "_scaled", ".lock")
    fd = os.open(lock, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as a saving process holds it
    got = []
    loader = threading.Thread(target=lambda: got.append(_run(probe)))
    try:
        loader.start()
        loader.join(0.5)
        assert loader.is_alive() and not got  # waiting for the lock
    finally:
        os.close(fd)
    loader.join(60)
    assert got == [(3.5, 8.5)]


@pytest.mark.skipif(os.name == "nt", reason="POSIX modes")
def test_a_numba_cache_folder_others_can_write_is_not_used(tmp_path, monkeypatch):
    """The rule of egotrack's own cache folder holds for numba's: a folder others can write (a
    shared NUMBA_CACHE_DIR, here the module's __pycache__) could hold object files planted to be
    run; it is not used, with a CacheWarning, and nothing is written there: numba's user-wide
    folder is used instead. EGOTRACK_CACHE_SHARED=1 accepts it."""
    from egotrack.errors import CacheWarning

    monkeypatch.delenv("EGOTRACK_CACHE_SHARED", raising=False)
    path = tmp_path / "probe.py"
    path.write_text(SOURCE, encoding="utf-8")
    pycache = tmp_path / "__pycache__"
    pycache.mkdir()
    pycache.chmod(0o777)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "user"))  # numba's user-wide folder, here
    with pytest.warns(CacheWarning, match=r"numba cache folder .*__pycache__: not used because it is writable by oth"):
        assert _run(path) == (3.5, 8.5)
    assert list(pycache.iterdir()) == []
    user_wide = sorted(p.name for p in (tmp_path / "user").rglob("probe.*"))
    assert any(n.startswith("probe.add_constant-") and n.endswith(".nbc") for n in user_wide), user_wide
    assert any(n.startswith("probe.add_constant-") and n.endswith(".sha256") for n in user_wide), user_wide
    monkeypatch.setenv("EGOTRACK_CACHE_SHARED", "1")
    assert _run(path) == (3.5, 8.5)
    assert len(_files(path, "add_constant", ".nbc")) == 1


def test_a_helper_edited_between_import_and_first_call_is_not_recorded_as_compiled(tmp_path, monkeypatch):
    """The machine code is compiled from the text imported, not from the file at the first call:
    a helper edited in between must not be recorded as the text compiled (found by review: the
    next processes then loaded the old machine code for good)."""
    helper = tmp_path / "jit_probe_helper.py"
    helper.write_text(HELPER, encoding="utf-8")
    caller = tmp_path / "caller.py"
    caller.write_text(CALLER, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    sys.modules.pop("jit_probe_helper", None)
    module = _load(caller)  # imported with the helper's first text
    helper.write_text(HELPER.replace("a + 1.0", "a + 5.0"), encoding="utf-8")
    assert module.shifted(1.0) == 4.0  # compiled from what was imported
    sys.modules.pop("jit_probe_helper", None)  # a new process: the new text
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _load(caller).shifted(1.0) == 12.0


def test_a_moved_checkout_loads_its_cache(tmp_path):
    """Sources are recorded by content, not by path: a copied or moved folder (a symlinked
    checkout, a renamed one) loads the machine code it holds without compiling again."""
    first = tmp_path / "a"
    first.mkdir()
    path = first / "probe.py"
    path.write_text(SOURCE, encoding="utf-8")
    assert _run(path) == (3.5, 8.5)
    shutil.copytree(first, tmp_path / "b", copy_function=shutil.copy2)
    moved = tmp_path / "b" / "probe.py"
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "b" / "__pycache__").iterdir()}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _run(moved) == (3.5, 8.5)
    after = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "b" / "__pycache__").iterdir()}
    assert {n: t for n, t in after.items() if not n.endswith(".lock")} == \
        {n: t for n, t in before.items() if not n.endswith(".lock")}


OPTIONS = '''
import os
from egotrack._jit import cached_jit


def _inverse(a):
    return 1.0 / a


inverse = cached_jit(_inverse, error_model=os.environ["JIT_PROBE_ERROR_MODEL"])
'''


def test_the_compile_options_are_part_of_the_record(tmp_path, monkeypatch):
    """numba's index key has no compile options: the same source compiled with another error model
    would load the other's machine code (1/0 = inf where Python's model raises)."""
    path = tmp_path / "options_probe.py"
    path.write_text(OPTIONS, encoding="utf-8")
    monkeypatch.setenv("JIT_PROBE_ERROR_MODEL", "numpy")
    assert _load(path).inverse(0.0) == float("inf")
    monkeypatch.setenv("JIT_PROBE_ERROR_MODEL", "python")
    with pytest.raises(ZeroDivisionError):
        _load(path).inverse(0.0)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork")
def test_a_child_forked_while_a_lock_is_held_does_not_keep_it(tmp_path):
    """A process forked while this one holds a function's lock (another thread loading) shares the
    lock's open file: the child closes it at once, so the lock goes with the parent's release."""
    import fcntl

    from egotrack import _jit

    lock = tmp_path / "f.lock"
    fd = _jit._acquire(lock, True, "probe")
    assert fd is not None
    ready_r, ready_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child (past the fork hooks): says so, then lives on a while, as a pool worker
        os.write(ready_w, b"1")
        time.sleep(3)
        os._exit(0)
    os.read(ready_r, 1)
    os.close(ready_r)
    os.close(ready_w)
    try:
        _jit._HELD.discard(fd)
        os.close(fd)  # the parent's release
        other = os.open(lock, os.O_RDWR)
        try:
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free now, child alive or not
        finally:
            os.close(other)
    finally:
        os.waitpid(pid, 0)
