"""Hypothesis fuzz of the public API with a fixed budget (issue 13): models, filters, sensors, the
recording loaders on mutated copies of the shared recordings (written to tmp), configuration
parsing, and the output and cache rules. The invariant everywhere: a result that is right (finite,
of the documented shape) or an ``EgotrackError`` that says what was wrong — never another
exception, never a non-finite number from finite input of moderate size.

Budget: ``derandomize=True`` (the same cases on every run, so CI is not flaky) and the
``max_examples`` of each test below; about 770 cases in all (docs/reliability.md).
"""

import contextlib
import itertools
import json
import math
import os
import shutil
import string
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import egotrack as et
from egotrack.codegen.cache import cached_text, read_verified
from egotrack.errors import EgotrackError
from egotrack.experiments.config import parse_config
from egotrack.experiments.outputs import OutputError, json_text, published, safe_name, write_atomically
from egotrack.experiments.sweep import parse_param
from egotrack.filters import Gaussian, relative_ekf
from egotrack.recordings import load
from egotrack.sensors import radar, relative_position
from egotrack.symbolic.serialize import dumps, loads
from shared_data import AV2_LOGS, COMMA, HAS_PYARROW, NGSIM_DIR

_FOLDERS = itertools.count()


def fuzz(n: int):
    return settings(max_examples=n, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large])


floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
moderate = st.floats(-50.0, 50.0, allow_nan=False)


# --- models ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def models():
    return {name: et.relative_model(name) for name in "ABC"}


@fuzz(60)
@given(name=st.sampled_from("ABC"), n=st.integers(1, 4), data=st.data())
def test_fuzz_model_transition_and_linearize(models, name, n, data):
    """Finite states of moderate size and 0 < dt <= 1 s: finite results of the documented shapes;
    a non-finite entry or a bad dt: an EgotrackError (never accepted, never another exception)."""
    m = models[name]
    bad = data.draw(st.booleans())
    elements = floats if bad else moderate
    x = np.array(data.draw(st.lists(st.lists(elements, min_size=m.n, max_size=m.n), min_size=n, max_size=n)))
    xe = np.array(data.draw(st.lists(st.lists(moderate, min_size=6, max_size=6), min_size=n, max_size=n)))
    dt = data.draw(st.floats(1e-3, 1.0) if not bad else st.one_of(floats, st.floats(-1, 1)))
    try:
        f = m.transition(x, xe, dt)
        F, A, B, G = m.linearize(x, xe, dt)
    except EgotrackError:
        assert bad, "refused a good input"
        return
    assert np.all(np.isfinite(x)) and np.isfinite(dt) and dt > 0, "accepted a non-finite input"
    assert f.shape == (n, m.n) and F.shape == (n, m.n) and A.shape == (n, m.n, m.n)
    assert B.shape == (n, m.n, m.n_ego) and G.shape == (n, m.n, m.n_noise)
    if not bad:
        for a in (f, F, A, B, G):
            assert np.all(np.isfinite(a))


@fuzz(30)
@given(shape=st.lists(st.integers(0, 7), min_size=0, max_size=3), name=st.sampled_from("ABC"))
def test_fuzz_model_shapes_are_checked(models, shape, name):
    m = models[name]
    x = np.zeros(shape)
    try:
        out = m.transition(x, np.zeros((x.shape[0] if x.ndim == 2 else 1, 6)), 0.1)
    except EgotrackError:
        return
    assert x.ndim == 2 and x.shape[1] == m.n and x.shape[0] >= 1 and out.shape == x.shape


# --- sensors and filters --------------------------------------------------------------------------

