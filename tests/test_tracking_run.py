"""``egotrack track`` (egotrack.experiments.tracking): results.json, the tracks table, determinism
under a seed and across executors, the recordings, the CLI, and an IMM plugged into the tracker."""

import json
from pathlib import Path

import numpy as np
import pytest

from egotrack.cli import main
from egotrack.experiments.config import TrackingConfig
from egotrack.experiments.executors import make_executor
from egotrack.experiments.setup import MIN_SIGMA_M
from egotrack.experiments.tracking import run_tracking
from egotrack.experiments.tracking_report import report_text, table, write_tracking
from egotrack.recordings import load
from shared_data import AV2_LOGS, COMMA, HAS_PYARROW, NGSIM_DIR

SHORT = TrackingConfig(duration_s=4.0, targets=6)
KEYS = ("gospa_mean", "gospa_localisation", "gospa_missed", "gospa_false", "ospa_mean", "time_per_scan_ms",
        "confirmed_tracks_mean", "id_switches")
TIMES = ("time_per_scan_ms", "seconds")


def _strip(summary):
    """results.json without its timings."""
    if isinstance(summary, dict):
        return {k: _strip(v) for k, v in summary.items() if k not in TIMES}
    return summary


def _tables_equal(a, b):
    ta, tb = table(a), table(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)


def test_results_json_has_every_tracker_and_setting(tmp_path):
    pytest.importorskip("stonesoup")
    res = run_tracking(SHORT.replace(compare_stonesoup=True))
    s = res.summary()
    assert set(s["trackers"]) == {"egotrack-gnn", "egotrack-jpda", "stonesoup-naive-cv", "stonesoup-egotrack-model"}
    for name, r in s["trackers"].items():
        for k in KEYS:
            assert r[k] is not None and np.isfinite(r[k]), (name, k)
        assert r["gospa_mean"] ** 2 == pytest.approx(np.mean(np.concatenate(  # mean of d, not of d²
            [sc.gospa for sc in res.scores[name]])) ** 2)
    cm = s["trackers"]["egotrack-gnn"]["clear_mot"]
    assert cm is None or (0 <= cm["HOTA"] <= 1 and cm["MOTA"] <= 1 and cm["IDSW"] >= 0)
    st = s["settings"]
    assert (st["pd"], st["clutter_per_scan"], st["position_std_m"]) == (0.9, 5.0, 0.5)
    # what the trackers assumed: the simulator's P_D and its clutter as a density (the configuration's
    # tracker section says 1e-3, which simulated runs replace; review)
    assert (st["tracker_pd"], st["tracker_clutter_density"]) == (0.9, SHORT.detections.clutter_density)
    written = write_tracking(res, tmp_path)
    names = {p.name for p in written}
    assert {"results.json", "report.md", "tracks_ego_frame.png", "gospa_over_time.png"} <= names
    assert ("tracks.parquet" if HAS_PYARROW else "tracks.csv") in names
    back = json.loads((tmp_path / "results.json").read_text())
    assert back["trackers"]["egotrack-gnn"]["id_switches"] == s["trackers"]["egotrack-gnn"]["id_switches"]
    cols = table(res)
    assert set(np.unique(cols["tracker"])) == {"egotrack-gnn", "egotrack-jpda"}
    assert {"x_global", "y_global", "cov_global_x_x", "cov_x_rel_x_rel"} <= set(cols)
    # the global position is the ego pose applied to the relative one
    scene = res.prepared[0].scene
    e = scene.ego.at(scene.t[cols["scan"]])
    c, sn = np.cos(e["yaw"]), np.sin(e["yaw"])
    np.testing.assert_allclose(cols["x_global"], e["x"] + c * cols["x_rel"] - sn * cols["y_rel"], atol=1e-9)


