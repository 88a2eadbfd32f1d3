"""Nothing silent, nothing lost (issue 13): one regression test per defect the probe found, named
after it. Each reproducer now gives a clear error, a rebuild with a warning, or the right result —
never a traceback, never a silent wrong number. docs/reliability.md describes the rules."""

import contextlib
import importlib.util
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import egotrack as et
from egotrack import _files
from egotrack.cli import main
from egotrack.codegen import cache
from egotrack.codegen.cache import (
    CacheError,
    CacheWarning,
    cached_text,
    generator_fingerprint,
    read_verified,
    write_verified,
)
from egotrack.errors import ConfigError, EgotrackError, InputError, ModelError
from egotrack.experiments import outputs
from egotrack.experiments.config import load_config
from egotrack.experiments.outputs import OutputError, json_text, published, safe_name, write_atomically
from egotrack.recordings import RecordingError, load
from egotrack.symbolic import derive as derive_module
from egotrack.symbolic.serialize import dumps, loads
from shared_data import AV2_LOGS, COMMA, HAS_PYARROW, NGSIM_DIR

SRC = Path(__file__).resolve().parents[1] / "src"
AV2_LOG = AV2_LOGS / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
NGSIM_SMALL = NGSIM_DIR / "USA_US101-3_3_T-1.xml"
needs_av2 = pytest.mark.skipif(not (AV2_LOG.exists() and HAS_PYARROW), reason="AV2 test log or pyarrow missing")
needs_comma = pytest.mark.skipif(not COMMA.exists(), reason=f"comma2k19 segment not found at {COMMA}")
needs_ngsim = pytest.mark.skipif(not NGSIM_SMALL.exists(), reason=f"CommonRoad file not found at {NGSIM_SMALL}")


def _env(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(SRC), os.environ.get("PYTHONPATH")])))
    env.update(extra)
    return env


def _python(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env=_env(**env), timeout=300)


@pytest.fixture
def private_cache(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(folder))
    monkeypatch.delenv(cache.SHARED_ENV, raising=False)
    return folder


# --- 1. the cache is executed unchecked ------------------------------------------------------------

@pytest.mark.slow
def test_edited_cache_entry_is_rebuilt_not_executed(tmp_path):
    """The issue's reproducer: an edited cached .py of model A used to run and return 42s. Now the
    entry fails its hash, is rebuilt with a CacheWarning, and the transition is the true one
    (zero state, zero ego: zero)."""
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    # built (or loaded) in the test's own cache by a fresh process (whose key is that of the code
    # on disk now), then copied
    key = _python("import egotrack as et; print(et.relative_model('A').dynamics.key())").stdout.strip()
    for p in cache.cache_dir().glob(f"{key}*.py"):
        shutil.copy(p, folder / p.name)
    entries = list(folder.glob(f"{key}*.py"))
    assert entries
    for p in entries:  # code that, if it ever ran, would say so
        p.write_text(p.read_text(encoding="utf-8") + "\nraise SystemExit('TAMPERED CODE RAN')\n", encoding="utf-8")
    r = _python("""
        import warnings, numpy as np, egotrack as et
        from egotrack.codegen.cache import CacheWarning
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            m = et.relative_model('A')
            x = m.transition(np.zeros((1, 6)), np.zeros((1, 6)), 0.1)
        print(np.abs(x).max(), sum(issubclass(m.category, CacheWarning) for m in w), m.dynamics.key())
        """, EGOTRACK_CACHE_DIR=str(folder))
    assert r.returncode == 0, r.stderr
    assert "TAMPERED" not in r.stdout + r.stderr
    value, warned, key_now = r.stdout.split()
    if key_now != key:
        pytest.skip("the generator sources changed while the test ran (another edit): no common key")
    assert float(value) == 0.0 and int(warned) >= 1
    assert read_verified(entries[0]) is not None or any(read_verified(p) for p in entries)  # stored verified


def test_edited_cached_global_model_is_rebuilt_not_executed(tmp_path):
    """The same through GlobalTransition (cheap to rebuild): a tampered entry never runs."""
    folder = tmp_path / "cache"
    code = """
        import warnings, numpy as np
        from egotrack.compiled import GlobalTransition
        warnings.simplefilter("always")
        g = GlobalTransition("ctra")
        print(g.transition(np.array([[0, 0, 0, 0, 10.0, 0]]), 0.5, np.zeros((1, 2)))[0, 0])
        """
    first = _python(code, EGOTRACK_CACHE_DIR=str(folder))
    assert first.returncode == 0, first.stderr
    assert float(first.stdout) == pytest.approx(5.0)
    for p in folder.glob("global-*.py"):
        p.write_text(p.read_text(encoding="utf-8").replace("\n", "\nraise SystemExit('TAMPERED')\n", 2))
    again = _python(code, EGOTRACK_CACHE_DIR=str(folder))
    assert again.returncode == 0 and "TAMPERED" not in again.stdout + again.stderr, again.stderr
    assert float(again.stdout) == pytest.approx(5.0)
    assert "CacheWarning" in again.stderr and "does not match its hash" in again.stderr