@fuzz(40)
@given(data=st.data(), n=st.integers(1, 3))
def test_fuzz_radar_measurement_is_finite_away_from_the_ego(models, data, n):
    """Radar range, azimuth and range rate are finite for targets at least 0.1 m from the ego
    (at range 0 azimuth and range rate are undefined: see docs/reliability.md)."""
    m = models["C"]
    sensor = radar(m, 0.5, 0.01, 0.2)
    r = np.array(data.draw(st.lists(st.floats(0.1, 200.0), min_size=n, max_size=n)))
    phi = np.array(data.draw(st.lists(st.floats(-math.pi, math.pi), min_size=n, max_size=n)))
    rest = np.array(data.draw(st.lists(st.lists(moderate, min_size=4, max_size=4), min_size=n, max_size=n)))
    x = np.column_stack([r * np.cos(phi), r * np.sin(phi), rest])
    xe = np.array(data.draw(st.lists(st.lists(moderate, min_size=6, max_size=6), min_size=n, max_size=n)))
    h, H, H_aux = sensor.evaluate(x, xe)
    assert h.shape == (n, 3) and np.all(np.isfinite(h)) and np.all(np.isfinite(H)) and np.all(np.isfinite(H_aux))
    np.testing.assert_allclose(h[:, 0], np.hypot(x[:, 0], x[:, 1]), rtol=1e-12)


@fuzz(40)
@given(data=st.data(), name=st.sampled_from("ABC"), n=st.integers(1, 3))
def test_fuzz_filter_step_keeps_a_finite_psd_state(models, data, name, n):
    """predict + update with a position sensor from any finite, moderate state and PSD P: a finite
    state with a symmetric PSD covariance and NIS >= 0, or an EgotrackError."""
    m = models[name]
    ekf = relative_ekf(m, np.diag([1.0 if name == "C" else 325.0] * (m.n_noise - 2) + [0.01, 1.0]))
    sensor = relative_position(m, data.draw(st.floats(0.05, 5.0)))
    x = np.array(data.draw(st.lists(st.lists(moderate, min_size=m.n, max_size=m.n), min_size=n, max_size=n)))
    L = np.array(data.draw(st.lists(st.lists(st.floats(-3, 3), min_size=m.n * m.n, max_size=m.n * m.n),
                                    min_size=n, max_size=n))).reshape(n, m.n, m.n)
    P = L @ np.swapaxes(L, 1, 2) + 1e-3 * np.eye(m.n)
    xe = np.array(data.draw(st.lists(st.lists(moderate, min_size=6, max_size=6), min_size=n, max_size=n)))
    z = np.array(data.draw(st.lists(st.lists(moderate, min_size=2, max_size=2), min_size=n, max_size=n)))
    dt = data.draw(st.floats(1e-3, 0.5))
    try:
        pred = ekf.predict(Gaussian(x, P), dt, x_ego=xe, P_ego=np.tile(np.diag([0, 0, 1e-4, 1e-4, 0.01, 0.04]),
                                                                     (n, 1, 1)))
        upd = ekf.update(pred, z, sensor)
    except EgotrackError:
        return
    for g in (pred, upd.state):
        assert np.all(np.isfinite(g.x)) and np.all(np.isfinite(g.P))
        np.testing.assert_allclose(g.P, np.swapaxes(g.P, 1, 2), atol=1e-9 * (1 + np.abs(g.P).max()))
        assert np.all(np.linalg.eigvalsh(g.P) > -1e-9 * (1 + np.abs(g.P).max()))
    assert np.all(upd.nis >= 0)


@fuzz(30)
@given(entries=st.lists(floats, min_size=4, max_size=4), spd=st.booleans())
def test_fuzz_sensor_noise_covariance(models, entries, spd):
    """A well-conditioned symmetric positive definite R is accepted; whatever is accepted is finite,
    symmetric and positive definite (negative, NaN, asymmetric R are refused)."""
    from dataclasses import replace

    sensor = relative_position(models["A"], 1.0)
    R = np.array(entries).reshape(2, 2)
    if spd:
        L = np.clip(np.nan_to_num(R), -10, 10)
        R = L @ L.T + np.eye(2)
    try:
        replace(sensor, R=R)
    except EgotrackError:
        assert not spd, R
        return
    assert np.all(np.isfinite(R)) and np.allclose(R, R.T) and np.linalg.eigvalsh((R + R.T) / 2).min() > 0


# --- recording loaders on mutated copies ------------------------------------------------------------

