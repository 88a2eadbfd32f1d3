"""Sweeps (`egotrack sweep`, egotrack.experiments.sweep) and the executors (egotrack.experiments.executors): the grid
syntax, errors before anything runs, identical tables from a process pool and a Dask cluster, and
a Dask worker killed mid-sweep losing or duplicating nothing."""

from __future__ import annotations

import csv
import gc
import importlib.util
import json
import os
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import replace

import pytest

from egotrack.cli import main as cli_main
from egotrack.errors import EgotrackError
from egotrack.experiments import sweep as sweep_mod
from egotrack.experiments.config import load_config
from egotrack.experiments.executors import ExecutorError, make_executor, map_tasks, task_pool
from egotrack.experiments.sweep import SweepError, grid_configs, parse_param, parse_value, run_sweep

GRID = {"sensors.position_std_m": [0.5, 1.0], "filters.jerk_noise": ["estimate", 325]}
SEEDS = 2


@pytest.fixture(scope="module")
def base():
    return replace(load_config(trajectories=2), duration_s=2.0)


@pytest.fixture(scope="module")
def reference(base):
    """The process-pool run every other executor must equal exactly."""
    return run_sweep(base, GRID, SEEDS, workers=2)


@pytest.fixture
def small_toml(tmp_path):
    path = tmp_path / "small.toml"
    path.write_text("trajectories = 2\nduration_s = 2.0\n", encoding="utf-8")
    return path


def test_values_are_typed_like_toml_with_a_documented_shorthand():
    assert parse_value("1") == 1 and parse_value("0.5") == 0.5 and parse_value("true") is True
    assert parse_value("estimate") == "estimate" and parse_value('"x y"') == "x y"
    assert parse_value("[followed,oncoming]") == ["followed", "oncoming"]
    assert parse_param("sensors.position_std_m=0.5,1,2") == ("sensors.position_std_m", [[0.5, 0.5], [1, 1], [2, 2]])
    assert parse_param("sensors.position_std_m=[0.5,1],[1,2]")[1] == [[0.5, 1], [1, 2]]
    assert parse_param("sensors.position_std_m=[0.5,1];[1,2]")[1] == [[0.5, 1], [1, 2]]
    assert parse_param("filters.jerk_noise=estimate,325")[1] == ["estimate", 325]
    assert parse_param("scenario.targets=followed,[oncoming,crossing]")[1] == [["followed"], ["oncoming", "crossing"]]
    assert parse_param("trajectories=5,10")[1] == [5, 10]


@pytest.mark.parametrize(("spec", "message"), [
    ("sensors.position_sd=1,2", "unknown configuration field"),
    ("seed=1,2", "--seeds"),
    ("sensors=1", "unknown configuration field"),
    ("trajectories", "NAME=V1,V2"),
    ("trajectories=5,", r"--param trajectories: empty value"),
    ("filters.jerk_noise=[1,", r"--param filters.jerk_noise: unbalanced brackets"),  # (not named before; review)
    ('scenario.targets="followed', r"--param scenario.targets: unbalanced quote"),
])
def test_bad_param_specs_are_rejected(spec, message):
    with pytest.raises(SweepError, match=message):
        parse_param(spec)


@pytest.mark.parametrize(("grid", "message"), [
    ({"sensors.position_std_m": [1.0, -1.0]}, r"sensors\.position_std_m\[0\].*-1"),
    ({"filters.jerk_noise": ["estimat"]}, "estimate"),
    ({"trajectories": [2, 0]}, "trajectories"),
    ({"scenario.targets": [["followed"], ["walking"]]}, "walking"),
    ({"trajectories": [2, 2]}, "repeated"),
    ({}, "at least one"),
])
def test_every_grid_point_is_validated_up_front(base, grid, message):
    with pytest.raises(SweepError, match=message):
        grid_configs(base, grid)


def test_cli_errors_before_running_anything(small_toml, tmp_path, monkeypatch, capsys):
    def boom(*a, **k):
        raise AssertionError("the study must not run")

    monkeypatch.setattr(sweep_mod, "map_tasks", boom)
    out = tmp_path / "never"
    for argv in (["--param", "sensors.bogus=1"], ["--param", "sensors.position_std_m=1,x-y"],
                 ["--param", "scenario.heading_perturbation_std_rad=0,-1"], [],
                 ["--param", "trajectories=2", "--seeds", "0"],
                 ["--param", "trajectories=2", "--executor", "process", "--scheduler", "tcp://x:1"]):
        assert cli_main(["sweep", "--config", str(small_toml), "--out", str(out), *argv]) == 2, argv
        assert "egotrack: error:" in capsys.readouterr().err
    assert not out.exists()


def test_table_has_one_row_per_point_model_variant(base, reference):
    rows = reference.table()
    assert len(rows) == 4 * len(base.models) * len(base.variants)
    assert set(rows[0]) == set(reference.columns())
    assert {r["filters.jerk_noise"] for r in rows} == {"estimate", "325.0"}
    assert {r["sensors.position_std_m"] for r in rows} == {0.5, 1.0}
    for r in rows:
        assert r["av_max_error_m_min"] <= r["av_max_error_m_mean"] <= r["av_max_error_m_max"]
        assert r["av_max_error_m_std"] >= 0 and r["seeds"] == SEEDS