CORRUPTIONS = {
    "empty": lambda text: b"",
    "truncated": lambda text: text.encode()[: len(text) // 2],
    "edited": lambda text: text.replace("2.0", "3.0").encode(),
    "no header": lambda text: text.split("\n", 1)[1].encode(),
    "not utf-8": lambda text: b"\xff\xfe" + text.encode("utf-16-le"),
    "other generator": lambda text: text.replace(f"generator={generator_fingerprint()}", "generator=0").encode(),
}


@pytest.mark.parametrize("kind", list(CORRUPTIONS))
def test_corrupt_cache_entry_is_rebuilt_with_a_warning(private_cache, kind):
    """Empty, truncated, edited, header-less, undecodable or stale entries: a CacheWarning naming
    the file, then the built text (never the corrupt one), stored verified again."""
    calls = []

    def build():
        calls.append(1)
        return "value = 2.0\n"

    assert cached_text("k1", ".py", build) == "value = 2.0\n"
    path = private_cache / "k1.py"
    path.write_bytes(CORRUPTIONS[kind](path.read_text(encoding="utf-8")))
    with pytest.warns(CacheWarning, match="k1.py"):
        assert cached_text("k1", ".py", build) == "value = 2.0\n"
    assert len(calls) == 2
    assert read_verified(path) == "value = 2.0\n"


def test_renamed_cache_entry_is_not_used_for_another_key(private_cache):
    cached_text("k1", ".py", lambda: "a = 1\n")
    shutil.copy(private_cache / "k1.py", private_cache / "k2.py")
    with pytest.warns(CacheWarning, match="is for 'k1.py'"):
        assert cached_text("k2", ".py", lambda: "b = 2\n") == "b = 2\n"


def test_cache_entry_failing_to_load_is_rebuilt(private_cache):
    """A verified entry that its user cannot load (the old KeyError 'transition' on every run) is
    rebuilt once with a warning, not raised again and again."""
    cached_text("k3", ".py", lambda: "def other(): pass\n")

    def needs_transition(text):
        if "def transition" not in text:
            raise KeyError("transition")

    with pytest.warns(CacheWarning, match="fails to load"):
        text = cached_text("k3", ".py", lambda: "def transition(): pass\n", check=needs_transition)
    assert "def transition" in text
    assert "def transition" in read_verified(private_cache / "k3.py")


def test_fields_json_is_parsed_not_evaluated(private_cache, tmp_path):
    """A *-fields.json string used to go through sympify (eval). A forged entry, even with a valid
    hash, is now parsed by serialize.loads, fails, and is rebuilt: its code never runs."""
    dyn = et.derive(target="ctrv", coordinates="mixed_ctra")
    marker = tmp_path / "PWNED"
    evil = f"__import__('pathlib').Path({str(marker)!r}).touch()"
    n = dyn.state.rows
    private_cache.mkdir(mode=0o700)
    write_verified(private_cache / f"{dyn.key('exact')}-fields.json",
                   json.dumps({k: [evil] * n for k in ("general", "exact", "paper")}))
    with pytest.warns(CacheWarning, match="fails to load"):
        fields = derive_module.derived_fields(dyn)
    assert not marker.exists()
    assert fields["general"] == dyn.field_general  # rebuilt, and read back exactly
    assert derive_module.derived_fields(dyn)["exact"] == dyn.field_along_ego("exact")  # from the cache now


def test_sensor_kinematics_are_cached_and_a_forged_entry_is_rebuilt(private_cache, tmp_path, monkeypatch):
    """The sensors' relative kinematics are read from ``<key>-kinematics.json`` like the fields (a
    warm start derives nothing): a forged entry is parsed, fails and is rebuilt, never run; the
    rebuilt and the cached expressions are the derivation's."""
    import egotrack.sensors as sensors_module

    monkeypatch.setattr(sensors_module, "_KINEMATICS", {})  # not what an earlier test memoised
    dyn = et.derive(target="ctrv", coordinates="mixed_ctra")
    marker = tmp_path / "PWNED"
    evil = f"__import__('pathlib').Path({str(marker)!r}).touch()"
    private_cache.mkdir(mode=0o700)
    write_verified(private_cache / f"{dyn.key()}-kinematics.json", json.dumps({"p": [evil] * 2, "dv": [evil] * 2}))
    with pytest.warns(CacheWarning, match="fails to load"):
        p, dv = sensors_module.relative_kinematics(dyn)
    assert not marker.exists()
    want = sensors_module._relative_kinematics(dyn)
    assert (p, dv) == want
    monkeypatch.setattr(sensors_module, "_KINEMATICS", {})  # the next lookup reads the entry written above
    assert sensors_module.relative_kinematics(et.derive(target="ctrv", coordinates="mixed_ctra")) == want


@pytest.mark.parametrize("text", [
    "__import__('os').system('echo hi')", "Symbol('x').__class__", "Symbol(x)", "Add(1, 2)",
    "Symbol('x', foo=True)", "Symbol('x', real=1)", "Function('f')(Symbol('x'))", "lambda: 1",
    "Pow(Integer(10), Integer(10**12))", "Pow(Integer(10), Integer(1000000000000))", "[Integer(1)]", "",
])
def test_stored_expression_parser_refuses_anything_but_constructors(text):
    with pytest.raises(ModelError, match="not a stored SymPy expression"):
        loads(text)


def test_stored_expressions_of_the_paper_models_read_back_as_sympify_did():
    """The parser agrees with the evaluator it replaces (sympify, on trusted text) on every stored
    field expression of A, B and C, and round-trips them exactly."""
    import sympy as sp

    for name in "ABC":
        for field in derive_module.derived_fields(et.derive(name)).values():
            for e in field:
                text = dumps(e)
                assert loads(text) == sp.sympify(text) == e


def test_blocked_cache_entry_leaks_no_tmp_file(private_cache):
    """A folder where the entry belongs used to leave a .tmp-*.py behind on every run."""
    (private_cache / "k4.py").mkdir(parents=True)
    for _ in range(3):
        with pytest.warns(CacheWarning, match="cannot be stored"):
            assert cached_text("k4", ".py", lambda: "x = 1\n") == "x = 1\n"
    assert [p.name for p in private_cache.iterdir()] == ["k4.py"]


@pytest.mark.skipif(importlib.util.find_spec("numba") is None, reason="numba is not installed")
def test_blocked_numba_kernel_module_leaks_no_tmp_file(tmp_path):
    folder = tmp_path / "cache"
    code = """
        import numpy as np
        from egotrack.compiled import GlobalTransition
        g = GlobalTransition("ctra", backend="numba")
        print(g.transition(np.array([[0, 0, 0, 0, 10.0, 0]]), 0.5, np.zeros((1, 2)))[0, 0])
        """
    assert _python(code, EGOTRACK_CACHE_DIR=str(folder)).returncode == 0
    for p in folder.glob("egotrack_kernels_*.py"):
        p.unlink()
        p.mkdir()
    again = _python(code, EGOTRACK_CACHE_DIR=str(folder))
    assert again.returncode == 0 and float(again.stdout) == pytest.approx(5.0), again.stderr
    assert not list(folder.glob(".tmp-*"))


@pytest.mark.skipif(os.name == "nt", reason="POSIX permissions")
def test_cache_folder_writable_by_others_is_refused(private_cache, monkeypatch):
    private_cache.mkdir(mode=0o700)
    private_cache.chmod(0o777)
    with pytest.raises(CacheError, match=f"{private_cache}.*writable by others.*EGOTRACK_CACHE_SHARED"):
        cached_text("k5", ".py", lambda: "x = 1\n")
    assert not list(private_cache.iterdir())  # refused before anything was read or written
    monkeypatch.setenv(cache.SHARED_ENV, "1")
    assert cached_text("k5", ".py", lambda: "x = 1\n") == "x = 1\n"


@pytest.mark.skipif(os.name == "nt", reason="POSIX permissions")
def test_cache_folder_writable_by_a_shared_group_is_refused(private_cache):
    """Group-writable is refused unless the group is the user's private group (umask 002)."""
    private_cache.mkdir(mode=0o700)
    private_cache.chmod(0o770)
    if not _files._private_group(private_cache.stat().st_gid, os.getuid()):
        with pytest.raises(CacheError, match="writable by its group"):
            cache.cache_dir()
    try:
        os.chown(private_cache, -1, 4242)  # a group that is nobody's private group
    except PermissionError:
        pytest.skip("cannot change the folder's group without root")
    with pytest.raises(CacheError, match="writable by its group, gid 4242"):
        cache.cache_dir()


@pytest.mark.skipif(os.name == "nt", reason="POSIX ownership")
def test_cache_folder_of_another_user_is_refused(private_cache):
    private_cache.mkdir(mode=0o700)
    try:
        os.chown(private_cache, os.getuid() + 4242, -1)
    except PermissionError:
        pytest.skip("cannot give a folder to another user without root")
    try:
        with pytest.raises(CacheError, match="belongs to user id"):
            cache.cache_dir()
    finally:
        os.chown(private_cache, os.getuid(), -1)


def test_cli_reports_an_untrusted_cache_folder_as_an_error(tmp_path):
    folder = tmp_path / "shared"
    folder.mkdir()
    folder.chmod(0o777)
    r = subprocess.run([sys.executable, "-m", "egotrack.cli", "derive", "A", "--form", "general"], text=True,
                       capture_output=True, env=_env(EGOTRACK_CACHE_DIR=str(folder)), timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "egotrack: error: cache folder" in r.stderr and "refused" in r.stderr


def test_generator_fingerprint_covers_the_code_generators(tmp_path, monkeypatch):
    """The key used to cover a hand-bumped DERIVATION_VERSION only. The fingerprint changes with
    any generator source (here compiled/, codegen/, sensors.py) and not with other modules."""
    pkg = tmp_path / "egotrack"
    for part in (*cache.GENERATOR_SOURCES, "filters/run.py"):
        src, dst = SRC / "egotrack" / part, pkg / part
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(src, dst)
    fingerprint = cache.generator_fingerprint.__wrapped__
    installed = fingerprint()  # of the code on disk now (the process's cached value may be older)
    monkeypatch.setattr(cache, "_PACKAGE", pkg)
    base = fingerprint()
    assert base == installed  # the copy is the installed code
    (pkg / "filters" / "run.py").write_text("# not a generator\n")
    assert fingerprint() == base
    for part in ("compiled/relative.py", "codegen/generate.py", "sensors.py", "symbolic/models/ctra.py"):
        original = (pkg / part).read_text(encoding="utf-8")
        (pkg / part).write_text(original + "\n# changed\n", encoding="utf-8")
        assert fingerprint() != base, part
        (pkg / part).write_text(original, encoding="utf-8")
    assert fingerprint() == base


def test_derivation_version_is_the_generator_fingerprint(monkeypatch):
    assert generator_fingerprint() == derive_module.DERIVATION_VERSION
    key = derive_module.RelativeDynamics("wnj", "ctra", "mixed").key()
    monkeypatch.setattr(derive_module, "DERIVATION_VERSION", "another generator")
    assert derive_module.RelativeDynamics("wnj", "ctra", "mixed").key() != key


# --- 2. and 3. output folders ----------------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("..", "recording"), (".", "recording"), ("", "recording"), ("/", "recording"), ("../../etc", "etc"),
    ("a/b", "a_b"), ("a\x00b", "a_b"), (".hidden", "hidden"), ("route/segment 40", "route_segment_40"),
    ("USA_US101-3_3_T-1", "USA_US101-3_3_T-1"), ("x" * 300, "x" * 100),
])
def test_recording_name_is_sanitised_to_one_safe_path_component(text, expected):
    assert safe_name(text) == expected


