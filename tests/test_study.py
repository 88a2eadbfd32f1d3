"""The study pipeline and `egotrack reproduce`: determinism, outputs, configuration errors."""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace

import numpy as np
import pytest

from egotrack.cli import main
from egotrack.errors import InputError
from egotrack.experiments import study
from egotrack.experiments.config import ConfigError, default_config_text, load_config
from egotrack.experiments.executors import task_pool
from egotrack.experiments.study import estimate_jerk_noise, run_study

SMALL = {"trajectories": 6}


def small(duration_s: float = 4.0, **kw):
    cfg = load_config(**SMALL)
    return replace(cfg, duration_s=duration_s, **kw)


def test_results_do_not_depend_on_workers_executor_or_chunks():
    """Bit for bit: 6 trajectories in tasks of 2 on 1 worker, 2 processes and 3 threads, and in
    one task of 6 (every step is row-wise, so the task size changes nothing either)."""
    cfg = small(duration_s=2.0)
    one = run_study(cfg, workers=1, chunk=2)
    two = run_study(cfg, workers=2, chunk=2)
    with ThreadPoolExecutor(3) as pool:
        threads = run_study(cfg, executor=pool, chunk=2)
    whole = run_study(cfg, workers=1)
    for other in (two, threads, whole):
        assert other.summary() == one.summary()
        for key in one.delta:
            np.testing.assert_array_equal(other.delta[key], one.delta[key])
            np.testing.assert_array_equal(other.nees[key], one.nees[key])
        np.testing.assert_array_equal(other.imm["delta"], one.imm["delta"])
    with pytest.raises(InputError, match="chunk"):
        run_study(cfg, chunk=0)


def test_warm_up_builds_every_kernel_a_study_task_uses():
    """After the warm-up's miniature task, a real task (IMM, smoothers, bound, global baseline
    included) compiles and loads nothing more."""
    from egotrack.codegen.generate import LOAD_SECONDS

    cfg = small(duration_s=1.0)
    study.warm_up(cfg, global_baseline=True)
    before = set(LOAD_SECONDS)
    out = study._study_task(cfg, 0, 2, 1.0, True, True)
    assert set(out["delta"]) == {f"{v}/{m}" for v in cfg.variants for m in cfg.models} and "imm" in out
    assert set(LOAD_SECONDS) == before


_WARM_UP_LOG: dict = {}


def _recording_warm_up_task(cfg, global_baseline, helpers=()):
    """Stands in for the warm-up's miniature task: appends "pid variants imm trajectories helpers"
    to the log (a forked worker inherits this module and the patch), or dies in a worker when asked."""
    if _WARM_UP_LOG["die_in_worker"] and os.getpid() != _WARM_UP_LOG["main_pid"]:
        os._exit(1)
    loops = ",".join(fn.__module__.rsplit(".", 1)[-1] for fn in helpers) or "-"  # the helpers' modules
    with open(_WARM_UP_LOG["path"], "a") as f:
        f.write(f"{os.getpid()} {','.join(cfg.variants)} {cfg.imm.enabled} {cfg.trajectories} {loops}\n")


def _record_warm_up(monkeypatch, log, die_in_worker=False):
    monkeypatch.setitem(_WARM_UP_LOG, "path", str(log))
    monkeypatch.setitem(_WARM_UP_LOG, "main_pid", os.getpid())
    monkeypatch.setitem(_WARM_UP_LOG, "die_in_worker", die_in_worker)
    monkeypatch.setattr(study, "_warm_up_task", _recording_warm_up_task)
    return os.getpid()


def _warm_up_log(log, main_pid):
    rows = [line.split() for line in log.read_text().splitlines()]
    return sorted(("main" if int(pid) == main_pid else "worker", *rest) for pid, *rest in rows)


