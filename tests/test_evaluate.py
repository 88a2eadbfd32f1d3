"""Evaluation on real recordings (egotrack.experiments.evaluation, docs/real-data.md).

Runs on the real data beside the checkout (``../shared/data`` or ``$EGOTRACK_DATA_DIR``) and
skips when it is absent. Figures are left out except in one command test, to stay fast."""

import json
from pathlib import Path

import numpy as np
import pytest

from egotrack.analysis.metrics import error_metrics, estimate_position_noise, nis_metrics
from egotrack.cli import _evaluate as _evaluate_command
from egotrack.cli import build_parser
from egotrack.errors import ConfigError, EgotrackError
from egotrack.experiments.config import EvaluationConfig
from egotrack.experiments.evaluation import EvaluationError, evaluate_recording
from egotrack.recordings import Track, load
from shared_data import AV2_LOGS, COMMA, HAS_PYARROW, NGSIM_DIR

AV2 = [AV2_LOGS / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede", AV2_LOGS / "3b3570b4-7b0b-3268-a571-b0889dbf40b6"]
NGSIM = [NGSIM_DIR / f"{n}.xml"
         for n in ("USA_Lanker-1_1_T-1", "USA_Peach-4_8_T-1", "USA_US101-3_3_T-1", "USA_US101-4_1_T-1")]


def _needs(path: Path, pyarrow: bool = False):
    marks = [pytest.mark.skipif(not path.exists(), reason=f"real recording not found at {path} (expected "
                                "../shared/data beside the checkout, or set EGOTRACK_DATA_DIR)")]
    if pyarrow:
        marks.append(pytest.mark.skipif(not HAS_PYARROW, reason="pyarrow is not installed (AV2 needs it)"))
    return marks


GROUND_TRUTH = [pytest.param(p, marks=_needs(p, pyarrow=True), id=p.name[:8]) for p in AV2] + \
               [pytest.param(p, marks=_needs(p), id=p.stem) for p in NGSIM]


def _check_ground_truth(s: dict) -> None:
    meas = s["baselines"]["measurement"]
    assert 0.3 < meas["av_mean_error_m"] < 0.45  # 0.3 m per axis: mean error 0.3 sqrt(pi/2) = 0.376 m
    for m in "ABC":
        r = s["models"][m]
        for key in ("av_max_error_m", "av_mean_error_m", "rmse_m", "anees_position", "nis_mean",
                    "nis_in_95_fraction"):
            assert np.isfinite(r[key]), (m, key)
        assert r["av_mean_error_m"] < 2 * meas["av_mean_error_m"]
        assert 0.5 < r["nis_mean"] < 10 and r["nis_dim"] == 2
    assert s["models"]["C"]["av_mean_error_m"] < meas["av_mean_error_m"]
    assert s["models"]["C"]["rmse_m"] < meas["rmse_m"]
    assert s["tracks"] >= 5
    assert {"straight", "turning"} <= set(s["segments"])
    json.dumps(s)


@pytest.mark.parametrize("path", GROUND_TRUTH)
def test_ground_truth_recordings_run_end_to_end(path):
    res = evaluate_recording(load(path), EvaluationConfig(global_baseline=(path == NGSIM[-1])))
    s = res.summary()
    _check_ground_truth(s)
    assert res.seconds < 60
    if path == NGSIM[-1]:
        assert np.isfinite(s["baselines"]["global"]["av_mean_error_m"])
    if path.suffix == ".xml":
        assert 1 <= len(s["egos"]) <= 3 and all(i.split(">")[0] in s["egos"] for i in res.ids)


@pytest.mark.parametrize("path", [pytest.param(AV2[0], marks=_needs(AV2[0], pyarrow=True), id="av2")])
def test_both_variants(path):
    s = evaluate_recording(load(path), EvaluationConfig(variants=("paper", "exact"), global_baseline=False)).summary()
    assert set(s["variants"]) == {"paper", "exact"} and s["models"] == s["variants"]["exact"]
    for v in ("paper", "exact"):
        assert s["variants"][v]["C"]["av_mean_error_m"] < s["baselines"]["measurement"]["av_mean_error_m"]


@pytest.mark.parametrize("path", [pytest.param(COMMA, marks=_needs(COMMA), id="comma2k19")])
def test_comma2k19_real_sensors(path):
    res = evaluate_recording(load(path))
    s = res.summary()
    assert not s["ground_truth"] and "baselines" in s and "measurement" not in s["baselines"]
    for m in "ABC":
        r = s["models"][m]
        assert "av_mean_error_m" not in r
        assert np.isfinite(r["nis_mean"]) and 0 < r["nis_mean"] < 50
        assert 0 < r["nis_in_95_fraction"] <= 1
        assert len(r["innovation_mean"]) == 2 and all(np.isfinite(r["innovation_std"]))
    ne = s["noise_estimate"]
    assert 0 < ne["sigma_x_m"] < 2 and 0 < ne["sigma_y_m"] < 2
    assert s["position_std_m"][0] >= 0.05
    assert s["ego_filter"]["channels"] == ["yaw_rate", "speed", "longitudinal_acceleration"]
    assert s["tracks"] >= 3


def _args(path, out, **kw):
    p = build_parser()
    argv = ["evaluate", str(path), "--out", str(out)]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}"] + ([] if v is True else [str(v)])
    return p.parse_args(argv)