def _mutate_bytes(raw: bytes, data) -> bytes:
    kind = data.draw(st.sampled_from(["truncate", "flip", "insert", "empty", "zero-run"]))
    if kind == "empty" or not raw:
        return b""
    i = data.draw(st.integers(0, len(raw) - 1))
    if kind == "truncate":
        return raw[:i]
    if kind == "flip":
        return raw[:i] + bytes([raw[i] ^ data.draw(st.integers(1, 255))]) + raw[i + 1:]
    if kind == "insert":
        return raw[:i] + data.draw(st.binary(min_size=1, max_size=16)) + raw[i:]
    return raw[:i] + bytes(min(64, len(raw) - i)) + raw[i + 64:]


def _loads_or_names_the_problem(path: Path) -> None:
    """The loader's contract: a Recording, or a RecordingError (an EgotrackError) naming a path."""
    try:
        rec = load(path)
    except EgotrackError as exc:
        assert str(path.name) in str(exc) or str(path) in str(exc) or "recording" in str(exc), str(exc)
        return
    assert rec.t.ndim == 1 and np.all(np.diff(rec.t) > 0)
    if rec.ego is not None:
        assert np.all(np.diff(rec.ego.t) > 0)
    for tr in rec.targets.values():
        assert np.all(np.isfinite(tr.t)) and np.all(np.isfinite(tr.x)) and np.all(np.isfinite(tr.y))


NUMBER_VALUES = ["nan", "inf", "-inf", "1e308", "-1e308", "", "abc", "0", "-0", "1e-300", "12.5", "1e7", "3"]


@pytest.fixture(scope="module")
def small_commonroad(tmp_path_factory):
    src = NGSIM_DIR / "USA_US101-3_3_T-1.xml"
    if not src.exists():
        pytest.skip(f"CommonRoad file not found at {src}")
    root = ET.parse(src).getroot()
    keep = 0
    for e in list(root):  # a compact copy: the first 4 dynamic obstacles, no map
        if e.tag in ("obstacle", "dynamicObstacle") and keep < 4 and (e.findtext("role") or "dynamic") == "dynamic":
            keep += 1
        else:
            root.remove(e)
    path = tmp_path_factory.mktemp("commonroad") / "base.xml"
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path


@fuzz(60)
@given(data=st.data())
def test_fuzz_commonroad_loader_on_mutated_copies(small_commonroad, tmp_path, data):
    text = small_commonroad.read_text(encoding="utf-8")
    path = tmp_path / f"m{data.draw(st.integers(0, 10**6))}.xml"
    if data.draw(st.booleans()):  # a field's value replaced
        import re

        fields = list(re.finditer(r">([-+0-9.eE]+)<", text))
        k = data.draw(st.integers(0, len(fields) - 1))
        value = data.draw(st.sampled_from(NUMBER_VALUES) | st.floats(allow_nan=True).map(repr))
        text = text[:fields[k].start(1)] + value + text[fields[k].end(1):]
        path.write_text(text, encoding="utf-8")
    else:
        path.write_bytes(_mutate_bytes(text.encode(), data))
    _loads_or_names_the_problem(path)


@pytest.fixture(scope="module")
def comma_copy(tmp_path_factory):
    if not COMMA.exists():
        pytest.skip(f"comma2k19 segment not found at {COMMA}")
    dst = tmp_path_factory.mktemp("comma") / "route" / "40"
    shutil.copytree(COMMA, dst)
    for p in dst.rglob("*"):
        p.chmod(0o700 if p.is_dir() else 0o600)
    files = sorted(p for p in dst.rglob("*") if p.is_file())
    return dst, files, _Originals({p: p.read_bytes() for p in files})


class _Originals(dict):
    """The files' original bytes (a short repr for Hypothesis' failure reports)."""

    def __repr__(self) -> str:
        return f"<original bytes of {len(self)} files>"