def test_same_seed_same_result_other_seed_other_detections():
    a, b = run_tracking(SHORT), run_tracking(SHORT)
    assert _strip(a.summary()) == _strip(b.summary())
    _tables_equal(a, b)
    c = run_tracking(SHORT.replace(seed=1))
    assert not np.array_equal(c.prepared[0].z[5], a.prepared[0].z[5])


@pytest.mark.slow
def test_identical_across_the_process_pool_and_dask():
    pytest.importorskip("dask.distributed")
    inline = run_tracking(SHORT)
    pool = run_tracking(SHORT, workers=2)
    with make_executor("dask", 2) as ex:
        dask = run_tracking(SHORT, executor=ex)
    for other in (pool, dask):
        assert _strip(other.summary()) == _strip(inline.summary())
        _tables_equal(other, inline)


def _needs(path: Path, pyarrow: bool = False):
    marks = [pytest.mark.skipif(not path.exists(), reason=f"real recording not found at {path}")]
    if pyarrow:
        marks.append(pytest.mark.skipif(not HAS_PYARROW, reason="pyarrow is not installed (AV2 needs it)"))
    return marks


LANKER = NGSIM_DIR / "USA_Lanker-1_1_T-1.xml"
AV2 = AV2_LOGS / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


@pytest.mark.parametrize("path", [pytest.param(LANKER, marks=_needs(LANKER), id="ngsim"),
                                  pytest.param(AV2, marks=[*_needs(AV2, True), pytest.mark.slow], id="av2")])
def test_recordings_with_simulated_detections(path):
    res = run_tracking(TrackingConfig(egos=1, associations=("gnn",)), load(path))
    s = res.summary()
    r = s["trackers"]["egotrack-gnn"]
    assert s["scene"]["ground_truth"] and s["scene"]["targets"] >= 5
    # the tracker finds the traffic: well below the all-missed GOSPA of sqrt(n c^2 / 2)
    visible = np.mean([v.size for v in res.prepared[0].visible])
    assert r["gospa_mean"] < 0.6 * np.sqrt(visible * 25 / 2)
    assert r["confirmed_tracks_mean"] > 0.5 * visible


@pytest.mark.parametrize("path", [pytest.param(COMMA, marks=_needs(COMMA), id="comma2k19")])
def test_comma2k19_radar_objects_are_the_detections(path):
    res = run_tracking(TrackingConfig(associations=("gnn",)), load(path))
    s = res.summary()
    r = s["trackers"]["egotrack-gnn"]
    assert not s["scene"]["ground_truth"] and r["gospa_mean"] is None
    assert r["tracks_confirmed"] >= 3 and r["track_lifetime_mean_s"] > 2.0
    assert r["nis"]["samples"] > 100 and 0.1 < r["nis"]["nis_mean"] < 20
    # what the tracker assumed, not the simulator's settings, which it does not use (review)
    st = s["settings"]
    noise = res.prepared[0].scene.meta["position_noise"]
    assert st["detections"] == "real" and st["pd"] is None and st["clutter_per_scan"] is None
    assert (st["tracker_pd"], st["tracker_clutter_density"]) == (TrackingConfig().tracker.detection_probability,
                                                                 TrackingConfig().tracker.clutter_density)
    assert st["position_std_m"] == max(MIN_SIGMA_M, noise["sigma_x_m"], noise["sigma_y_m"])
    assert st["position_std_source"] == "estimated"
    text = report_text(res, [], None)
    assert "real detections" in text and "estimated from the recording" in text and "clutter per scan" not in text