@pytest.mark.skipif(multiprocessing.get_start_method() != "fork", reason="the patch reaches a forked worker only")
def test_warm_up_splits_the_variants_over_the_pool(monkeypatch, tmp_path):
    cfg = small()
    assert cfg.variants == ("paper", "exact") and cfg.imm.enabled
    log = tmp_path / "log"
    main_pid = _record_warm_up(monkeypatch, log)
    with task_pool(None, 2) as pool:
        # the IMM (exact by default) with the half that builds the exact models, the helpers with the other
        study.warm_up(cfg, executor=pool)
        shared = "_singular_values,_batched_solve"
        with_imm = shared + ",_reset,_imm_update,_kim_backward"
        assert _warm_up_log(log, main_pid) == [("worker", "exact", "True", "6", "-"),
                                               ("worker", "paper", "False", "6", with_imm)]
        log.unlink()
        study.warm_up(replace(cfg, imm=replace(cfg.imm, variant="paper")), executor=pool)
        assert _warm_up_log(log, main_pid) == [("worker", "exact", "False", "6", with_imm),
                                               ("worker", "paper", "True", "6", "-")]
        log.unlink()
        study.warm_up(replace(cfg, imm=replace(cfg.imm, enabled=False)), executor=pool)  # no IMM: nor its loops
        assert _warm_up_log(log, main_pid) == [("worker", "exact", "False", "6", "-"),
                                               ("worker", "paper", "False", "6", shared)]
        log.unlink()
        study.warm_up(replace(cfg, variants=("exact",)), executor=pool)  # one variant: one task
        study.warm_up(cfg)  # no executor: here, whole
    assert _warm_up_log(log, main_pid) == [("main", "paper,exact", "True", "6", "-"),
                                           ("worker", "exact", "True", "6", "-")]


@pytest.mark.skipif(multiprocessing.get_start_method() != "fork", reason="the patch reaches a forked worker only")
def test_a_worker_dying_in_the_warm_up_is_an_error_not_a_hang(monkeypatch, tmp_path):
    _record_warm_up(monkeypatch, tmp_path / "log", die_in_worker=True)
    with pytest.raises(BrokenProcessPool), task_pool(None, 2) as pool:
        study.warm_up(small(), executor=pool)


def test_seed_changes_results_and_summary_has_the_documented_fields():
    a, b = run_study(small()), run_study(replace(small(), seed=1))
    sa = a.summary()
    assert sa != b.summary()
    assert {"seed", "trajectories", "config", "models", "variants"} <= set(sa)
    for variant in ("paper", "exact"):
        for m in "ABC":
            assert {"av_max_error_m", "av_mean_error_m", "rmse_m", "anees"} <= set(sa["variants"][variant][m])
    assert sa["models"] == sa["variants"]["exact"]
    for key, d in a.delta.items():
        assert d.shape == (6, a.config.steps) and np.all(np.isfinite(d)) and np.all(d >= 0), key


def test_jerk_noise_estimate_is_of_the_papers_order():
    """The paper reports ~325 m^2/s^6 for its 50 trajectories; the estimate is the mean square
    of finite-difference jerk over ground along the reference trajectories. It is dominated by
    v^2 nu_psi_ddot^2 and so by the fastest trajectories: 360, 1215 and 955 m^2/s^6 for the first
    5, 20 and 50 trajectories of seed 0 (measured), 150 for the realistic scenario."""
    cfg = load_config(trajectories=20)
    q = estimate_jerk_noise(cfg)
    assert 100 < q < 3000
    from egotrack.experiments.study import reference_trajectories
    from egotrack.simulation.scenarios import cartesian

    traj = reference_trajectories(cfg, 0, 20).target
    # independent route: third difference of the velocity-implied positions is noisier; use the
    # second difference of the velocity over ground instead
    vel = cartesian(traj)[..., 2:4]
    jerk2 = np.diff(vel, n=2, axis=0) / cfg.dt_s**2
    assert abs(np.mean(jerk2**2) / q - 1) < 0.2


def test_errors_are_reasonable_against_measurement_noise():
    """Sanity: the filters beat the raw measurements on average (sigma = 1 m per axis gives a
    mean raw error of sqrt(pi/2) ~ 1.25 m)."""
    r = run_study(small())
    for key, d in r.delta.items():
        if not key.endswith("A"):
            assert d[:, 25:].mean() < 1.25, key