def _random_array(data) -> np.ndarray:
    shape = data.draw(st.lists(st.integers(0, 5), min_size=0, max_size=3))
    dtype = data.draw(st.sampled_from(["f8", "f4", "i8", "u1", "bool", "U3", "c16"]))
    values = data.draw(st.lists(floats, min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    with np.errstate(all="ignore"):
        return np.array(values, dtype="f8").reshape(shape).astype(dtype) if dtype != "U3" else \
            np.array([str(v) for v in values], dtype="U3").reshape(shape)


@fuzz(60)
@given(data=st.data())
def test_fuzz_comma2k19_loader_on_mutated_copies(comma_copy, data):
    root, files, original = comma_copy
    target = data.draw(st.sampled_from(files))
    try:
        kind = data.draw(st.sampled_from(["bytes", "array", "nan", "scale", "delete"]))
        if kind == "bytes":
            target.write_bytes(_mutate_bytes(original[target], data))
        elif kind == "delete":
            target.unlink()
        else:
            a = np.load(target, allow_pickle=False) if kind != "array" else _random_array(data)
            if kind == "nan" and a.dtype.kind == "f" and a.size:
                a = a.copy()
                a.flat[data.draw(st.integers(0, a.size - 1))] = np.nan
            elif kind == "scale" and a.dtype.kind in "fi" and a.size:
                a = a * data.draw(st.sampled_from([0, -1, 1e300, 1e-300]))
            with target.open("wb") as fh:
                np.save(fh, a)
        _loads_or_names_the_problem(root)
    finally:
        target.write_bytes(original[target])


@pytest.fixture(scope="module")
def av2_copy(tmp_path_factory):
    log = AV2_LOGS / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
    if not (log.exists() and HAS_PYARROW):
        pytest.skip("AV2 test log or pyarrow missing")
    dst = tmp_path_factory.mktemp("av2") / log.name
    shutil.copytree(log, dst)
    files = [dst / "city_SE3_egovehicle.feather", dst / "annotations.feather"]
    return dst, files, _Originals({p: p.read_bytes() for p in files})


@fuzz(40)
@given(data=st.data())
def test_fuzz_av2_loader_on_mutated_copies(av2_copy, data):
    import pyarrow as pa
    import pyarrow.feather as feather

    root, files, original = av2_copy
    target = data.draw(st.sampled_from(files))
    try:
        if data.draw(st.booleans()):
            target.write_bytes(_mutate_bytes(original[target], data))
        else:
            table = feather.read_table(target)
            i = data.draw(st.integers(0, table.num_columns - 1))
            col = table.column(i).to_numpy(zero_copy_only=False).copy()
            kind = data.draw(st.sampled_from(["drop", "null", "value", "type"]))
            if kind == "drop":
                table = table.remove_column(i)
            elif kind == "null":
                table = table.set_column(i, table.column_names[i], pa.nulls(len(col), type=table.column(i).type))
            elif kind == "value" and col.dtype.kind in "iuf":
                j = data.draw(st.integers(0, len(col) - 1))
                v = data.draw(floats if col.dtype.kind == "f" else st.sampled_from(
                    [0, -1, np.iinfo(np.int64).max, np.iinfo(np.int64).min]))
                col[j] = v
                table = table.set_column(i, table.column_names[i], pa.array(col))
            else:
                table = table.set_column(i, table.column_names[i], pa.array(col.astype(str)))
            feather.write_feather(table, target)
        _loads_or_names_the_problem(root)
    finally:
        target.write_bytes(original[target])


# --- configuration ----------------------------------------------------------------------------------

FIELD_NAMES = ["seed", "trajectories", "duration_s", "dt_s", "models", "variants", "scenario", "sensors", "filters",
               "kind", "targets", "position_std_m", "jerk_noise", "initialization", "colour"]
toml_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10**20, 10**20) | floats | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.sampled_from(FIELD_NAMES), inner, max_size=3),
    max_leaves=8)


@fuzz(80)
@given(data=st.dictionaries(st.sampled_from(FIELD_NAMES), toml_values, max_size=5))
def test_fuzz_config_parsing(data):
    """Any mapping: a validated StudyConfig, or a ConfigError naming the field."""
    try:
        cfg = parse_config(data)
    except EgotrackError as exc:
        assert str(exc)
        return
    assert cfg.steps >= 3 and cfg.trajectories >= 1 and cfg.dt_s > 0
    assert parse_config(cfg.to_dict()) == cfg  # what it accepted round-trips


@fuzz(50)
@given(text=st.text(alphabet=string.printable + "äé\x00", max_size=80))
def test_fuzz_config_text_and_sweep_parameters(tmp_path, text):
    from egotrack.experiments.config import load_config

    path = tmp_path / "c.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    with contextlib.suppress(EgotrackError):
        load_config(path)
    try:
        _name, values = parse_param(text)
    except EgotrackError:
        return
    assert isinstance(values, list) and values


