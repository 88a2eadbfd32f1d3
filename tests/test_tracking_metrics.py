"""Multi-target metrics (egotrack.analysis.multitarget) against Stone Soup's GOSPAMetric and
OSPAMetric on random sets, and the simulated detections (egotrack.simulation.detections) against
their definition."""

import datetime

import numpy as np
import pytest

from egotrack.analysis.multitarget import gospa, identity_switches, ospa
from egotrack.errors import ConfigError, InputError
from egotrack.simulation.detections import DetectionSettings, FieldOfView, radar_measurement, simulate_scan
from egotrack.simulation.scenes import recording_scenes, synthetic_recording


def _states(points, t):
    pytest.importorskip("stonesoup")  # the independent GOSPA/OSPA
    from stonesoup.types.state import State

    return [State(np.asarray(p, dtype=float).reshape(-1, 1), timestamp=t) for p in points]


def _brute_ospa(X, Y, c, p=2):
    import itertools

    small, large = (X, Y) if len(X) <= len(Y) else (Y, X)
    n = len(large)
    best = min(sum(min(np.linalg.norm(small[i] - large[j]), c) ** p for i, j in enumerate(perm))
               for perm in itertools.permutations(range(n), len(small)))
    return ((best + c**p * (n - len(small))) / n) ** (1 / p)


@pytest.mark.parametrize("seed", range(25))
def test_gospa_and_ospa_equal_stone_soup_on_random_sets(seed):
    pytest.importorskip("stonesoup")
    from stonesoup.metricgenerator.ospametric import GOSPAMetric, OSPAMetric

    rng = np.random.default_rng(seed)
    n, m = rng.integers(0, 7, 2)
    X = rng.uniform(-10, 10, (n, 2))
    Y = np.concatenate([X[: min(n, m)] + rng.normal(size=(min(n, m), 2)) * 2, rng.uniform(-10, 10, (m - min(n, m), 2))])
    c = float(rng.choice([1.0, 3.0, 8.0]))
    t = datetime.datetime(2020, 1, 1)
    ours = gospa(X, Y, c)
    if n + m:
        theirs = GOSPAMetric(p=2, c=c).compute_gospa_metric(_states(Y, t), _states(X, t))[0].value
        assert ours.distance == pytest.approx(theirs["distance"], abs=1e-9)
        assert ours.localisation == pytest.approx(theirs["localisation"], abs=1e-9)
        assert ours.missed == pytest.approx(theirs["missed"], abs=1e-9)
        assert ours.false == pytest.approx(theirs["false"], abs=1e-9)
        # OSPA: the minimum over assignments by brute force; Stone Soup's OSPAMetric assigns on min(d, c),
        # not on min(d, c)^p, so it can only be larger (it is, for some of these sets)
        theirs_ospa = OSPAMetric(p=2, c=c).compute_OSPA_distance(_states(Y, t), _states(X, t)).value
        assert ospa(X, Y, c) == pytest.approx(_brute_ospa(X, Y, c), abs=1e-9)
        assert ospa(X, Y, c) <= theirs_ospa + 1e-9
    else:
        assert ours.distance == 0.0 and ospa(X, Y, c) == 0.0
    assert ours.distance**2 == pytest.approx(ours.localisation + ours.missed + ours.false)


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0, 3.0])
def test_a_pair_beyond_the_cut_off_is_never_matched(p):
    """A truth and an estimate farther apart than c are one missed and one false target, for every
    exponent and cut-off: the pair test compared costs, c**p against NumPy's min(d, c)**p, which
    differ by an ulp for about 5 % of cut-offs at p = 3 (found by review: localisation 28.56 where
    it must be 0)."""
    rng = np.random.default_rng(int(p * 10))
    for c in np.concatenate([[3.0567642507156956], rng.uniform(0.5, 9.5, 300)]):
        g = gospa([[0.0, 0.0]], [[10.0, 0.0]], c=float(c), p=p)
        assert g.localisation == 0.0 and list(g.assignment) == [-1]
        assert g.missed == g.false == c**p / 2


