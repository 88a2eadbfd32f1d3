"""The tracker's compiled bookkeeping (egotrack.tracking.compiled) against its NumPy reference:
the same gated pairs, assignments, track management and birth pairs, and the same tracks from a
whole run (the reference is itself held to brute force in test_tracking.py)."""

import functools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from egotrack.tracking import Initiator, Tracker, TrackerConfig, gate
from egotrack.tracking.association import clusters, gnn_pairs, jpda
from egotrack.tracking.birth import pair_detections
from egotrack.tracking.compiled import lone_assignment, nearest_pairs
from egotrack.tracking.gating import Gating
from egotrack.tracking.tracker import _RECORD, _Book

seeds = st.integers(0, 2**32 - 1)


@functools.cache
def _model_c():
    from egotrack.experiments.setup import NoiseModel, tracking_filter
    from egotrack.simulation.detections import DetectionSettings

    return tracking_filter("C", "exact", NoiseModel(), DetectionSettings(position_std_m=0.3))


def _tracker(cfg: TrackerConfig) -> Tracker:
    m, ekf, sensor = _model_c()
    return Tracker(ekf, sensor, Initiator(m, sensor), cfg)


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(0, 6), st.integers(0, 30), st.sampled_from([2, 3]))
def test_the_compiled_gate_keeps_the_same_pairs(seed, T, D, m):
    rng = np.random.default_rng(seed)
    z_pred = rng.normal(size=(T, m)) * 5
    z_pred[:, 1] = rng.uniform(-np.pi, np.pi, T)
    A = rng.normal(size=(T, m, m))
    S = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(m)
    dets = (z_pred[rng.integers(0, T, D)] if T else np.zeros((D, m))) + rng.normal(size=(D, m)) * 2
    ref = gate(z_pred, S, dets, 9.21, (1,))
    got = gate(z_pred, S, dets, 9.21, (1,), compiled=True)
    # a pair within rounding of the gate's edge may fall either side
    edge = np.abs(ref.d2 - 9.21) < 1e-9
    assert not np.any(edge)
    np.testing.assert_array_equal(got.track, ref.track)
    np.testing.assert_array_equal(got.detection, ref.detection)
    np.testing.assert_allclose(got.d2, ref.d2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got.log_g, ref.log_g, rtol=1e-9, atol=1e-12)


def test_the_compiled_gate_leaves_a_covariance_without_cholesky_to_numpy():
    S = np.array([[[1.0, 0.0], [0.0, -1.0]], [[1.0, 0.0], [0.0, 1.0]]])  # indefinite, then fine
    z_pred = np.zeros((2, 2))
    dets = np.array([[0.5, 0.0], [0.0, 0.5]])
    ref = gate(z_pred, S, dets, 9.0)
    got = gate(z_pred, S, dets, 9.0, compiled=True)
    np.testing.assert_array_equal(got.track, ref.track)
    np.testing.assert_array_equal(got.d2, ref.d2)  # the NumPy gate decided: identical


@settings(max_examples=80, deadline=None)
@given(seeds, st.integers(1, 6), st.integers(1, 12), st.floats(0.05, 0.6))
def test_the_compiled_assignment_equals_the_reference(seed, T, D, density):
    rng = np.random.default_rng(seed)
    pairs = [(t, d) for t in range(T) for d in range(D) if rng.uniform() < density]
    track = np.array([p[0] for p in pairs], dtype=np.intp)
    det = np.array([p[1] for p in pairs], dtype=np.intp)
    g = Gating(track, det, np.ones(len(pairs)), np.zeros(len(pairs)), T, D)
    r = rng.normal(size=len(pairs)) * 2
    np.testing.assert_array_equal(gnn_pairs(g, r, compiled=True), gnn_pairs(g, r))
    # rounded: equal totals happen; both are then optimal, valid assignments (not always the same)
    r = np.round(r, 1)
    got, ref = gnn_pairs(g, r, compiled=True), gnn_pairs(g, r)
    assert r[got[got >= 0]].sum() == pytest.approx(r[ref[ref >= 0]].sum(), abs=1e-9)
    assert np.all(r[got[got >= 0]] > 0) and np.unique(det[got[got >= 0]]).size == np.sum(got >= 0)
    np.testing.assert_array_equal(track[got[got >= 0]], np.flatnonzero(got >= 0))
    _, cluster, n_clusters = lone_assignment(track, det, r, T, D)
    ref = clusters(g)
    np.testing.assert_array_equal(cluster >= 0, ref.size[ref.track_label] >= 2)
    assert n_clusters == np.sum(ref.size >= 2)
    for c in range(n_clusters):  # the same partition, whatever the labels
        assert np.unique(ref.track_label[cluster == c]).size == 1