# --- outputs and the cache -----------------------------------------------------------------------------

@fuzz(80)
@given(text=st.text(max_size=120))
def test_fuzz_safe_name_is_one_safe_path_component(tmp_path, text):
    name = safe_name(text)
    assert name and name not in (".", "..") and not name.startswith(".") and len(name) <= 100
    assert "/" not in name and "\\" not in name and "\x00" not in name and os.sep not in name
    assert (tmp_path / name).resolve().parent == tmp_path.resolve()


json_data = st.recursive(st.none() | st.booleans() | st.integers() | floats | st.text(max_size=5),
                         lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                                     max_size=4), max_leaves=12)


@fuzz(60)
@given(data=st.dictionaries(st.text(max_size=4), json_data, max_size=4))
def test_fuzz_json_text_is_strict_json(data):
    def refuse(token):
        raise AssertionError(f"{token} in JSON")

    out = json.loads(json_text(data), parse_constant=refuse)
    assert isinstance(out, dict)
    for key, value in data.items():
        if isinstance(value, float) and math.isfinite(value) and key != "non_finite":
            assert out[key] == value


exprs = st.recursive(
    st.sampled_from([sp.Symbol("x", real=True), sp.Symbol("v", nonnegative=True), sp.Symbol("dt", positive=True),
                     sp.Integer(2), sp.Rational(-3, 7), sp.Float(0.125), sp.pi]),
    lambda inner: st.one_of(st.tuples(inner, inner).map(lambda a: a[0] + a[1]),
                            st.tuples(inner, inner).map(lambda a: a[0] * a[1]),
                            st.tuples(inner, st.integers(-3, 3)).map(lambda a: a[0] ** a[1]),
                            inner.map(sp.sin), inner.map(sp.cos), st.tuples(inner, inner).map(lambda a: sp.atan2(*a))),
    max_leaves=10)


@fuzz(60)
@given(e=exprs)
def test_fuzz_stored_expressions_round_trip(e):
    assert loads(dumps(e)) == e


@fuzz(40)
@given(edits=st.lists(st.tuples(st.integers(0, 10**5), st.binary(max_size=4)), min_size=1, max_size=3))
def test_fuzz_edited_cache_entries_are_never_returned(tmp_path, monkeypatch, edits):
    """Any byte edit of a stored entry: the built text comes back (with a warning), never the
    edited one."""
    import warnings

    monkeypatch.setenv("EGOTRACK_CACHE_DIR", str(tmp_path / "c"))
    good = "def transition(x):\n    return (x * 2.0,)\n"
    cached_text("k", ".py", lambda: good)
    path = tmp_path / "c" / "k.py"
    raw = bytearray(path.read_bytes())
    for pos, new in edits:
        pos %= len(raw)
        raw[pos:pos + len(new)] = new
    path.write_bytes(bytes(raw))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert cached_text("k", ".py", lambda: good) == good
        assert read_verified(path) == good


@fuzz(40)
@given(runs=st.lists(st.tuples(st.sets(st.sampled_from(["a.png", "b.png", "errors.csv", "report.md"])),
                               st.sampled_from([None, "report.md", "a.png"])), min_size=1, max_size=4))
def test_fuzz_publishing_is_all_or_nothing(tmp_path, runs):
    """A sequence of publishes, some with a blocked name: after each, the folder's set is exactly
    the last successful run's files (old figures included only if that run wrote them)."""
    out = tmp_path / f"o{next(_FOLDERS)}"  # tmp_path is shared by the examples: a fresh folder each
    last = None
    for i, (names, blocked) in enumerate(runs):
        files = [*sorted(names), "results.json"]
        if blocked and (out / blocked).is_file():
            (out / blocked).unlink()
        if blocked:
            (out / blocked).mkdir(parents=True, exist_ok=True)

        def write(tmp, files=files, i=i):
            for f in files:
                (tmp / f).write_text(f"run {i}")
            return files

        try:
            write_atomically(out, write, "reproduce")
            last = dict.fromkeys(files, f"run {i}")
        except OutputError:
            assert blocked in files
        if blocked:
            (out / blocked).rmdir()
            if last is not None and blocked in last:
                last = None  # the folder we made replaced a file of the last set
        got = published(out, "reproduce")
        if last is None:
            continue
        assert got is not None and {n: p.read_text() for n, p in got.items()} == last
        assert not list(out.glob(".partial-*"))