def _commonroad(path: Path, benchmark_id: str, cars: int = 3, steps: int = 50) -> Path:
    """A small CommonRoad 2020a scenario: *cars* vehicles in parallel lanes at 10-12 m/s."""
    obstacles = []
    for i in range(cars):
        states = "".join(
            f"<state><position><point><x>{(10 + i) * k * 0.1:.3f}</x><y>{3.5 * i:.2f}</y></point></position>"
            f"<orientation><exact>0.0</exact></orientation><time><exact>{k}</exact></time>"
            f"<velocity><exact>{10 + i}</exact></velocity><acceleration><exact>0.0</exact></acceleration></state>"
            for k in range(1, steps))
        obstacles.append(
            f'<dynamicObstacle id="{100 + i}"><type>car</type><shape><rectangle><length>4.5</length>'
            f"<width>1.8</width></rectangle></shape><initialState><position><point><x>0.0</x><y>{3.5 * i:.2f}</y>"
            f"</point></position><orientation><exact>0.0</exact></orientation><time><exact>0</exact></time>"
            f"<velocity><exact>{10 + i}</exact></velocity><acceleration><exact>0.0</exact></acceleration>"
            f"</initialState><trajectory>{states}</trajectory></dynamicObstacle>")
    path.write_text(f'<?xml version="1.0"?><commonRoad benchmarkID="{benchmark_id}" commonRoadVersion="2020a" '
                    f'timeStepSize="0.1">{"".join(obstacles)}</commonRoad>', encoding="utf-8")
    return path


def _publish(out: Path, family: str, files: dict[str, str]) -> list[Path]:
    def write(tmp):
        for name, text in files.items():
            (tmp / name).write_text(text, encoding="utf-8")
        return list(files)

    return write_atomically(out, write, family)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_recording_name_dotdot_cannot_redirect_the_default_output_folder(tmp_path, monkeypatch, capsys):
    """benchmarkID=".." used to make evaluate replace results.json and report.md of an earlier
    reproduce in egotrack-results/. Now its default folder is egotrack-results/evaluate/recording."""
    monkeypatch.chdir(tmp_path)
    earlier = tmp_path / "egotrack-results"
    _publish(earlier, "reproduce", {"report.md": "study report", "results.json": '{"study": 1}\n'})
    before = _snapshot(earlier)
    xml = _commonroad(tmp_path / "scenario.xml", "..")
    assert main(["evaluate", str(xml), "--no-figures", "--egos", "1", "--min-track", "2"]) == 0
    assert _snapshot(earlier) == before
    assert published(earlier, "reproduce") is not None
    files = published(earlier / "evaluate" / "recording", "evaluate")
    assert files is not None and "results.json" in files
    assert "to egotrack-results/evaluate/recording" in capsys.readouterr().out


def test_blocked_target_name_changes_nothing(tmp_path):
    """report.md a folder used to leave errors.csv of the new run beside results.json of the old."""
    out = tmp_path / "out"
    _publish(out, "reproduce", {"errors.csv": "old", "report.md": "old", "results.json": "old"})
    before = _snapshot(out)
    (out / "report.md").unlink()
    (out / "report.md").mkdir()
    before.pop("report.md")
    with pytest.raises(OutputError, match="report.md.*in the way; nothing was changed"):
        _publish(out, "reproduce", {"errors.csv": "new", "report.md": "new", "results.json": "new"})
    assert _snapshot(out) == before
    assert not list(out.glob(".partial-*"))