@pytest.mark.parametrize("path", [pytest.param(NGSIM[2], marks=_needs(NGSIM[2]), id="ngsim")])
def test_command_writes_results(path, tmp_path, capsys):
    args = _args(path, tmp_path / "out")
    assert args.func is _evaluate_command  # the CLI's evaluate command
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "exact/C" in out and "measurement" in out
    s = json.loads((tmp_path / "out" / "results.json").read_text())
    for m in "ABC":
        assert {"av_max_error_m", "av_mean_error_m", "rmse_m", "nis_mean", "nis_in_95_fraction"} <= set(s["models"][m])
    for name in ("report.md", "tracks_ego_frame.png", "errors_over_time.png"):
        assert (tmp_path / "out" / name).is_file()
    assert not list((tmp_path / "out").glob(".partial-*"))


@pytest.mark.parametrize("path", [pytest.param(COMMA, marks=_needs(COMMA), id="comma2k19")])
def test_command_comma2k19_nis_only(path, tmp_path):
    args = _args(path, tmp_path, format="comma2k19", no_figures=True)
    assert args.func(args) == 0
    s = json.loads((tmp_path / "results.json").read_text())
    assert all("nis_mean" in s["models"][m] and "rmse_m" not in s["models"][m] for m in "ABC")


def test_bad_path_and_format(tmp_path):
    with pytest.raises(EgotrackError, match="no such file"):
        _evaluate_command(_args(tmp_path / "missing", tmp_path / "o"))
    with pytest.raises(EgotrackError, match="format"):
        _evaluate_command(_args(tmp_path, tmp_path / "o", format="kitti"))
    with pytest.raises(EgotrackError, match="not a recording"):
        _evaluate_command(_args(tmp_path, tmp_path / "o"))
    with pytest.raises(EgotrackError, match="variant"):
        _evaluate_command(_args(tmp_path, tmp_path / "o", variant="fast"))
    with pytest.raises(ConfigError, match="variants"):
        EvaluationConfig(variants=("nope",))
    with pytest.raises(ConfigError, match="dt_s"):
        EvaluationConfig(dt_s=0)


@pytest.mark.parametrize("path", [pytest.param(NGSIM[0], marks=_needs(NGSIM[0]), id="ngsim")])
def test_nothing_suitable_is_an_error(path):
    with pytest.raises(EvaluationError, match="nothing to evaluate"):
        evaluate_recording(load(path), EvaluationConfig(min_track_s=100.0))


def test_metric_helpers():
    d = np.array([[1.0, 2.0], [3.0, np.nan], [np.nan, np.nan]])
    m = error_metrics(d)
    assert m["av_max_error_m"] == pytest.approx(2.5) and m["av_mean_error_m"] == pytest.approx(2.0)
    assert m["rmse_m"] == pytest.approx(np.sqrt(14 / 3)) and m["steps"] == 3 and m["tracks"] == 2
    rng = np.random.default_rng(0)
    nu = rng.standard_normal((20000, 1, 2))
    r = nis_metrics(np.sum(nu**2, axis=-1), nu, 2)
    assert r["nis_mean"] == pytest.approx(2, rel=0.05) and r["nis_in_95_fraction"] == pytest.approx(0.95, abs=0.01)
    t = np.arange(4000) * 0.05
    x, y = 10 + 3 * t + rng.normal(0, 0.2, t.size), 0.05 * np.sin(t) + rng.normal(0, 0.1, t.size)
    tr = Track("a", "car", "ego", t, x, y, *(np.full(t.size, np.nan),) * 3)
    est = estimate_position_noise([tr])
    assert est["sigma_x_m"] == pytest.approx(0.2, rel=0.15) and est["sigma_y_m"] == pytest.approx(0.1, rel=0.15)