def test_fuzz_budget_is_documented():
    """The docstring's case count is the sum of the max_examples above."""
    import inspect
    import re

    text = inspect.getsource(inspect.getmodule(test_fuzz_budget_is_documented))
    total = sum(int(n) for n in re.findall(r"^@fuzz\((\d+)\)", text, flags=re.M))
    assert f"about {total} cases" in __doc__, total


def test_the_wrong_kind_of_argument_is_refused_by_name():
    """None, a tuple for a Gaussian, text and booleans for noise levels, text for steps: each an
    InputError naming the argument, where a fuzzing review had found AttributeError, TypeError and
    ValueError from deep inside (and True taken as a 1 m standard deviation)."""
    from egotrack.filters import initialize_paper, initialize_two_point, run_filter
    from egotrack.filters.imm import InteractingMultipleModel
    from egotrack.filters.smoother import step_grid
    from egotrack.tracking import Initiator, Tracker

    m = et.relative_model("C")
    ekf = relative_ekf(m, np.diag([1.0, 25.0, 1.0, 25.0]))
    pos = relative_position(m, 0.5)
    xe, pe = np.array([0, 0, 0, 0.05, 15.0, 0]), 1e-4 * np.eye(6)
    other = et.relative_model("B")
    calls = [
        (lambda: ekf.predict(None, 0.1, xe, pe), "state: expected a Gaussian, got NoneType"),
        (lambda: ekf.step((np.zeros((1, 6)), np.eye(6)[None]), 0.1, [[1.0, 2.0]], pos, xe, pe),
         "state: expected a Gaussian, got tuple"),
        (lambda: relative_ekf(None, np.eye(4)), "model: expected a RelativeModel"),
        (lambda: initialize_paper(None, [[1.0, 2.0]], np.eye(2)), "model: expected a RelativeModel"),
        (lambda: initialize_two_point(m, [[1.0, 2.0]], [[1.5, 2.0]], 1e300, xe[None], np.eye(2)),
         r"dt: expected one finite number of seconds in \(0, 1000\]"),
        (lambda: run_filter(None, None, [0.1], np.zeros((1, 1, 2)), pos), "ekf: expected a filter"),
        (lambda: InteractingMultipleModel([ekf], [[1.0]]).initial_state(None), "estimate: expected a Gaussian"),
        (lambda: InteractingMultipleModel(None, [[1.0]]), "filters: expected a sequence"),
        (lambda: Initiator(m, None), "sensor: expected an egotrack Sensor"),
        (lambda: Initiator(m, relative_position(other, 0.5)), "sensor: 'relative_position' was built for another"),
        (lambda: Tracker(ekf, relative_position(other, 0.5), Initiator(m, pos)), "sensor: built for another model"),
        (lambda: relative_position(m, "a"), "sigma: expected an array of numbers"),
        (lambda: relative_position(m, None), "sigma: noise standard deviations must be finite and > 0"),
        (lambda: relative_position(m, True), "sigma: noise standard deviations must be numbers"),
        (lambda: radar(m, sigma_range="x"), "sigma_range, sigma_azimuth, sigma_range_rate: expected an array of"),
        (lambda: radar(m, sigma_azimuth=True, sigma_range_rate=None), "sigma_range, sigma_azimuth: noise standard "
                                                                      "deviations must be numbers"),
        (lambda: et.sensors.proprioceptive("x"), "yaw_rate, speed, longitudinal_acceleration, lateral_acceleration: "
                                                 "expected an array of numbers"),
        (lambda: step_grid("a", 3, 1), "dt: expected a number of seconds"),
        (lambda: step_grid(True, 3, 1), "dt: expected a number of seconds"),
    ]
    for call, message in calls:
        with pytest.raises(et.InputError, match=message):
            call()