def test_gospa_by_hand_and_bad_input():
    g = gospa([[0.0, 0.0], [10.0, 0.0]], [[0.0, 1.0], [30.0, 30.0]], c=5.0)
    assert (g.localisation, g.missed, g.false) == (1.0, 12.5, 12.5)
    assert list(g.assignment) == [0, -1]
    assert ospa([[0.0, 0.0]], [], 5.0) == 5.0
    with pytest.raises(InputError, match="c:"):
        gospa([[0, 0]], [[0, 0]], c=0.0)
    with pytest.raises(InputError, match="truth: non-finite"):
        gospa([[np.nan, 0]], [[0, 0]], c=1.0)
    with pytest.raises(InputError, match="different dimension"):
        gospa([[0, 0]], [[0, 0, 0]], c=1.0)
    with pytest.raises(InputError, match="truth: expected an array of numbers"):
        gospa([[0, 0], [1]], [[0, 0]], c=1.0)
    with pytest.raises(InputError, match="estimates: expected an array of numbers"):
        ospa([[0, 0]], [["a", "b"]], c=1.0)
    with pytest.raises(InputError, match="c: expected a number, got '5'"):
        gospa([[0, 0]], [[0, 0]], c="5")
    with pytest.raises(InputError, match="p: expected a number"):
        ospa([[0, 0]], [[0, 0]], c=1.0, p=None)
    for c, p in ((1e200, 2.0), (10.0, 2000.0)):  # (an OverflowError from inside; a fuzzing review)
        with pytest.raises(InputError, match=r"c, p: c\*\*p .* beyond double precision"):
            gospa([[0, 0]], [[0, 0]], c=c, p=p)


def test_identity_switches_count_changes_of_the_matched_track():
    truths = [["a", "b"], ["a", "b"], ["a", "b"], ["a"], ["a"]]
    matched = [[1, 2], [1, None], [2, 1], [2], [3]]
    assert identity_switches(truths, matched) == 3  # a: 1 -> 2 -> 3, b: 2 -> 1


def test_detections_follow_pd_clutter_and_the_field_of_view():
    s = DetectionSettings(pd=0.7, clutter_per_scan=4.0, position_std_m=0.2)
    fov = s.field_of_view
    truth = np.array([[30.0, 0.0], [50.0, 10.0], [10.0, 30.0], [np.nan, np.nan]])  # the third: at 71.6°, outside
    assert list(fov.contains(truth)) == [True, True, False, False]
    rng = np.random.default_rng(0)
    scans = [simulate_scan(truth, s, rng) for _ in range(4000)]
    hits = np.array([[np.sum(sc.origin == i) for i in range(4)] for sc in scans])
    assert hits[:, :2].mean() == pytest.approx(0.7, abs=0.02)
    assert hits[:, 2:].sum() == 0
    clutter = np.array([np.sum(sc.origin < 0) for sc in scans])
    assert clutter.mean() == pytest.approx(4.0, abs=0.1) and clutter.var() == pytest.approx(4.0, rel=0.1)
    z = np.concatenate([sc.z[sc.origin < 0] for sc in scans])
    assert np.all(fov.contains(z))
    r2 = np.sum(z**2, axis=1)  # uniform in area: r^2 uniform on [min^2, max^2]
    assert np.mean(r2) == pytest.approx(0.5 * (fov.range_m**2 + fov.min_range_m**2), rel=0.02)
    err = np.concatenate([sc.z[sc.origin == 0] - truth[0] for sc in scans])
    assert err.std(axis=0) == pytest.approx([0.2, 0.2], rel=0.05)
    assert s.clutter_density == pytest.approx(4.0 / fov.area)
    again = simulate_scan(truth, s, np.random.default_rng(5))
    np.testing.assert_array_equal(again.z, simulate_scan(truth, s, np.random.default_rng(5)).z)