@settings(max_examples=80, deadline=None)
@given(seeds, st.integers(1, 6), st.integers(1, 10), st.floats(0.05, 0.7), st.sampled_from([1, 8, 5000]))
def test_the_compiled_jpda_equals_the_reference(seed, T, D, density, max_events):
    rng = np.random.default_rng(seed)
    pairs = [(t, d) for t in range(T) for d in range(D) if rng.uniform() < density]
    track = np.array([p[0] for p in pairs], dtype=np.intp)
    det = np.array([p[1] for p in pairs], dtype=np.intp)
    r = rng.normal(size=len(pairs)) * 3
    g = Gating(track, det, np.ones(len(pairs)), np.zeros(len(pairs)), T, D)
    ref, got = jpda(g, r, max_events), jpda(g, r, max_events, compiled=True)
    np.testing.assert_allclose(got.beta, ref.beta, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got.beta_missed, ref.beta_missed, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(got.log_ratio, ref.log_ratio, rtol=1e-12, atol=1e-14)
    assert (got.approximated, got.largest_cluster) == (ref.approximated, ref.largest_cluster)


@settings(max_examples=80, deadline=None)
@given(seeds, st.integers(0, 12), st.sampled_from(["score", "m_of_n"]), st.sampled_from(["misses", "score"]),
       st.integers(1, 64), st.integers(1, 64))
def test_the_compiled_management_equals_the_reference(seed, n, confirmation, deletion, window, delete_window):
    rng = np.random.default_rng(seed)
    cfg = TrackerConfig(confirmation=confirmation, deletion=deletion, confirm_window=window,
                        confirm_hits=int(rng.integers(1, window + 1)), delete_window=delete_window,
                        delete_misses=int(rng.integers(1, delete_window + 1)), max_position_std_m=2.0)
    rows = np.zeros(n, dtype=_RECORD)
    rows["ids"] = np.arange(n)
    rows["status"] = rng.integers(0, 2, n)
    rows["score"] = rng.normal(size=n) * 10
    rows["peak"] = rows["score"] + rng.uniform(0, 10, n)
    rows["hits"] = rng.integers(0, 2**63, n, dtype=np.uint64) * np.uint64(2) + rng.integers(0, 2, n, dtype=np.uint64)
    rows["age"] = rng.integers(1, 100, n)
    book = _Book(rows)
    hit = rng.uniform(size=n) < 0.5
    gain = rng.normal(size=n) * 5
    nis = np.where(hit, rng.uniform(0, 9, n), np.nan)
    A = rng.normal(size=(n, 6, 6)) * rng.uniform(0.1, 1.5, (n, 1, 1))
    P = A @ np.swapaxes(A, 1, 2)

    class State:
        pass

    state = State()
    state.P = P
    out = {}
    for compiled in (False, True):
        tracker = _tracker(cfg)
        tracker._compiled = compiled
        out[compiled] = tracker._manage(state, book, hit, gain, nis)
    (ref, dead_ref), (got, dead) = out[False], out[True]
    np.testing.assert_array_equal(dead, dead_ref)
    for name in _RECORD.names:
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


@settings(max_examples=60, deadline=None)
@given(seeds, st.integers(0, 15), st.integers(0, 15), st.floats(0.5, 4.0))
def test_the_compiled_birth_pairs_equal_the_reference(seed, n_prev, n_cur, radius):
    rng = np.random.default_rng(seed)
    # integer positions: many exactly equal distances, so the order of ties is tested too
    prev = rng.integers(0, 6, (n_prev, 2)).astype(float)
    cur = rng.integers(0, 6, (n_cur, 2)).astype(float)
    ip, ic = pair_detections(prev, cur, radius)
    if n_prev and n_cur:
        jp, jc = nearest_pairs(prev, cur, radius)
        np.testing.assert_array_equal(jp, ip)
        np.testing.assert_array_equal(jc, ic)


@settings(max_examples=20, deadline=None)
@given(seeds, st.integers(70, 130), st.integers(70, 130), st.sampled_from([1.0, 3.0, 50.0]))
def test_the_compiled_choice_among_many_candidates_equals_the_reference(seed, n_prev, n_cur, radius):
    """Beyond BRUTE_FORCE_PAIRS (the k-d tree's candidates) the tracker's numba path chooses with
    greedy_pairs: the same pairs as the Python loop, ties included (integer positions), up to a
    radius over the whole field. The Python loop had taken about 1 s for 10⁶ candidates (review)."""
    from egotrack.tracking.birth import BRUTE_FORCE_PAIRS

    rng = np.random.default_rng(seed)
    prev = rng.integers(0, 10, (n_prev, 2)).astype(float)
    cur = rng.integers(0, 10, (n_cur, 2)).astype(float)
    assert n_prev * n_cur > BRUTE_FORCE_PAIRS
    ip, ic = pair_detections(prev, cur, radius)
    jp, jc = pair_detections(prev, cur, radius, compiled=True)
    assert ip.size == min(n_prev, n_cur) or radius < 50.0  # (the whole field: everything pairs)
    np.testing.assert_array_equal(jp, ip)
    np.testing.assert_array_equal(jc, ic)


@pytest.mark.parametrize("association", ["gnn", "jpda"])
def test_a_run_gives_the_same_tracks_compiled_or_not(association):
    from egotrack.experiments.setup import NoiseModel, tracking_filter
    from egotrack.simulation.detections import DetectionSettings, FieldOfView

    m, ekf, sensor = tracking_filter("C", "exact", NoiseModel(), DetectionSettings(position_std_m=0.3))
    fov = FieldOfView(80.0, 120.0, 1.0)
    lam = 3.0 / fov.area
    cfg = TrackerConfig(association=association, clutter_density=lam, new_target_density=lam)
    rng = np.random.default_rng(5)
    x_ego = np.array([0.0, 0.0, 0.0, 0.1, 15.0, 0.0])
    P_ego = np.diag([0.0, 0.0, 0.0, 1e-4, 0.01, 0.01])
    targets = np.array([[20.0, 2.0], [25.0, 2.5], [40.0, -3.0], [60.0, 5.0]])  # two close: shared gates
    scans = []
    for k in range(60):
        truth = targets + k * 0.1 * np.array([[-1.0, 0.05], [-1.2, 0.0], [0.5, 0.1], [-0.3, -0.1]])
        seen = rng.uniform(size=len(truth)) < 0.9
        z = np.concatenate([truth[seen] + rng.normal(size=(int(seen.sum()), 2)) * 0.3,
                            fov.sample(rng.poisson(3.0), rng)])
        scans.append((k * 0.1, z[rng.permutation(len(z))]))
    runs = {}
    for compiled in (False, True):
        tracker = Tracker(ekf, sensor, Initiator(m, sensor), cfg, coverage=fov)
        tracker._compiled = compiled
        runs[compiled] = [tracker.step(t, z, x_ego, P_ego) for t, z in scans]
    assert sum(r.ids.size for r in runs[True]) > 60  # tracks were confirmed
    assert max(r.gated_pairs for r in runs[True]) > 0
    for a, b in zip(runs[False], runs[True], strict=True):
        np.testing.assert_array_equal(b.ids, a.ids)
        np.testing.assert_array_equal(b.detection_track, a.detection_track)
        assert (b.births, b.deaths, b.n_tracks) == (a.births, a.deaths, a.n_tracks)
        np.testing.assert_allclose(b.x, a.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(b.P, a.P, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", ["C", "A"])
def test_the_compiled_two_point_start_equals_the_reference(name):
    """Random pairs, some at zero speed over ground (the heading from 0/0: reset to its prior)."""
    from egotrack.compiled.relative import relative_model
    from egotrack.filters.init import two_point_estimate

    rng = np.random.default_rng(11)
    fast = relative_model(name)
    slow = relative_model(name, backend="numpy")
    B = 40
    z1 = rng.uniform(-50, 50, (B, 2))
    x_ego = np.column_stack([np.zeros((B, 3)), rng.normal(size=B) * 0.2, rng.uniform(5, 25, B), rng.normal(size=B)])
    v = rng.normal(size=(B, 2)) * 10
    v[:5] = 0.0  # relative velocity zero, and the ego standing: zero speed over ground
    x_ego[:5, 3:] = 0.0
    z0 = z1 - v * 0.1
    R = np.array([[0.3, 0.05], [0.05, 0.2]])
    got = two_point_estimate(fast, z0, z1, 0.1, x_ego, R)
    ref = two_point_estimate(slow, z0, z1, 0.1, x_ego, R)
    np.testing.assert_allclose(got.x, ref.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(got.P, ref.P, rtol=1e-10, atol=1e-12)
    assert np.all(np.isfinite(got.P)) and np.array_equal(got.P, np.swapaxes(got.P, 1, 2))
    if name == "C":  # the heading of a standing target: reset to its prior, uncorrelated
        from egotrack.filters.init import _two_point_priors

        np.testing.assert_array_equal(got.P[:5, 2, 2], _two_point_priors(fast).prior[2])
        np.testing.assert_array_equal(got.P[:5, 2, :2], 0.0)


@settings(max_examples=40, deadline=None)
@given(seeds, st.integers(1, 5), st.integers(0, 12))
def test_the_compiled_pda_merge_equals_moment_matching(seed, n_tracks, n_posts):
    """Predictions and their updates (headings near ±π) merged with their association weights."""
    from egotrack.filters.mixture import moment_match
    from egotrack.tracking.compiled import pda_merge

    rng = np.random.default_rng(seed)
    n = 6
    x = rng.normal(size=(n_tracks, n))
    x[:, 2] = rng.choice([-1, 1], n_tracks) * (np.pi - rng.uniform(0, 0.2, n_tracks))
    A = rng.normal(size=(n_tracks, n, n))
    P = A @ np.swapaxes(A, 1, 2)
    owner = np.sort(rng.integers(0, n_tracks, n_posts))
    x_post = x[owner] + rng.normal(size=(n_posts, n)) * 0.3
    B = rng.normal(size=(n_posts, n, n))
    P_post = B @ np.swapaxes(B, 1, 2)
    beta = rng.uniform(0.01, 1, n_posts)
    missed = rng.uniform(0.01, 1, n_tracks)
    angles = np.zeros(n, dtype=bool)
    angles[2] = True
    mean, cov = pda_merge(x, P, missed, x_post, P_post, owner, beta, angles)
    for i in range(n_tracks):
        mine = owner == i
        w = np.concatenate([[missed[i]], beta[mine]])
        m_ref, c_ref = moment_match((w / w.sum())[None], np.concatenate([x[i:i + 1], x_post[mine]])[None],
                                    np.concatenate([P[i:i + 1], P_post[mine]])[None], angle_indices=(2,),
                                    reference=np.zeros(1, int))
        np.testing.assert_allclose(mean[i], m_ref[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(cov[i], c_ref[0], rtol=1e-11, atol=1e-12)


@pytest.mark.parametrize("compiled", [False, True])
def test_pairs_not_sorted_by_track_give_the_same_association(compiled):
    """A hand-made Gating in another order than the gate's: the compiled solvers need the gate's
    order and leave anything else to the NumPy reference, which does not care."""
    g = Gating(np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1]), np.ones(4), np.zeros(4), 2, 2)
    r = np.array([3.0, 0.5, 0.2, 2.0])
    order = np.lexsort((g.detection, g.track))
    s = Gating(g.track[order], g.detection[order], g.d2[order], g.log_g[order], 2, 2)
    np.testing.assert_array_equal(gnn_pairs(g, r, compiled=compiled), [0, 3])
    np.testing.assert_array_equal(order[gnn_pairs(s, r[order], compiled=compiled)], [0, 3])
    np.testing.assert_allclose(jpda(g, r, compiled=compiled).beta_missed, jpda(s, r[order]).beta_missed, rtol=1e-12)


def test_outside_equals_the_field_of_view_for_any_position():
    from egotrack.simulation.detections import FieldOfView
    from egotrack.tracking.compiled import outside

    x = np.array([[10.0, 0.0], [np.inf, 0.0], [np.inf, np.nan], [np.nan, 1.0], [0.5, 0.0], [5.0, 9.0], [-3.0, 0.1]])
    for fov in (FieldOfView(np.inf, 360.0), FieldOfView(80.0, 120.0, 1.0), FieldOfView(20.0, 360.0)):
        got = outside(x, 0, 1, fov.min_range_m, fov.range_m, 0.5 * fov.angle_rad, fov.fov_deg < 360.0)
        np.testing.assert_array_equal(got, ~fov.contains(x), err_msg=str(fov))


def test_management_of_non_finite_scores_equals_the_reference():
    rows = np.zeros(4, dtype=_RECORD)
    rows["score"] = [1.0, np.nan, 2.0, 5.0]
    rows["peak"] = [3.0, 3.0, np.nan, 5.0]
    rows["age"] = 1
    gain = np.array([np.nan, 1.0, 1.0, np.inf])
    P = np.tile(np.eye(6), (4, 1, 1))

    class State:
        pass

    state = State()
    state.P = P
    out = []
    for compiled in (False, True):
        tracker = _tracker(TrackerConfig())
        tracker._compiled = compiled
        out.append(tracker._manage(state, _Book(rows.copy()), np.ones(4, bool), gain, np.zeros(4)))
    (ref, dead_ref), (got, dead) = out
    np.testing.assert_array_equal(dead, dead_ref)
    for name in _RECORD.names:
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)


def test_the_settings_are_fixed_at_construction():
    tracker = _tracker(TrackerConfig())
    with pytest.raises(AttributeError):
        tracker.config = TrackerConfig(confirmation="m_of_n")