def test_interrupt_between_renames_restores_the_old_set(tmp_path, monkeypatch):
    """Ctrl-C between two renames used to leave a mixed set: now the old set is put back."""
    out = tmp_path / "out"
    _publish(out, "reproduce", {"a.png": "old a", "errors.csv": "old", "results.json": "old"})
    before = _snapshot(out)
    real = os.replace
    moved = []

    def interrupted(src, dst):
        if Path(src).parent.name.startswith(".partial-") and Path(dst).parent == out \
                and not Path(dst).name.endswith("manifest.json"):
            moved.append(Path(dst).name)
            if len(moved) == 2:
                raise KeyboardInterrupt
        return real(src, dst)

    monkeypatch.setattr(outputs.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _publish(out, "reproduce", {"errors.csv": "new", "report.md": "new", "results.json": "new"})
    monkeypatch.setattr(outputs.os, "replace", real)
    assert moved == ["errors.csv", "report.md"]
    assert _snapshot(out) == before
    assert set(published(out, "reproduce")) == {"a.png", "errors.csv", "results.json"}
    assert not list(out.glob(".partial-*"))


def test_hard_kill_between_renames_is_flagged_and_cleaned_up(tmp_path):
    """Only a hard kill can stop the undo: the manifest then says incomplete (readers see no set),
    and the family's next run removes what is left."""
    out = tmp_path / "out"
    _publish(out, "reproduce", {"old.png": "old", "errors.csv": "old", "results.json": "old"})
    r = _python(f"""
        import os
        from pathlib import Path
        import egotrack.experiments.outputs as o
        out, real, n = Path({str(out)!r}), os.replace, [0]
        def replace(src, dst):
            if Path(src).parent.name.startswith(".partial-") and not Path(dst).name.endswith("manifest.json") \\
                    and Path(dst).parent == out:
                n[0] += 1
                if n[0] == 2:
                    os._exit(9)
            return real(src, dst)
        o.os.replace = replace
        def write(tmp):
            for name in ("errors.csv", "report.md", "results.json"):
                (tmp / name).write_text("new")
            return ["errors.csv", "report.md", "results.json"]
        o.write_atomically(out, write, "reproduce")
        """)
    assert r.returncode == 9, r.stderr
    assert published(out, "reproduce") is None
    assert json.loads((out / "reproduce-manifest.json").read_text())["complete"] is False
    assert list(out.glob(".partial-reproduce-*"))
    _publish(out, "reproduce", {"errors.csv": "newer", "results.json": "newer"})
    assert set(published(out, "reproduce")) == {"errors.csv", "results.json"}
    assert sorted(p.name for p in out.iterdir()) == ["errors.csv", "reproduce-manifest.json", "results.json"]


@pytest.mark.skipif(os.name == "nt", reason="fcntl locks")
def test_a_writer_killed_while_it_wrote_leaves_a_folder_the_next_run_removes(tmp_path):
    """A hard kill in the first step (the files written into .partial-<family>-<pid>-*, no
    manifest touched yet) leaves that folder; the next run into the output folder removes it,
    since its writer has ended (it stayed for good, found by review), and leaves alone one whose
    writer lives and one without a writer's lock (an older egotrack's)."""
    out = tmp_path / "out"
    _publish(out, "reproduce", {"errors.csv": "old", "results.json": "old"})
    r = _python(f"""
        import os
        from pathlib import Path
        import egotrack.experiments.outputs as o
        def write(tmp):
            (tmp / "results.json").write_text("half")
            os._exit(9)
        o.write_atomically(Path({str(out)!r}), write, "reproduce")
        """)
    assert r.returncode == 9, r.stderr
    left = list(out.glob(".partial-reproduce-*"))
    assert len(left) == 1 and (left[0] / "results.json").is_file()
    old_style = out / ".partial-reproduce-abc"
    old_style.mkdir()
    with _live_writer(out / ".partial-reproduce-1-abc") as live:  # (its pid in the name says nothing)
        _publish(out, "reproduce", {"errors.csv": "new", "results.json": "new"})
        assert not left[0].exists() and live.is_dir() and old_style.is_dir()
    assert set(published(out, "reproduce")) == {"errors.csv", "results.json"}


@contextlib.contextmanager
def _live_writer(folder: Path):
    """*folder* as a live writer's .partial folder, its lock held by another process: a writer in
    another PID namespace (a container, or another host over NFS), where the pid in its name is
    any number (the pid test removed such a folder mid-write, found by review)."""
    folder.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import fcntl, os, sys
        fd = os.open({str(folder / outputs.WRITER_LOCK)!r}, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        print("locked", flush=True)
        sys.stdin.read()
        """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        yield folder
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)


@pytest.mark.skipif(os.name == "nt", reason="fcntl locks")
def test_a_live_writers_folder_survives_another_family_publishing_and_goes_after_it_ends(tmp_path):
    """Two runs into one folder: the other family's publish leaves the live writer's folder, and
    its files reach their place (they were deleted under it, and its publish failed after the
    whole run: 'not a plain file name that was written'; review)."""
    out = tmp_path / "out"
    out.mkdir()
    with _live_writer(out / ".partial-evaluate-99999999-abc") as live:
        (live / "tracks.json").write_text("{}")
        _publish(out, "reproduce", {"results.json": "new"})
        assert (live / "tracks.json").is_file()
    _publish(out, "reproduce", {"results.json": "newer"})
    assert not live.exists()


@pytest.mark.skipif(os.name == "nt", reason="fcntl locks")
def test_no_cleaner_finds_a_writers_lock_file_before_it_is_locked(tmp_path, monkeypatch):
    """A cleaner that runs between the writer's making its lock file and locking it (here: from
    inside the writer's first flock call) had found the file unlocked and deleted the live
    writer's folder (review). The file is made under another name and renamed once locked."""
    import fcntl
    import types

    out = tmp_path / "out"
    out.mkdir()
    calls = []

    def flock(fd, op):
        if not calls:
            calls.append(op)
            outputs._remove_orphans(out)  # another run into the folder, at the worst moment
        return fcntl.flock(fd, op)

    monkeypatch.setattr(outputs, "fcntl", types.SimpleNamespace(flock=flock, LOCK_EX=fcntl.LOCK_EX,
                                                                LOCK_NB=fcntl.LOCK_NB))

    def write(tmp):
        (tmp / "tracks.json").write_text("{}")
        return ["tracks.json"]

    write_atomically(out, write, "evaluate")
    assert calls and set(published(out, "evaluate")) == {"tracks.json"}


def test_a_blocked_name_is_refused_before_any_work(tmp_path):
    """A folder where a file of the run is to go is found when the folder is checked, before the
    run (it was found only when publishing, after the whole study; review)."""
    out = tmp_path / "out"
    (out / "results.json").mkdir(parents=True)
    with pytest.raises(OutputError, match=r"--out .*results.json in the way \(not a plain file\)"):
        outputs.check_output_dir(out, "reproduce", ("results.json", "*.png"))
    outputs.check_output_dir(out, "evaluate", ("tracks.json",))  # a name this run does not write: no matter


def test_rerun_without_figures_removes_the_old_figures(tmp_path):
    out = tmp_path / "out"
    (tmp_path / "out").mkdir()
    (out / "my-notes.txt").write_text("mine")
    _publish(out, "reproduce", {"error_over_time.png": "png", "errors.csv": "1", "results.json": "1"})
    _publish(out, "reproduce", {"errors.csv": "2", "results.json": "2"})
    assert sorted(p.name for p in out.iterdir()) == ["errors.csv", "my-notes.txt", "reproduce-manifest.json",
                                                     "results.json"]


def test_another_familys_set_is_not_overwritten(tmp_path):
    out = tmp_path / "out"
    _publish(out, "reproduce", {"report.md": "study", "results.json": "study"})
    before = _snapshot(out)
    with pytest.raises(OutputError, match="earlier 'reproduce' run.*results.json"):
        outputs.check_output_dir(out, "evaluate", ("report.md", "results.json"))
    with pytest.raises(OutputError, match="nothing was changed"):
        _publish(out, "evaluate", {"report.md": "eval", "results.json": "eval"})
    assert _snapshot(out) == before
    _publish(out, "observability", {"observability.json": "{}"})  # other names: they share the folder
    assert published(out, "reproduce") is not None and published(out, "observability") is not None


def test_published_set_with_an_altered_file_is_not_trusted(tmp_path):
    out = tmp_path / "out"
    _publish(out, "sweep", {"sweep.csv": "a", "sweep.json": "{}"})
    (out / "sweep.csv").write_text("b")
    assert published(out, "sweep") is None


@pytest.mark.parametrize("command", [
    ["reproduce", "--trajectories", "2"], ["observability", "--trajectories", "2"],
    ["sweep", "--param", "trajectories=1"], ["evaluate", "recording.xml"], ["track", "recording.xml"],
    ["track", "--scene", "synthetic"],
])
def test_out_empty_is_an_error(command, tmp_path, monkeypatch, capsys):
    """--out '' used to write into the current folder and print "to /"."""
    monkeypatch.chdir(tmp_path)
    _commonroad(tmp_path / "recording.xml", "x")
    assert main([*command, "--out", ""]) == 2
    assert "--out: empty folder name" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["recording.xml"]


def test_evaluate_checks_out_before_any_work(tmp_path, monkeypatch, capsys):
    """evaluate used to check --out only after computing everything."""
    import egotrack.experiments.evaluation as evaluation

    def never(*args, **kwargs):
        raise AssertionError("evaluate_recording ran although --out is unusable")

    monkeypatch.setattr(evaluation, "evaluate_recording", never)
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    xml = _commonroad(tmp_path / "s.xml", "s")
    assert main(["evaluate", str(xml), "--out", str(blocker / "sub")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_ctrl_c_prints_a_message_and_exits_130(tmp_path, monkeypatch, capsys):
    import egotrack.experiments.study as study

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(study, "run_study", interrupted)
    assert main(["reproduce", "--trajectories", "2", "--out", str(tmp_path / "o"), "--workers", "1"]) == 130
    err = capsys.readouterr().err
    assert "egotrack: interrupted" in err and "Traceback" not in err


@pytest.mark.slow
@pytest.mark.skipif(os.name == "nt", reason="POSIX signals")
def test_a_ctrl_c_inside_numba_is_an_interrupt_too(monkeypatch, capsys):
    """A SIGINT while numba's dispatcher loads cached code surfaces as a SystemError whose cause
    is the KeyboardInterrupt (seen once in the real-run test below): exit 130, no traceback.
    Other SystemErrors are not swallowed."""
    import egotrack.cli as cli

    def interrupted_in_numba(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(...) returned a result with an exception set") from exc

    monkeypatch.setattr(cli, "_cache", interrupted_in_numba)
    assert main(["cache"]) == 130
    assert "egotrack: interrupted" in capsys.readouterr().err

    def broken(args):
        raise SystemError("something else")

    monkeypatch.setattr(cli, "_cache", broken)
    with pytest.raises(SystemError, match="something else"):
        main(["cache"])


def test_ctrl_c_on_a_real_run_exits_130_without_a_traceback(tmp_path):
    """A real SIGINT while the study runs (inline, and with a process pool). The signal is sent
    well after the imports (three times their time here): one that lands while Python imports
    egotrack gets Python's own traceback and exit status -2 (measured at 0.8–1.5 s after the
    start, old code and new alike), which a fixed 4 s wait met once in a full suite on a loaded
    machine (2026-12-21)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import egotrack.cli"], env=_env(), check=True)
    wait = max(4.0, 3.0 * (time.perf_counter() - t0))
    for workers in ("1", "2"):
        p = subprocess.Popen([sys.executable, "-m", "egotrack.cli", "reproduce", "--trajectories", "200", "--workers",
                              workers, "--out", str(tmp_path / workers), "--quiet"], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, env=_env(),
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        time.sleep(wait)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        assert p.returncode == 130, err
        assert "egotrack: interrupted" in err and "Traceback" not in err
        assert published(tmp_path / workers, "reproduce") is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_ends_a_run_as_a_ctrl_c_does_with_143(tmp_path):
    """``kill`` (SIGTERM) on a running study: Python's default ended the process on the spot,
    with no line said and no cleanup of its own; now it is taken as an interrupt: one line, exit
    status 143 (128 + 15), no traceback, nothing published, and no worker left behind."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import egotrack.cli"], env=_env(), check=True)
    wait = max(4.0, 3.0 * (time.perf_counter() - t0))  # past the imports (see the tests above)
    p = subprocess.Popen([sys.executable, "-m", "egotrack.cli", "reproduce", "--trajectories", "200", "--workers", "2",
                          "--out", str(tmp_path / "out"), "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=_env())
    time.sleep(wait)
    children = [int(c) for c in Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()]
    assert children, "the run had no workers to test with"
    p.terminate()
    t_signal = time.perf_counter()
    _, err = p.communicate(timeout=120)
    # promptly: the running tasks are not waited for (it took 6-13 s, review; a container's stop gives 10 s)
    assert time.perf_counter() - t_signal < 5.0
    assert p.returncode == 143, err
    assert "egotrack: terminated (SIGTERM)" in err and "Traceback" not in err
    assert published(tmp_path / "out", "reproduce") is None
    deadline = time.perf_counter() + 30
    alive = children
    while alive and time.perf_counter() < deadline:
        time.sleep(0.2)
        alive = [c for c in alive if Path(f"/proc/{c}").exists() and "Z" not in _state(c)]
    assert not alive, f"workers {alive} outlived the terminated run"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_second_sigterm_ends_at_once_and_a_killed_worker_is_one_line(tmp_path):
    """A second SIGTERM 50 ms after the first had left egotrack waiting for its pool forever
    (review: the interrupt came inside the pool's shutdown); it now ends the process at once.
    A worker killed alone (SIGTERM to it, or the OOM killer's SIGKILL) had come back as the run
    "terminated" (the worker had inherited the command's handler) or as BrokenProcessPool's
    traceback: the worker now ends on SIGTERM, and the run says so in one line, exit 1."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import egotrack.cli"], env=_env(), check=True)
    wait = max(4.0, 3.0 * (time.perf_counter() - t0))  # past the imports (see the tests above)
    command = [sys.executable, "-m", "egotrack.cli", "reproduce", "--trajectories", "200", "--workers", "2", "--quiet"]
    p = subprocess.Popen([*command, "--out", str(tmp_path / "twice")], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, env=_env())
    time.sleep(wait)
    p.terminate()
    time.sleep(0.05)
    p.terminate()
    p.communicate(timeout=60)  # (it had hung here)
    assert p.returncode in (143, -signal.SIGTERM)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        out = tmp_path / f"worker-{sig}"
        p = subprocess.Popen([*command, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                             text=True, env=_env())
        time.sleep(wait)
        children = _pool_workers(p.pid)
        assert children, "the run had no workers to test with"
        os.kill(children[0], sig)
        _, err = p.communicate(timeout=120)
        assert p.returncode == 1, err
        assert "egotrack: error: a worker process ended abruptly" in err and "Traceback" not in err
        assert published(out, "reproduce") is None


def test_a_broken_pool_says_whether_a_worker_ended_or_its_result_could_not_be_read():
    """BrokenProcessPool also comes from a result the parent cannot unpickle (review): then the
    line gives that cause, not "killed"."""
    from concurrent.futures.process import BrokenProcessPool

    from egotrack.cli import _broken_pool

    assert "ended abruptly" in _broken_pool(BrokenProcessPool("gone"))
    exc = BrokenProcessPool("gone")
    exc.__cause__ = RuntimeError("Traceback ...\nTypeError: __init__() missing 1 required positional argument")
    text = _broken_pool(exc)
    assert "could not be read back" in text and "TypeError: __init__() missing" in text and "killed" not in text


def _die() -> None:
    os._exit(1)  # (a Dask worker killed while it runs its task)


@pytest.mark.skipif(importlib.util.find_spec("distributed") is None, reason="dask.distributed is not installed")
@pytest.mark.slow
def test_a_dask_worker_that_dies_running_a_task_is_one_line(monkeypatch, capsys):
    """Dask gives up on a task whose workers all died (KilledWorker): the command says so in one
    line, exit 1, not Dask's traceback (with its paragraph and link)."""
    import dask
    import distributed  # noqa: F401  (its defaults in dask's config first: set() below restores only what it changed)

    from egotrack import cli
    from egotrack.experiments.executors import make_executor, map_tasks

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), \
            make_executor("dask", 1) as executor, pytest.raises(Exception) as info:
        map_tasks(_die, [()], executor=executor)
    assert type(info.value).__name__ == "KilledWorker"

    def sweep(args):
        raise info.value

    monkeypatch.setattr(cli, "_sweep", sweep)
    assert cli.main(["sweep", "--param", "sensors.position_std_m=1"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith("egotrack: error: Dask gave up on a task after 1 worker died running it")
    assert "tcp://" in err and "https://" not in err
    monkeypatch.setattr(cli, "_sweep", lambda args: 1 / 0)  # any other error stays a traceback
    with pytest.raises(ZeroDivisionError):
        cli.main(["sweep", "--param", "sensors.position_std_m=1"])


def test_main_leaves_a_programs_own_sigterm_handler_alone():
    """Called from a program that handles SIGTERM itself, main keeps that handler (and restores
    Python's default after a command where it set its own)."""
    from egotrack.cli import main

    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    assert main(["reproduce", "--print-config"]) == 0
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL

    def own(signum, frame):
        pass

    signal.signal(signal.SIGTERM, own)
    try:
        assert main(["reproduce", "--print-config"]) == 0
        assert signal.getsignal(signal.SIGTERM) is own
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_ctrl_c_to_the_group_prints_no_traceback_and_a_killed_run_leaves_no_worker(tmp_path):
    """A terminal's Ctrl-C reaches the whole process group, pool workers too: exit 130, one line,
    no worker's traceback (4 of 5 tries printed one, found by review). And a run killed outright
    (SIGKILL) leaves no worker behind: they had sat idle, re-parented, for as long as one looked."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import egotrack.cli"], env=_env(), check=True)
    wait = max(4.0, 3.0 * (time.perf_counter() - t0))  # past the imports (see the test above)
    command = [sys.executable, "-m", "egotrack.cli", "reproduce", "--trajectories", "200", "--workers", "2", "--quiet"]
    p = subprocess.Popen([*command, "--out", str(tmp_path / "int")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env=_env(), start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    time.sleep(wait)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert "egotrack: interrupted" in err and "Traceback" not in err
    p = subprocess.Popen([*command, "--out", str(tmp_path / "kill")], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=_env())
    time.sleep(wait)
    children = Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()
    assert children, "the run had no workers to test with"
    p.kill()
    p.wait(timeout=30)
    deadline = time.perf_counter() + 30
    alive = [int(c) for c in children]
    while alive and time.perf_counter() < deadline:
        time.sleep(0.2)
        alive = [c for c in alive if Path(f"/proc/{c}").exists() and "Z" not in _state(c)]
    assert not alive, f"workers {alive} outlived their killed parent"


@pytest.mark.skipif(os.name == "nt", reason="fork and forkserver are POSIX start methods")
@pytest.mark.parametrize("method", ["fork", "spawn", "forkserver"])
def test_a_pool_works_under_every_start_method(method):
    """Under forkserver (Python 3.14's default on Linux) a worker's parent is the fork server, not
    egotrack: the check that egotrack lives had ended every worker as it started
    (BrokenProcessPool; review)."""
    r = _python(f"""
        import multiprocessing
        if __name__ == "__main__":
            multiprocessing.set_start_method({method!r})
            from egotrack.experiments.executors import process_pool
            with process_pool(2) as pool:
                print(list(pool.map(abs, [-1, -2, -3])))
        """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[1, 2, 3]"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("method", ["fork", "spawn", "forkserver"])
def test_a_killed_parent_leaves_no_worker_under_any_start_method(tmp_path, method):
    """Under forkserver a worker's parent is the fork server, which waits for its workers: a
    worker that watched getppid waited for it in turn, and a killed egotrack left both running
    for good (review). The workers now wait on multiprocessing's sentinel of egotrack."""
    script = tmp_path / "pool.py"
    script.write_text(textwrap.dedent(f"""
        import multiprocessing, os, time
        def pid(_):
            time.sleep(0.2)
            return os.getpid()
        if __name__ == "__main__":
            multiprocessing.set_start_method({method!r})
            from egotrack.experiments.executors import process_pool
            pool = process_pool(2)
            print(*sorted(set(pool.map(pid, range(8)))), flush=True)
            time.sleep(600)
        """))
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=_env())
    try:
        workers = [int(w) for w in p.stdout.readline().split()]
    finally:
        p.kill()
        p.wait(timeout=30)
    assert workers, "the pool ran no task"
    deadline = time.perf_counter() + 15
    alive = workers
    while alive and time.perf_counter() < deadline:
        time.sleep(0.1)
        alive = [w for w in alive if Path(f"/proc/{w}").exists() and "Z" not in _state(w)]
    for w in alive:  # (not left running after a failure)
        with contextlib.suppress(OSError):
            os.kill(w, signal.SIGKILL)
    assert not alive, f"workers {alive} outlived their killed parent ({method})"


@pytest.mark.skipif(os.name == "nt", reason="POSIX signals")
def test_a_worker_started_with_ctrl_c_ignored_keeps_it_ignored():
    """A run started as a background job (Ctrl-C ignored) went on through a Ctrl-C to its group,
    but its workers, given egotrack's quiet exit, ended and the run failed (review)."""
    r = _python("""
        import multiprocessing, os, signal
        def poke(x):
            os.kill(os.getpid(), signal.SIGINT)  # (as a Ctrl-C to the group reaches each worker)
            return x
        if __name__ == "__main__":
            multiprocessing.set_start_method("fork")
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            from egotrack.experiments.executors import process_pool
            with process_pool(1) as pool:
                print(list(pool.map(poke, [1, 2])))
        """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[1, 2]"


@pytest.mark.skipif(os.name == "nt", reason="fork")
def test_a_pool_first_used_from_a_thread_outlives_that_thread():
    """Workers are forked by the thread that first submits. Linux's parent-death signal, which
    fires when that thread ends, had ended them (BrokenProcessPool on the next task; review)."""
    r = _python("""
        import multiprocessing, threading, time
        if __name__ == "__main__":
            multiprocessing.set_start_method("fork")
            from egotrack.experiments.executors import process_pool
            with process_pool(1) as pool:
                t = threading.Thread(target=lambda: print(pool.submit(abs, -1).result(), flush=True))
                t.start()
                t.join()
                time.sleep(1.0)
                print(pool.submit(abs, -2).result())
        """)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["1", "2"]


def _pool_workers(pid: int) -> list[int]:
    """The pool workers among process *pid*'s children: not multiprocessing's resource tracker,
    which a run starts too (a test that killed it, taking it for a worker, waited for a whole
    run: it had been the first child listed once in CI)."""
    workers = []
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        with contextlib.suppress(OSError):
            if b"resource_tracker" not in Path(f"/proc/{child}/cmdline").read_bytes():
                workers.append(int(child))
    return workers


def _state(pid: int) -> str:
    """A process's state letter (Z: a zombie, gone but for its entry), "" if it is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return ""


# --- 4. loaders leak raw exceptions ------------------------------------------------------------------

def _comma_copy(tmp_path: Path) -> Path:
    dst = tmp_path / "route" / "40"
    shutil.copytree(COMMA, dst)
    for p in dst.rglob("*"):
        p.chmod(0o700 if p.is_dir() else 0o600)
    return dst


def _resave(path: Path, array: np.ndarray) -> None:
    with path.open("wb") as fh:
        np.save(fh, array)


@needs_comma
@pytest.mark.parametrize("columns", [2, 1, 0])
def test_comma2k19_gyro_with_fewer_than_three_columns_is_named(tmp_path, columns):
    seg = _comma_copy(tmp_path)
    f = seg / "processed_log" / "IMU" / "gyro" / "value"
    gyro = np.load(f)
    _resave(f, gyro[:, 0] if columns == 0 else gyro[:, :columns])
    with pytest.raises(RecordingError, match=r"IMU/gyro/value: has shape .*column 2.*at least 3 column"):
        load(seg)


@needs_comma
@pytest.mark.parametrize("signal_name", ["CAN/speed", "IMU/gyro"])
def test_comma2k19_all_nan_speed_or_gyro_is_named(tmp_path, signal_name):
    seg = _comma_copy(tmp_path)
    f = seg / "processed_log" / signal_name / "value"
    _resave(f, np.load(f) * np.nan)
    with pytest.raises(RecordingError, match=f"{signal_name}/value: column .* 0 finite sample"):
        load(seg)


@needs_av2
@pytest.mark.parametrize("stamp, message", [
    (0, "spans .* s \\(from 0 to"), (np.iinfo(np.int64).max, "spans"), (-5, "has a negative stamp -5"),
])
def test_av2_pose_stamp_zero_or_int64_max_is_named(tmp_path, stamp, message):
    import pyarrow as pa
    import pyarrow.feather as feather

    log = tmp_path / "log"
    shutil.copytree(AV2_LOG, log)
    path = log / "city_SE3_egovehicle.feather"
    table = feather.read_table(path)
    stamps = table.column("timestamp_ns").to_numpy().copy()
    stamps[len(stamps) // 2] = stamp
    feather.write_feather(table.set_column(0, "timestamp_ns", pa.array(stamps)), path)
    with pytest.raises(RecordingError, match=f"city_SE3_egovehicle.feather: column 'timestamp_ns' {message}"):
        load(log)


@needs_av2
@pytest.mark.parametrize("file", ["city_SE3_egovehicle.feather", "annotations.feather"])
def test_av2_uint64_stamps_beyond_int64_do_not_wrap(tmp_path, file):
    """uint64 stamps >= 2^63 used to wrap silently into negative times."""
    import pyarrow as pa
    import pyarrow.feather as feather

    log = tmp_path / "log"
    shutil.copytree(AV2_LOG, log)
    table = feather.read_table(log / file)
    i = table.column_names.index("timestamp_ns")
    stamps = table.column(i).to_numpy().astype(np.uint64) + np.uint64(2**63)
    feather.write_feather(table.set_column(i, "timestamp_ns", pa.array(stamps)), log / file)
    with pytest.raises(RecordingError, match=f"{file}: column 'timestamp_ns' has stamp .* >= 2\\^63"):
        load(log)


@needs_av2
def test_av2_uint64_stamps_below_int64_still_load(tmp_path):
    """The check does not refuse valid unsigned stamps: same ego times as the int64 original."""
    import pyarrow as pa
    import pyarrow.feather as feather

    log = tmp_path / "log"
    shutil.copytree(AV2_LOG, log)
    path = log / "city_SE3_egovehicle.feather"
    table = feather.read_table(path)
    feather.write_feather(table.set_column(0, "timestamp_ns", pa.array(
        table.column(0).to_numpy().astype(np.uint64))), path)
    np.testing.assert_array_equal(load(log).ego.t, load(AV2_LOG).ego.t)


@needs_ngsim
@pytest.mark.parametrize("field, pattern, replacement", [
    ("velocity", r"(<velocity>\s*<exact>)[^<]*", r"\g<1>1e300"),
    ("position x", r"(<position>\s*<point>\s*<x>)[^<]*", r"\g<1>1e300"),
    ("orientation", r"(<orientation>\s*<exact>)[^<]*", r"\g<1>-1e300"),
    ("time", r"(<time>\s*<exact>)[^<]*", r"\g<1>1e300"),
    ("timeStepSize", r'timeStepSize="[^"]*"', 'timeStepSize="1e-300"'),
])
def test_commonroad_errors_name_the_file_and_field(tmp_path, field, pattern, replacement):
    """Out-of-range values used to surface later as "x_ego: non-finite ..." from the filters."""
    import re

    bad = tmp_path / "bad.xml"
    bad.write_text(re.sub(pattern, replacement, NGSIM_SMALL.read_text(encoding="utf-8"), count=1), encoding="utf-8")
    with pytest.raises(RecordingError, match=f"{re.escape(str(bad))}: (obstacle \\d+ state \\d+: )?{field}"):
        load(bad)


def test_local_derivatives_of_a_degenerate_window_are_nan_not_linalgerror():
    from egotrack.recordings import local_poly_derivatives

    t = np.array([0.0, 0.0, 0.0, 1.0, 2.0, 3.0])  # a window of three equal stamps: singular
    d1, d2 = local_poly_derivatives(t, t**2, 0.25)
    assert np.isnan(d1[0]) and np.isnan(d2[0])
    np.testing.assert_allclose(d1[3:], 2 * t[3:], atol=1e-9)  # exact for a parabola elsewhere
    np.testing.assert_allclose(d2[3:], 2.0, atol=1e-9)


# --- 5. (the lead's part) and 7. configuration and CLI tracebacks ------------------------------------

def test_sensor_r_is_validated():
    """A negative or NaN R used to be accepted: the noise levels and R itself are checked."""
    from dataclasses import replace

    from egotrack.sensors import radar, relative_position

    m = et.relative_model("C")
    for sigma in (-1.0, float("nan"), 0.0):
        with pytest.raises(InputError, match="sigma"):
            relative_position(m, sigma)
    with pytest.raises(InputError, match="sigma"):
        radar(m, 1.0, float("inf"), 0.1)
    sensor = relative_position(m, 1.0)
    for R in (-np.eye(2), np.full((2, 2), np.nan), np.array([[1.0, 2.0], [2.0, 1.0]]), np.eye(3)):
        with pytest.raises(InputError, match="R"):
            replace(sensor, R=R)


def test_initialize_two_point_with_dt_text_is_an_input_error():
    from egotrack.filters import initialize_two_point

    m = et.relative_model("A")
    with pytest.raises(InputError, match="dt"):
        initialize_two_point(m, np.zeros((1, 2)), np.ones((1, 2)), "0.1", np.zeros((1, 6)), np.eye(2))


@pytest.mark.parametrize("content", [
    "trajectories = 2\n".encode("utf-16"), b"\x00\xff\xfe\x89PNG\r\n", b"seed = 0\n" + b"\xc3",
])
def test_non_utf8_config_is_a_config_error(tmp_path, content, capsys):
    path = tmp_path / "c.toml"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(path)
    assert main(["reproduce", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "not UTF-8" in capsys.readouterr().err


@pytest.mark.parametrize("dt", [1e-300, 1e-6])
def test_tiny_dt_is_a_config_error_not_an_endless_run(dt):
    with pytest.raises(ConfigError, match="dt_s.*at most"):
        load_config().replace(dt_s=dt)


@pytest.mark.parametrize("q", [1e12, 1e30, float("inf")])
def test_huge_jerk_noise_is_a_config_error(q):
    """jerk_noise >= 1e30 used to give a negative ANIS and Infinity in results.json."""
    from egotrack.experiments.config import FilterConfig

    with pytest.raises(ConfigError, match="jerk_noise"):
        FilterConfig(jerk_noise=q)


def test_evaluate_seed_minus_one_is_a_config_error(tmp_path, capsys):
    xml = _commonroad(tmp_path / "s.xml", "s")
    assert main(["evaluate", str(xml), "--seed", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "seed" in capsys.readouterr().err


# --- 6. observability -------------------------------------------------------------------------------

def test_observability_without_model_c_runs(tmp_path, capsys):
    """models = ["A", "B"] used to crash with KeyError 'exact/C' after the full run."""
    cfg = tmp_path / "ab.toml"
    cfg.write_text('duration_s = 2.0\nmodels = ["A", "B"]\n')
    assert main(["observability", "--config", str(cfg), "--trajectories", "2", "--out", str(tmp_path / "o"),
                 "--workers", "1", "--quiet"]) == 0
    data = json.loads((tmp_path / "o" / "observability.json").read_text())
    assert [r["model"] for r in data["study"]] == ["A", "B"]
    assert data["stopping"] == {} and data["global_vs_relative"]["relative_model"] == "B"
    assert "relative B" in capsys.readouterr().out


def _strict_json(text: str):
    def refuse(token):
        raise AssertionError(f"{token} in JSON")

    return json.loads(text, parse_constant=refuse)


def test_observability_short_duration_writes_null_not_nan(tmp_path):
    """A short duration_s used to write NaN into observability.json (the stopping windows)."""
    cfg = tmp_path / "short.toml"
    cfg.write_text("duration_s = 2.0\n")
    assert main(["observability", "--config", str(cfg), "--trajectories", "2", "--out", str(tmp_path / "o"),
                 "--workers", "1", "--quiet"]) == 0
    data = _strict_json((tmp_path / "o" / "observability.json").read_text())
    stop = data["stopping"]["exact/C"]
    assert stop["error_after_m"] is None and stop["error_standstill_m"] is None
    assert stop["windows_not_reached"] == ["standstill", "after"]
    assert stop["error_before_m"] > 0


# --- 8. sweep table ---------------------------------------------------------------------------------

def test_sweep_table_aligns_models_with_their_columns():
    """--param 'models=[A];[B,C]' used to print B's numbers under model A."""
    from egotrack.experiments.sweep import format_table, parse_param, run_sweep

    base = load_config(trajectories=1).replace(duration_s=1.0)
    name, values = parse_param("models=[A];[B,C]", base)
    result = run_sweep(base, {name: values}, 1)
    lines = format_table(result).splitlines()
    header, rows = lines[1], lines[2:]
    ends = {m: header.index(f"model {m}") + len(f"model {m}") for m in "ABC"}

    def cell(row, m):
        start = ends[m] - 22
        return row[start:ends[m]].strip()

    table = {(r["point"], r["model"]): r for r in result.table() if r["variant"] == "exact"}
    for point, row in enumerate(rows):
        for m in "ABC":
            if (point, m) in table:
                assert cell(row, m).startswith(f"{table[point, m]['av_max_error_m_mean']:.2f}±"), (point, m, row)
            else:
                assert cell(row, m) == "—", (point, m, row)


# --- 9. results.json: determinism and valid JSON ----------------------------------------------------

def test_two_reproduce_runs_write_byte_identical_results_json(tmp_path):
    """results.json used to hold the wall-clock seconds: now in timings.json."""
    cfg = tmp_path / "short.toml"
    cfg.write_text("duration_s = 1.0\n")
    for run in ("a", "b"):
        assert main(["reproduce", "--config", str(cfg), "--trajectories", "2", "--out", str(tmp_path / run),
                     "--workers", "1", "--no-figures", "--quiet"]) == 0
    a, b = (tmp_path / "a" / "results.json").read_bytes(), (tmp_path / "b" / "results.json").read_bytes()
    assert a == b
    assert "seconds" not in _strict_json(a.decode())
    assert _strict_json((tmp_path / "a" / "timings.json").read_text())["seconds"] > 0
    assert set(published(tmp_path / "a", "reproduce")) == {"errors.csv", "report.md", "timings.json", "results.json"}


def test_json_writer_never_writes_nan_or_infinity():
    data = {"a": float("nan"), "b": [1.0, float("inf"), np.float64(-np.inf)], "c": {"d": np.float32("nan")},
            "e": np.int64(3), "f": None}
    out = _strict_json(json_text(data))
    assert out["a"] is None and out["b"] == [1.0, None, None] and out["c"] == {"d": None} and out["e"] == 3
    assert out["non_finite"] == {"a": "nan", "b[1]": "inf", "b[2]": "-inf", "c.d": "nan"}
    assert "non_finite" not in _strict_json(json_text({"x": 1.5}))
    assert math.isclose(_strict_json(json_text({"x": 0.1}))["x"], 0.1)


def test_error_messages_name_what_failed_without_tracebacks(tmp_path):
    """The CLI turns every egotrack error into one line and exit code 2 (no traceback)."""
    r = subprocess.run([sys.executable, "-m", "egotrack.cli", "reproduce", "--out", ""], capture_output=True,
                       text=True, env=_env(), timeout=300, cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "--out" in r.stderr
    assert list(tmp_path.iterdir()) == []
    assert issubclass(OutputError, EgotrackError) and issubclass(CacheError, EgotrackError)


# --- stale cache entries: survey and prune ----------------------------------------------------------

def _stale_header(name: str) -> str:
    return f"# egotrack-cache 1 name={name} generator=00000000000000000000 sha256=0\n"


def _cache_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "cache"
    folder.mkdir(mode=0o700)
    pyc = folder / "__pycache__"
    pyc.mkdir()
    assert cache.write_verified(folder / "current.json", "{}")  # this generator's entries
    assert cache.write_verified(folder / "egotrack_kernels_current.py", "x = 1\n")
    (folder / "stale.json").write_text(_stale_header("stale.json") + "{}")  # an earlier generator's
    (folder / "egotrack_kernels_stale.py").write_text(_stale_header("egotrack_kernels_stale.py") + "x = 1\n")
    for module in ("current", "stale", "gone"):  # numba's files; "gone" has no module any more
        for ext in ("nbi", "1.nbc"):
            (pyc / f"egotrack_kernels_{module}.step-3.py311.{ext}").write_bytes(b"numba")
    (folder / "notes.txt").write_text("not ours")
    (folder / "egotrack_kernels_nohead.py").write_text("x = 1\n")  # our name, no header: not ours either
    (pyc / "other.cpython-311.pyc").write_bytes(b"pyc")
    old, new = folder / ".tmp-old.py", folder / ".tmp-new.py"  # a killed write, and one in progress
    old_record, new_record = pyc / ".tmp-old.sha256", pyc / ".tmp-new.sha256"  # the same of the numba guard's records
    for path in (old, new, old_record, new_record):
        path.write_text("half")
    for path in (old, old_record):
        os.utime(path, (time.time() - 7200, time.time() - 7200))
    return folder


def test_prune_removes_only_entries_of_other_generators_and_their_numba_files(tmp_path):
    folder = _cache_folder(tmp_path)
    before = cache.survey(folder)
    assert (before.entries, before.stale, before.removed) == (4, 2, 0)
    assert before.stale_bytes < before.bytes
    assert (folder / "stale.json").exists()  # survey alone removes nothing
    report = cache.prune(folder)
    # 2 entries, their 2 numba files, 2 of "gone", 2 temporary files of killed writes
    assert report.stale == 2 and report.removed == 2 + 2 + 2 + 2
    left = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    assert left == [".tmp-new.py", "__pycache__/.tmp-new.sha256",
                    "__pycache__/egotrack_kernels_current.step-3.py311.1.nbc",
                    "__pycache__/egotrack_kernels_current.step-3.py311.nbi", "__pycache__/other.cpython-311.pyc",
                    "current.json", "egotrack_kernels_current.py", "egotrack_kernels_nohead.py", "notes.txt"]
    assert cache.read_verified(folder / "current.json") == "{}"
    after = cache.survey(folder)
    assert (after.entries, after.stale, after.stale_bytes) == (2, 0, 0)


def test_prune_refuses_an_untrusted_folder_and_the_cli_reports(tmp_path, monkeypatch, capsys):
    folder = _cache_folder(tmp_path)
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(folder))
    monkeypatch.delenv("EGOTRACK_CACHE_SHARED", raising=False)
    assert main(["cache"]) == 0
    assert "4 entries" in capsys.readouterr().out and (folder / "stale.json").exists()
    assert main(["cache", "--prune"]) == 0
    assert "removed 8 file(s)" in capsys.readouterr().out and not (folder / "stale.json").exists()
    folder.chmod(0o777)
    try:
        with pytest.raises(cache.CacheError, match="writable by others"):
            cache.prune(folder)
        assert main(["cache", "--prune"]) == 2
        assert "writable by others" in capsys.readouterr().err
    finally:
        folder.chmod(0o700)
    monkeypatch.setenv("EGOTRACK_CACHE_DIR", "")
    assert main(["cache"]) == 0 and "disabled" in capsys.readouterr().out


def test_hand_written_functions_compile_without_a_writable_numba_cache(monkeypatch):
    """_jit.cached_njit: where numba finds no writable place for its cache (it raises RuntimeError
    for cache=True), the function is compiled for this process only and gives the same numbers."""
    import numba

    from egotrack import _jit

    real = numba.njit
    asked = []

    def njit(*args, **kwargs):
        asked.append(kwargs.get("cache", False))
        if kwargs.get("cache"):
            raise RuntimeError("cannot cache function: no locator available")
        return real(*args, **kwargs)

    monkeypatch.setattr(_jit.numba, "njit", njit)

    def twice(a):  # pragma: no cover - compiled
        return 2.0 * a

    fn = _jit.cached_njit(numba.float64(numba.float64), twice)
    assert asked[:2] == [True, False] and fn(1.5) == 3.0  # (numba calls njit itself while compiling)