@pytest.mark.parametrize("path", [pytest.param(COMMA, marks=_needs(COMMA), id="comma2k19")])
def test_on_real_detections_the_simulators_options_are_refused_and_position_std_is_the_trackers(path, tmp_path,
                                                                                                capsys):
    """--pd, --clutter and --sensor set the detection simulator; on comma2k19's real detections
    they were echoed in the report and changed nothing (review): refused. --position-std had been
    ignored where the recording's noise could be estimated: it now sets the noise every tracker
    assumes, Stone Soup's too (it had taken the configured 0.5 m beside egotrack's estimate)."""
    for option in (["--pd", "0.5"], ["--clutter", "20"], ["--sensor", "radar"]):
        assert main(["track", str(path), *option, "--out", str(tmp_path / "x"), "--quiet"]) == 2
        assert f"{option[0]}: set the simulated detections" in capsys.readouterr().err
    assert not (tmp_path / "x" / "results.json").exists()
    runs = {}
    for std in (None, 2.0):
        cfg = TrackingConfig(associations=("gnn",), real_position_std_m=std)
        runs[std] = run_tracking(cfg, load(path)).summary()
    assert runs[2.0]["settings"]["position_std_m"] == 2.0 and runs[2.0]["settings"]["position_std_source"] == \
        "configured"
    assert runs[2.0]["trackers"]["egotrack-gnn"]["nis"]["nis_mean"] != runs[None]["trackers"]["egotrack-gnn"]["nis"][
        "nis_mean"]
    out = tmp_path / "y"
    assert main(["track", str(path), "--position-std", "2.0", "--association", "gnn", "--no-figures", "--out",
                 str(out), "--quiet"]) == 0
    assert json.loads((out / "results.json").read_text())["settings"]["position_std_m"] == 2.0


def test_the_command_writes_its_outputs_and_refuses_bad_input(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["track", "--scene", "synthetic", "--duration", "3", "--association", "gnn", "--out", str(out),
                 "--quiet", "--workers", "1"]) == 0
    s = json.loads((out / "results.json").read_text())
    assert list(s["trackers"]) == ["egotrack-gnn"] and (out / "report.md").is_file()
    assert main(["track", "--out", str(tmp_path / "x")]) == 2
    assert "PATH or --scene" in capsys.readouterr().err
    assert main(["track", "--scene", "synthetic", "--pd", "1.5", "--out", str(tmp_path / "y")]) == 2
    assert "pd" in capsys.readouterr().err
    assert main(["track", "--scene", "highway", "--out", str(tmp_path / "z")]) == 2
    assert "--scene" in capsys.readouterr().err


@pytest.mark.parametrize("association", ["gnn", "jpda"])
def test_an_imm_plugs_into_the_tracker(association):
    """The tracker runs the IMM of egotrack.filters.imm (two C modes, quiet and agile) through the
    same protocol: births via the initiator's to_state, GNN updates with its ModeSensors."""
    import egotrack as et
    from egotrack.filters import imm as imm_mod
    from egotrack.filters import relative_ekf
    from egotrack.sensors import relative_position
    from egotrack.tracking import Initiator, Tracker, TrackerConfig

    C = et.relative_model("C")
    quiet, agile = (relative_ekf(C, np.diag([s, 25 * s, 1.0, 25.0])) for s in (0.1, 1.0))
    imm = imm_mod.InteractingMultipleModel([quiet, agile], [[0.95, 0.05], [0.05, 0.95]])
    sensors = imm.sensor(lambda m: relative_position(m, 0.3))
    tracker = Tracker(imm, sensors, Initiator(C, sensors.sensors[0], to_state=imm.initial_state),
                      TrackerConfig(association=association, clutter_density=1e-4, new_target_density=1e-4))
    xe, pe = np.array([0.0, 0.0, 0.0, 0.0, 15.0, 0.0]), np.diag([0, 0, 0, 1e-4, 0.01, 0.01])
    rng = np.random.default_rng(0)
    for k in range(20):  # one target, and near it a second detection now and then (JPDA merges both)
        z = np.array([[30.0 - 0.2 * k, 1.0]]) + rng.normal(size=(1, 2)) * 0.3
        if k % 4 == 3:
            z = np.concatenate([z, z + np.array([1.0, 0.5])])
        res = tracker.step(0.1 * k, z, xe, pe)
    assert res.ids.size == 1 and np.hypot(*(res.x[0, :2] - [30.0 - 0.2 * 19, 1.0])) < 1.0
    assert isinstance(tracker.state, imm_mod.IMMState)