def test_radar_range_rate_is_the_derivative_of_range():
    """Relative motion p(t) = p0 + v t (no frame rotation): the range rate equals d|p|/dt."""
    p0, v = np.array([[30.0, -5.0]]), np.array([[-4.0, 2.0]])
    h = 1e-6
    rate = (np.hypot(*(p0 + v * h).T) - np.hypot(*(p0 - v * h).T)) / (2 * h)
    z = radar_measurement(p0, v)
    assert z[0, 2] == pytest.approx(rate[0], rel=1e-8)
    assert z[0, 1] == pytest.approx(np.arctan2(-5.0, 30.0))
    s = DetectionSettings(sensor="radar", clutter_per_scan=3.0)
    det = simulate_scan(p0, s, np.random.default_rng(1), v)
    assert det.z.shape[1] == 3
    with pytest.raises(InputError, match="velocities"):
        simulate_scan(p0, s, np.random.default_rng(1))


def test_detection_settings_are_checked():
    with pytest.raises(ConfigError, match="fov_deg"):
        DetectionSettings(fov_deg=400.0)
    with pytest.raises(ConfigError, match="min_range_m"):
        DetectionSettings(min_range_m=100.0)
    with pytest.raises(ConfigError, match="pd"):
        DetectionSettings(pd=1.5)
    assert FieldOfView(10.0, 360.0).contains([[-5.0, 0.0]])[0]


def test_synthetic_scene_has_targets_appearing_and_leaving():
    rec = synthetic_recording(3, duration_s=12.0, targets=8)
    (scene,) = recording_scenes(rec)
    fov = DetectionSettings().field_of_view
    inside = np.array([fov.contains(p) for p in scene.positions])  # (K, M)
    assert scene.steps == 121 and len(scene.target_ids) == 8
    enter = [int(np.argmax(c)) for c in inside.T if c.any()]
    assert max(enter) > 10  # some appear later
    assert any(c.any() and not c[-1] for c in inside.T)  # some leave
    assert np.nanmax(np.abs(scene.ego.yaw_rate)) == pytest.approx(0.2)
    # the truth in the ego frame is the global truth rotated into the ego's axes
    tr = rec.targets[scene.target_ids[0]]
    k = int(np.searchsorted(scene.t, tr.t[0]))
    e = rec.ego.at(scene.t[k:k + 1])
    c, s = np.cos(e["yaw"][0]), np.sin(e["yaw"][0])
    dx, dy = tr.x[0] - e["x"][0], tr.y[0] - e["y"][0]
    np.testing.assert_allclose(scene.positions[k, 0], [c * dx + s * dy, -s * dx + c * dy], atol=1e-9)
    with pytest.raises(InputError, match="kinds"):
        synthetic_recording(0, kinds=("flying",))


def test_clear_mot_and_hota_through_trackeval():
    pytest.importorskip("trackeval")
    from egotrack.analysis.multitarget import clear_mot_hota

    truths = [["a", "b"]] * 6
    pos = [np.array([[0.0, 0.0], [10.0, 0.0]])] * 6
    perfect = clear_mot_hota(truths, pos, [[1, 2]] * 6, pos, 5.0)
    assert perfect == {"MOTA": 1.0, "MOTP": 1.0, "IDSW": 0, "HOTA": 1.0, "DetA": 1.0, "AssA": 1.0}
    swapped = clear_mot_hota(truths, pos, [[1, 2]] * 3 + [[2, 1]] * 3, pos, 5.0)
    assert swapped["IDSW"] == 2 and swapped["MOTA"] == pytest.approx(1 - 2 / 12)
    assert swapped["DetA"] == 1.0 and swapped["AssA"] < 1.0
    shifted = [p + np.array([3.0, 0.0]) for p in pos]  # 3 m > c / 2: no match
    off = clear_mot_hota(truths, pos, [[1, 2]] * 6, shifted, 5.0)
    assert off["MOTA"] == pytest.approx(-1.0) and off["DetA"] < 0.5