def test_reproduce_cli_writes_everything(tmp_path, capsys):
    out = tmp_path / "res"
    cfg = tmp_path / "c.toml"
    cfg.write_text(default_config_text().replace("duration_s = 20.0", "duration_s = 2.0"))
    rc = main(["reproduce", "--config", str(cfg), "--trajectories", "3", "--out", str(out), "--workers", "1"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "egotrack-paper" in printed and "egotrack-exact" in printed and "7.60" in printed
    names = {p.name for p in out.iterdir()}
    assert {"results.json", "errors.csv", "report.md", "trajectories.png", "error_over_time.png",
            "max_error_distribution.png"} <= names
    data = json.loads((out / "results.json").read_text())
    assert data["trajectories"] == 3 and data["seed"] == 0
    assert "![" in (out / "report.md").read_text()
    assert not [p for p in out.iterdir() if p.name.startswith(".partial")]


def test_figures_drawn_side_by_side_are_the_same_files(tmp_path):
    from egotrack.experiments.study_figures import draw

    result = run_study(small(duration_s=1.0))
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    names = draw(result, tmp_path / "one", workers=1)
    assert names == ["trajectories.png", "error_over_time.png", "max_error_distribution.png"]
    assert draw(result, tmp_path / "two", workers=2) == names
    for name in names:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name


def test_the_study_command_imports_matplotlib_only_to_draw():
    """With 2 workers the figures are drawn in worker processes: importing what the main process of
    ``egotrack reproduce`` runs does not import matplotlib (about 1 s of a warm run)."""
    code = ("import sys; import egotrack.cli, egotrack.experiments.study_report, egotrack.experiments.study; "
            "print(sorted(m for m in ('matplotlib', 'matplotlib.figure') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_console_command_exits_with_mains_code(tmp_path):
    """``egotrack`` (cli.run) ends its process with main's return code: 0, or 2 for bad input."""
    code = "import sys; sys.argv = ['egotrack', *sys.argv[1:]]; from egotrack.cli import run; run()"
    ok = subprocess.run([sys.executable, "-c", code, "reproduce", "--print-config"], capture_output=True, text=True)
    assert ok.returncode == 0 and "[scenario]" in ok.stdout
    bad = subprocess.run([sys.executable, "-c", code, "reproduce", "--workers", "0", "--out", str(tmp_path / "o")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--workers" in bad.stderr
    many = subprocess.run([sys.executable, "-c", code, "reproduce", "--workers", "100000", "--out",
                           str(tmp_path / "m")], capture_output=True, text=True)
    assert many.returncode == 2 and "--workers: at most" in many.stderr and not (tmp_path / "m").exists()


def test_worker_counts_beyond_the_machine_are_refused_before_any_process_starts():
    from egotrack.experiments.executors import ExecutorError, check_executor, max_local_workers, process_pool, task_pool

    limit = max_local_workers()
    assert limit >= 8 and limit >= 4 * len(os.sched_getaffinity(0))
    assert check_executor("process", limit)[1] == limit
    for kind in ("process", "dask"):
        with pytest.raises(ExecutorError, match="--workers: at most"):
            check_executor(kind, limit + 1)
    assert check_executor("dask", limit + 1, "tcp://host:8786")[1] == limit + 1  # the cluster decides there
    with pytest.raises(ExecutorError, match="workers: at most"):
        process_pool(limit + 1)
    with pytest.raises(ExecutorError, match="workers: at most"), task_pool(None, limit + 1):
        pass


def test_print_config_round_trips(capsys):
    assert main(["reproduce", "--print-config"]) == 0
    text = capsys.readouterr().out
    assert load_config() == load_config_from_text(text)


def load_config_from_text(text):
    import tomllib

    from egotrack.experiments.config import parse_config

    return parse_config(tomllib.loads(text))


BAD_EDITS = [
    (("trajectories = 50", "trajectories = 0"), "trajectories"),
    (('models = ["A", "B", "C"]', 'models = ["A", "D"]'), r"models\[1\]: expected one of A, B, C"),
    (('kind = "paper"', 'kind = "sunny"'), "scenario.kind"),
    (("dt_s = 0.04", "dt_s = -0.04"), "dt_s"),
    (("duration_s = 20.0", "duration_s = 20.01"), "whole number of steps"),
    (("duration_s = 20.0", "duration_s = 1e300"), r"^duration_s, dt_s: 1e\+300 s in steps of 0.04 s"),  # (review)
    (("position_std_m = [1.0, 1.0]", "position_std_m = [1.0]"), "sensors.position_std_m"),
    (('jerk_noise = "estimate"', 'jerk_noise = "guess"'), "filters.jerk_noise"),
    (("seed = 0", "seed = 0\ncolour = 3"), "unknown field.*colour"),
]


@pytest.mark.parametrize("edit, message", BAD_EDITS)
def test_bad_config_values_are_named(tmp_path, edit, message):
    (old, new) = edit
    text = default_config_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_a_section_wide_fault_names_its_section_once(tmp_path):
    """Every proprioceptive channel off: "[sensors]: ...", not "sensors.sensors: ..." (review)."""
    path = tmp_path / "off.toml"
    path.write_text("[sensors]\n" + "".join(f"{k} = 0\n" for k in ("yaw_rate_std_radps", "speed_std_mps",
                                                                    "longitudinal_acceleration_std_mps2",
                                                                    "lateral_acceleration_std_mps2")))
    with pytest.raises(ConfigError, match=r"^\[sensors\]: at least one proprioceptive channel must be on"):
        load_config(path)


def _cli(*args, cwd=None):
    env = dict(os.environ)
    return subprocess.run([sys.executable, "-m", "egotrack.cli", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=120)


def test_cli_errors_exit_2_and_write_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("trajectories = -3\n")
    out = tmp_path / "out"
    r = _cli("reproduce", "--config", str(bad), "--out", str(out))
    assert r.returncode == 2 and "trajectories" in r.stderr and not out.exists()
    r = _cli("reproduce", "--config", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "cannot read" in r.stderr
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user who can write anywhere (root): cannot make a read-only folder")
        r = _cli("reproduce", "--trajectories", "2", "--out", str(locked / "x"))
        assert r.returncode == 2 and "cannot write" in r.stderr
    finally:
        locked.chmod(0o700)
    r = _cli("derive", "Z")
    assert r.returncode == 2 and "valid paper models: A, B, C" in r.stderr


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_refused_write_to_standard_output_is_one_line_not_a_traceback():
    """--print-config into a full device: exit 1 and one line (a Python traceback before; review)."""
    with open("/dev/full", "w") as full:
        r = subprocess.run([sys.executable, "-m", "egotrack.cli", "reproduce", "--print-config"], stdout=full,
                           stderr=subprocess.PIPE, text=True, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip() == "egotrack: error: No space left on device"


def test_observability_keeps_the_configurations_trajectory_count(tmp_path, monkeypatch):
    """``egotrack observability --config`` runs the configuration's trajectories unless
    --trajectories says otherwise; without a configuration its default is 10 (the default had
    overridden every configuration's count; review)."""
    from egotrack.experiments import observability_study

    class SeenError(Exception):
        pass

    def run(cfg, **_kwargs):
        raise SeenError(cfg.trajectories)

    monkeypatch.setattr(observability_study, "run_observability", run)
    cfg = tmp_path / "c.toml"
    cfg.write_text("trajectories = 3\n")
    for args, want in (([], 10), (["--config", str(cfg)], 3), (["--config", str(cfg), "--trajectories", "5"], 5)):
        with pytest.raises(SeenError) as seen:
            main(["observability", *args, "--out", str(tmp_path / "out"), "--quiet", "--workers", "1"])
        assert seen.value.args[0] == want


def test_unwritable_output_is_refused_before_any_work(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = _cli("reproduce", "--trajectories", "2", "--out", str(blocker / "sub"))
    assert r.returncode == 2 and "cannot write" in r.stderr


def test_observability_columns_and_command(tmp_path, capsys):
    """Table I's |G| column: 960400 dt^12 for A and B along the study (W = I, at the estimates);
    the observability command writes its figure and JSON."""
    r = run_study(small(duration_s=2.0))
    for variant in ("paper", "exact"):
        for m in "AB":
            d = r.metrics(variant, m)
            assert abs(d["gramian_det_min"] / (960400 * 0.04**12) - 1) < 1e-9
            assert abs(d["gramian_det_max"] / (960400 * 0.04**12) - 1) < 1e-9
        c = r.metrics(variant, "C")
        assert 0 <= c["gramian_det_min"] < c["gramian_det_max"]
    cfg = tmp_path / "c.toml"
    cfg.write_text(default_config_text().replace("duration_s = 20.0", "duration_s = 14.0"))
    assert main(["observability", "--config", str(cfg), "--trajectories", "2", "--out", str(tmp_path / "o"),
                 "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert "stopping target" in out and "global frame" in out
    data = json.loads((tmp_path / "o" / "observability.json").read_text())
    gv = data["global_vs_relative"]
    assert gv["global_final_median_m2"] > gv["relative_C_final_median_m2"]
    assert (tmp_path / "o" / "observability.png").stat().st_size > 1000


def test_the_imm_smoother_improves_on_the_filter_at_the_first_step():
    """At step 0 the IMM smoother pairs a mode's estimate with a converted prediction whose
    covariance is singular but for rounding (C's velocity at the two-point start converts to a B
    velocity of rank one). A plain solve there gave gains of rounding noise (30 m of error at
    step 0 in one trajectory of six over 20 s, where the filter had 1.6 m); with the
    pseudo-inverse the smoother is, on average over the trajectories, better than the filter at
    every step but the last (where the two are one estimate), as it should be."""
    r = run_study(small(duration_s=2.0), workers=1)
    filt, smooth = r.imm["delta"].mean(axis=0), r.imm["smooth_delta"].mean(axis=0)
    assert np.all(np.isfinite(smooth))
    assert np.all(smooth[:-1] < filt[:-1]), (smooth[:5], filt[:5])
    assert smooth[-1] == filt[-1]


def test_the_numpy_backend_gives_the_studys_numbers(monkeypatch):
    """The study end to end on both backends (an audit: CI ran the filters' tests on the NumPy
    backend, never the study): every array of the results alike to 1e-9 relative."""
    cfg = small(duration_s=2.0, trajectories=3)
    fields = dataclasses_fields(study.StudyResult)
    monkeypatch.setenv("EGOTRACK_BACKEND", "numba")
    compiled = run_study(cfg, workers=1)
    monkeypatch.setenv("EGOTRACK_BACKEND", "numpy")
    plain = run_study(cfg, workers=1)
    compared = differs = 0
    for f in fields:
        a, b = getattr(compiled, f), getattr(plain, f)
        for key, x, y in _arrays_of(f, a, b):
            if f == "condition":  # beyond 1/eps a Gramian is singular to working precision: inf or 1e22 alike
                x, y = (np.where(v > 1e15, np.inf, v) for v in (x, y))
            np.testing.assert_allclose(y, x, rtol=1e-9, atol=1e-12, err_msg=key)
            compared += 1
            differs += not np.array_equal(x, y, equal_nan=True)
    assert compared >= 10
    assert differs, "the two runs are bit-identical: did both run on one backend?"  # (numba fuses multiply-adds)


def dataclasses_fields(cls):
    import dataclasses

    return [f.name for f in dataclasses.fields(cls)]


def _arrays_of(key, a, b):
    """(key, a, b) for every float array inside two results' field values (dicts by key)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), key
        for k in a:
            yield from _arrays_of(f"{key}.{k}", a[k], b[k])
    elif isinstance(a, np.ndarray) and a.dtype.kind == "f":
        yield key, a, b