def test_radar_detections_end_to_end():
    """The radar sensor (range, azimuth, range rate with the ego's motion) through the whole run:
    simulated from the truth's relative velocities, tracked with egotrack's radar sensor."""
    cfg = SHORT.replace(associations=("gnn",), duration_s=6.0)
    res = run_tracking(cfg.replace(detections=cfg.detections.replace(sensor="radar")))
    r = res.summary()["trackers"]["egotrack-gnn"]
    assert res.prepared[0].z[10].shape[1] == 3
    assert r["confirmed_tracks_mean"] > 0.5 and r["gospa_mean"] < 3.5
    pos = run_tracking(cfg).summary()["trackers"]["egotrack-gnn"]
    print(f"synthetic 6 s: GOSPA radar {r['gospa_mean']:.3f} m, position sensor {pos['gospa_mean']:.3f} m")


@pytest.mark.parametrize("path", [pytest.param(AV2, marks=[*_needs(AV2, True), pytest.mark.slow], id="av2")])
def test_av2_velocities_from_the_labels(path):
    """AV2 labels carry no velocity: the scene derives it, and it matches the ego-frame motion of a
    target held still over ground (a parked car: Δv = -v_ego rotated, so |Δv| ≈ ego speed)."""
    from egotrack.simulation.scenes import recording_scenes

    (scene,) = recording_scenes(load(path))
    v = scene.velocities
    assert np.isfinite(v).mean() > 0.5 * np.isfinite(scene.positions).mean()
    speed = np.hypot(*np.moveaxis(v, -1, 0))
    ego_speed = scene.ego.at(scene.t)["speed"]
    # the slowest target over ground at each scan moves at about the ego's speed relative to it
    rel = np.nanmin(np.abs(speed - ego_speed[:, None]), axis=1)
    assert np.nanmedian(rel) < 0.5


@pytest.mark.parametrize("path", [pytest.param(COMMA, marks=_needs(COMMA), id="comma2k19")])
@pytest.mark.parametrize("std", [None, 2.0])
def test_stone_soup_assumes_egotracks_noise_on_real_detections(path, std, monkeypatch):
    """On real detections both Stone Soup peers' measurement models and priors take the noise
    egotrack's tracker assumes (estimated from the recording, or --position-std), not the
    configured simulator's 0.5 m. Stone Soup is stopped once its models are built: tracking a
    whole recording with it takes far too long for a test."""
    pytest.importorskip("stonesoup")
    from egotrack.experiments import tracking_stonesoup
    from egotrack.experiments.tracking import prepare, scenes_of

    cfg = TrackingConfig(associations=("gnn",), compare_stonesoup=True, real_position_std_m=std)
    prepared = prepare(scenes_of(cfg, load(path))[0], cfg, 0)
    want = prepared.position_std_m
    assert want == std if std is not None else want != cfg.detections.position_std_m
    built = {}

    class BuiltError(Exception):  # (raised to stop Stone Soup once its models are built)
        pass

    def components(c, name):
        built[name] = tracking_stonesoup_components(c, name)
        raise BuiltError

    tracking_stonesoup_components = tracking_stonesoup._components
    monkeypatch.setattr(tracking_stonesoup, "_components", components)
    for name in ("stonesoup-naive-cv", "stonesoup-egotrack-model"):
        with pytest.raises(BuiltError):
            tracking_stonesoup.run_stonesoup(prepared, cfg, name)
        _, _, measurement, prior, pos, _ = built[name]
        np.testing.assert_allclose(np.asarray(measurement.noise_covar), want**2 * np.eye(2))
        np.testing.assert_allclose(np.asarray(prior.covar)[np.ix_(pos, pos)], want**2 * np.eye(2))