def test_sweep_json_depends_on_the_values_not_their_spelling(base):
    """``=1,2`` and ``=1.0,2.0`` are one grid: sweep.json holds the validated values (it held them
    as spelled, found by review)."""
    texts = []
    for grid in ({"sensors.position_std_m": [1, 2], "filters.jerk_noise": ["estimate", 325]},
                 {"sensors.position_std_m": [1.0, [2, 2.0]], "filters.jerk_noise": ["estimate", 325.0]}):
        points, cfgs = grid_configs(base, grid)
        texts.append(json.dumps(sweep_mod.SweepResult(base, grid, 1, points, cfgs, {}).summary()["grid"]))
    assert texts[0] == texts[1]
    assert json.loads(texts[0]) == {"sensors.position_std_m": [[1.0, 1.0], [2.0, 2.0]],
                                    "filters.jerk_noise": ["estimate", 325.0]}


def test_writes_csv_parquet_json_and_figures(reference, tmp_path):
    written = {p.name for p in reference.write(tmp_path)}
    assert {"sweep.csv", "sweep.json", "sweep_sensors_position_std_m.png", "sweep_filters_jerk_noise.png"} <= written
    with (tmp_path / "sweep.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(reference.table())
    assert float(rows[0]["rmse_m_mean"]) == reference.table()[0]["rmse_m_mean"]  # repr round-trips
    pq = pytest.importorskip("pyarrow.parquet")
    assert pq.read_table(tmp_path / "sweep.parquet").to_pylist() == reference.table()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".partial-")]


def test_task_pool_holds_one_pool_for_several_rounds():
    with task_pool(None, 1) as inline:
        assert inline is None
    with ThreadPoolExecutor(1) as theirs, task_pool(theirs, 2) as given:
        assert given is theirs
    with task_pool(None, 2) as pool:
        pids = {pid for _ in range(2) for pid in map_tasks(os.getpid, [()] * 4, executor=pool)}
        assert isinstance(pool, ProcessPoolExecutor) and os.getpid() not in pids and 1 <= len(pids) <= 2
    with pytest.raises(RuntimeError):  # shut down on exit
        pool.submit(os.getpid)


def test_pool_workers_freeze_what_they_inherit():
    """The pool's workers move the objects they start with out of the collector's reach (the
    speed of a warm reproduce, docs/study.md); this process's collector is left alone."""
    before = gc.get_freeze_count()
    with task_pool(None, 2) as pool:
        counts = map_tasks(gc.get_freeze_count, [()] * 2, executor=pool)
    assert min(counts) > 10_000  # measured: about 90 000 in a forked worker, 13 000 in a spawned one
    assert gc.get_freeze_count() == before


def test_make_executor_process_and_errors():
    with make_executor("process", 2) as ex:
        assert ex is None
    for kind, workers, scheduler in (("threads", 1, None), ("process", 0, None), ("process", 1, "tcp://h:1")):
        with pytest.raises(ExecutorError), make_executor(kind, workers, scheduler):
            pass
    assert issubclass(ExecutorError, EgotrackError)


needs_dask = pytest.mark.skipif(importlib.util.find_spec("distributed") is None,
                                reason="dask.distributed is not installed (extra: egotrack[dask])")


@needs_dask
@pytest.mark.slow
def test_dask_local_cluster_cli_equals_process_pool(reference, small_toml, tmp_path):
    """`egotrack sweep --executor dask`: a LocalCluster of 2 worker processes, same table."""
    out = tmp_path / "dask"
    argv = ["--config", str(small_toml), "--param", "sensors.position_std_m=0.5,1",
            "--param", "filters.jerk_noise=estimate,325", "--seeds", str(SEEDS), "--executor", "dask",
            "--workers", "2", "--out", str(out), "--no-figures", "--quiet"]
    assert cli_main(["sweep", *argv]) == 0
    ref = tmp_path / "ref.csv"
    reference.write_csv(ref)
    assert (out / "sweep.csv").read_text(encoding="utf-8") == ref.read_text(encoding="utf-8")


@needs_dask
@pytest.mark.slow
def test_killing_a_dask_worker_mid_sweep_loses_and_duplicates_nothing(base, reference):
    """Through --scheduler (an existing cluster): SIGKILL one of two workers while tasks run."""
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            make_executor("dask", 1, cluster.scheduler_address) as executor:
        client = executor._client
        client.wait_for_workers(2)
        box: dict = {}
        thread = threading.Thread(target=lambda: box.update(result=run_sweep(base, GRID, SEEDS, executor=executor)))
        thread.start()
        deadline = time.monotonic() + 60
        while not any(client.processing().values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        processing = {w: ts for w, ts in client.processing().items() if ts}
        assert processing, "no task started"
        victim = next(iter(processing))
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        thread.join(180)
        assert not thread.is_alive()
    result = box["result"]
    assert sorted(result.runs) == [(i, s) for i in range(4) for s in range(SEEDS)]
    assert result.table() == reference.table()
