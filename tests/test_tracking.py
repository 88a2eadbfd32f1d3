"""The multi-target tracker (egotrack.tracking) on hand-built cases, against independent truth:
brute-force enumeration of assignments and joint events, the textbook PDA update, a plain loop
for gating, and the truth of the targets."""

import itertools
import time

import numpy as np
import pytest

from egotrack.errors import ConfigError, InputError
from egotrack.experiments.setup import NoiseModel, tracking_filter
from egotrack.geometry import wrap_angle
from egotrack.simulation.detections import DetectionSettings, FieldOfView
from egotrack.tracking import (
    CONFIRMED,
    Initiator,
    Tracker,
    TrackerConfig,
    gate,
    gate_threshold,
    global_positions,
    gnn,
    jpda,
    pair_detections,
    tracks_table,
)
from egotrack.tracking.association import clusters
from egotrack.tracking.gating import Gating

DT = 0.1
X_EGO = np.array([0.0, 0.0, 0.0, 0.0, 15.0, 0.0])  # straight at 15 m/s
P_EGO = np.diag([0.0, 0.0, 0.0, 1e-4, 0.01, 0.01])
FOV = FieldOfView(80.0, 120.0, 1.0)


@pytest.fixture(scope="module")
def model_c():
    return tracking_filter("C", "exact", NoiseModel(), DetectionSettings(position_std_m=0.3))


def _tracker(model_c, **changes):
    m, ekf, sensor = model_c
    lam = 2.0 / FOV.area
    cfg = TrackerConfig(clutter_density=lam, new_target_density=lam).replace(**changes)
    return Tracker(ekf, sensor, Initiator(m, sensor, cfg.initiation), cfg, coverage=FOV)


def _scan(rng, truth, pd=1.0, clutter=0.0, sigma=0.3):
    """Detections of true relative positions (N, 2) (NaN rows: absent) plus clutter in FOV."""
    truth = np.asarray(truth, dtype=float).reshape(-1, 2)
    seen = FOV.contains(truth) & (rng.uniform(size=truth.shape[0]) < pd)
    z = np.concatenate([truth[seen] + rng.normal(size=(int(seen.sum()), 2)) * sigma,
                        FOV.sample(rng.poisson(clutter), rng)])
    return z[rng.permutation(z.shape[0])]


def _near(result, p, tol):
    """Id of the confirmed track within tol of p, or None."""
    if result.ids.size == 0:
        return None
    d = np.hypot(*(result.x[:, :2] - p).T)
    i = int(np.argmin(d))
    return int(result.ids[i]) if d[i] < tol else None


# -- gating and association against brute force -----------------------------------------------

@pytest.mark.parametrize("compiled", [False, True])
def test_gating_equals_a_loop_over_pairs_with_wrapped_angles(compiled):
    rng = np.random.default_rng(0)
    T, D, m = 5, 40, 3
    z_pred = rng.normal(size=(T, m)) * 5
    z_pred[:, 1] = rng.uniform(-np.pi, np.pi, T)
    A = rng.normal(size=(T, m, m))
    S = A @ np.swapaxes(A, 1, 2) + np.eye(m)
    dets = z_pred[rng.integers(0, T, D)] + rng.normal(size=(D, m)) * 1.5
    dets[:, 1] = wrap_angle(dets[:, 1])
    g = gate(z_pred, S, dets, 9.0, angle_components=(1,), compiled=compiled)
    expect = []
    for t in range(T):
        for d in range(D):
            nu = dets[d] - z_pred[t]
            nu[1] = wrap_angle(nu[1])
            d2 = float(nu @ np.linalg.solve(S[t], nu))
            if d2 <= 9.0:
                ll = -0.5 * (d2 + np.log(np.linalg.det(2 * np.pi * S[t])))
                expect.append((t, d, d2, ll))
    got = list(zip(g.track, g.detection, g.d2, g.log_g, strict=True))
    assert len(got) == len(expect) > 5
    for (t, d, d2, ll), (t2, d_2, e2, l2) in zip(got, expect, strict=True):
        assert (t, d) == (t2, d_2)
        assert d2 == pytest.approx(e2, rel=1e-10) and ll == pytest.approx(l2, rel=1e-10)


def _random_gating(rng, T, D, density=0.5):
    pairs = [(t, d) for t in range(T) for d in range(D) if rng.uniform() < density]
    track = np.array([p[0] for p in pairs], dtype=np.intp)
    det = np.array([p[1] for p in pairs], dtype=np.intp)
    d2 = rng.uniform(0, 9, len(pairs))
    return Gating(track, det, d2, -0.5 * d2 - 1.0, T, D), rng.normal(size=len(pairs)) * 2


def _events(g, r):
    """Every joint event (track -> pair index or None), and its log weight, by brute force."""
    options = [[None] + [k for k in range(g.track.size) if g.track[k] == t] for t in range(g.n_tracks)]
    for choice in itertools.product(*options):
        dets = [g.detection[k] for k in choice if k is not None]
        if len(dets) == len(set(dets)):
            yield choice, sum(r[k] for k in choice if k is not None)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_gnn_is_the_most_likely_joint_event(seed, compiled):
    rng = np.random.default_rng(seed)
    # dense gates share detections (clusters, the assignment); sparse ones mostly do not
    g, r = _random_gating(rng, 4, 5 if seed % 2 else 12, density=0.5 if seed % 2 else 0.15)
    best = max(_events(g, r), key=lambda e: e[1])
    assigned = gnn(g, r, compiled=compiled)
    got = sum(r[np.flatnonzero((g.track == t) & (g.detection == assigned[t]))[0]] for t in range(4)
              if assigned[t] >= 0)
    assert got == pytest.approx(best[1], abs=1e-12)
    assert len(set(assigned[assigned >= 0])) == np.sum(assigned >= 0)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_exact_jpda_marginals_equal_enumeration(seed, compiled):
    rng = np.random.default_rng(seed)
    g, r = _random_gating(rng, 3, 4 if seed % 2 else 9, density=0.5 if seed % 2 else 0.2)
    events = list(_events(g, r))
    w = np.exp([lw for _, lw in events])
    w /= w.sum()
    beta = np.zeros(g.track.size)
    for (choice, _), p in zip(events, w, strict=True):
        for k in choice:
            if k is not None:
                beta[k] += p
    res = jpda(g, r, max_events=10**6, compiled=compiled)
    np.testing.assert_allclose(res.beta, beta, atol=1e-12)
    # the scan's likelihood ratio against a miss, per track: 1 + Σ_j e^r_ij
    ratio = [1 + np.exp(r[g.track == t]).sum() for t in range(3)]
    np.testing.assert_allclose(np.exp(res.log_ratio), ratio, rtol=1e-12)
    assert res.approximated == 0
    missed = [1 - beta[g.track == t].sum() for t in range(3)]
    np.testing.assert_allclose(res.beta_missed, missed, atol=1e-12)


@pytest.mark.parametrize("compiled", [False, True])
def test_cheap_jpda_beyond_the_cap_exact_for_a_lone_track(compiled):
    rng = np.random.default_rng(3)
    g, r = _random_gating(rng, 3, 4, density=0.9)
    res = jpda(g, r, max_events=1, compiled=compiled)
    assert res.approximated == 1
    assert np.all(res.beta >= 0) and np.all(res.beta_missed >= 0)
    # one track: cheap JPDA is the exact single-track PDA weight
    lone = Gating(np.zeros(3, np.intp), np.arange(3), np.ones(3), np.zeros(3), 1, 3)
    rr = np.array([0.5, -1.0, 2.0])
    lone_beta = jpda(lone, rr, max_events=1, compiled=compiled).beta
    np.testing.assert_allclose(lone_beta, np.exp(rr) / (1 + np.exp(rr).sum()), rtol=1e-12)


def test_clusters_are_connected_components():
    # tracks 0-1 share detection 1; track 2 alone; track 3 without pairs; 4-5-6 chained by detections 4, 5
    pairs = [(0, 0), (0, 1), (1, 1), (2, 2), (4, 4), (5, 4), (5, 5), (6, 5)]
    g = Gating(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]), np.zeros(8), np.zeros(8), 7, 6)
    lab = clusters(g).track_label
    assert lab[0] == lab[1] and lab[4] == lab[5] == lab[6]
    assert len({lab[0], lab[2], lab[3], lab[4]}) == 4


def test_pairing_is_nearest_first_and_one_to_one():
    prev = np.array([[0.0, 0.0], [10.0, 0.0]])
    cur = np.array([[0.5, 0.0], [0.2, 0.0], [30.0, 0.0]])
    ip, ic = pair_detections(prev, cur, 2.0)
    assert list(zip(ip, ic, strict=True)) == [(0, 1)]
    big = np.random.default_rng(0).uniform(0, 100, size=(200, 2))  # the k-d tree path
    ip, ic = pair_detections(big, big + 0.01, 0.5)
    assert len(ip) == 200 and np.all(ip == ic)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_k_d_tree_pairing_is_the_brute_force_one(seed, monkeypatch):
    """Beyond ``BRUTE_FORCE_PAIRS`` candidate pairs a k-d tree finds them: the same pairs, in the
    same order, as the brute force, in a dense case and with ties (integer positions). It asked
    for the 4 nearest only, with a strict bound, and found 58 pairs where the brute force finds 69
    (found by review)."""
    from egotrack.tracking import birth

    rng = np.random.default_rng(seed)
    cases = [(rng.uniform(0, 10, (70, 2)), rng.uniform(0, 10, (70, 2)), 6.0),
             (rng.integers(0, 8, (90, 2)).astype(float), rng.integers(0, 8, (90, 2)).astype(float), 2.0)]
    for prev, cur, radius in cases:
        assert prev.shape[0] * cur.shape[0] > birth.BRUTE_FORCE_PAIRS  # the tree's path
        tree = pair_detections(prev, cur, radius)
        monkeypatch.setattr(birth, "BRUTE_FORCE_PAIRS", 10**9)
        brute = pair_detections(prev, cur, radius)
        monkeypatch.undo()
        np.testing.assert_array_equal(tree[0], brute[0])
        np.testing.assert_array_equal(tree[1], brute[1])


def test_a_scan_after_a_long_gap_pairs_with_nothing_before_it(model_c):
    """A gap of more than MAX_STEP_S ends every track and the scan starts afresh: its detections do
    not pair with the scan before it, with tracks alive or not (its leftovers had started a track
    from a pair 1500 s apart, with a confident, wrong motion; review)."""
    for with_track in (True, False):
        tracker = _tracker(model_c)
        first = [[20.0, 1.0], [50.0, -10.0]] if with_track else [[50.0, -10.0]]
        for k in range(3):
            tracker.step(0.1 * k, np.array(first if k == 2 else first[:1]) + 0.01 * k, X_EGO, P_EGO)
        res = tracker.step(1500.2, np.array([[30.0, 20.0]]), X_EGO, P_EGO)
        assert res.births == 0 and tracker.n_tracks == 0
        assert tracker.step(1500.3, np.array([[30.1, 20.0]]), X_EGO, P_EGO).births == 1  # afresh: pairs again


# -- the tracker on hand-built scenes ---------------------------------------------------------

@pytest.mark.parametrize("association", ["gnn", "jpda"])
def test_two_crossing_targets_keep_their_identities(model_c, association):
    """Two cars cross in the ego frame (X-shaped, 4 m/s closing laterally) with P_D 0.95 and
    clutter: the track on each car before the crossing is the track on it after."""
    rng = np.random.default_rng(11)
    tracker = _tracker(model_c, association=association)
    ids_before, ids_after = None, None
    for k in range(61):
        t = k * DT
        a, b = np.array([20 + 2 * t, -6 + 2 * t]), np.array([20 + 2 * t, 6 - 2 * t])
        res = tracker.step(t, _scan(rng, [a, b], pd=0.95, clutter=2.0), X_EGO, P_EGO)
        if k == 20:  # t = 2 s, 2 m apart laterally... 4 m
            ids_before = (_near(res, a, 1.5), _near(res, b, 1.5))
        if k == 60:  # t = 6 s, well after the crossing at t = 3 s
            ids_after = (_near(res, a, 1.5), _near(res, b, 1.5))
    assert None not in ids_before and ids_before[0] != ids_before[1]
    assert ids_after == ids_before


@pytest.mark.parametrize("association", ["gnn", "jpda"])
def test_a_target_in_dense_clutter(model_c, association):
    """50 false detections per scan (λ 7.5e-3 / m²): the target keeps one confirmed track within
    1.5 m in nearly every scan once confirmed, and false tracks stay rare."""
    rng = np.random.default_rng(5)
    lam = 50.0 / FOV.area
    tracker = _tracker(model_c, association=association, clutter_density=lam, new_target_density=lam)
    on, false = [], []
    for k in range(80):
        t = k * DT
        p = np.array([30.0 - 1.0 * t, 2.0])
        res = tracker.step(t, _scan(rng, [p], pd=0.9, clutter=50.0), X_EGO, P_EGO)
        if k >= 20:
            on.append(_near(res, p, 1.5) is not None)
            false.append(res.ids.size - int(on[-1]))
    print(f"{association}: on target {np.mean(on):.3f}, false confirmed tracks per scan {np.mean(false):.3f}")
    assert np.mean(on) >= 0.95
    assert np.mean(false) < 0.3


def test_a_missed_detection_is_a_prediction(model_c):
    """Scans without the target's detection: the same track stays confirmed, and its estimate at a
    missed scan is exactly the filter's prediction of the previous one."""
    ekf = model_c[1]
    rng = np.random.default_rng(2)
    tracker = _tracker(model_c)
    prev = None
    for k in range(40):
        t = k * DT
        p = np.array([25.0 + 0.5 * t, -1.0])
        missed = k in (25, 26)
        res = tracker.step(t, np.zeros((0, 2)) if missed else _scan(rng, [p]), X_EGO, P_EGO)
        if k == 24:
            tid, prev = int(res.ids[0]), tracker.state
        if k == 25:
            expect = ekf.predict(prev, DT, X_EGO[None], P_EGO)
            assert list(res.ids) == [tid]
            np.testing.assert_allclose(res.x, expect.x, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(res.P, expect.P, rtol=1e-12, atol=1e-12)
            assert np.isnan(res.nis[0])
    assert list(res.ids) == [tid] and tracker.status[0] == CONFIRMED


def test_a_birth_and_a_death(model_c):
    rng = np.random.default_rng(4)
    tracker = _tracker(model_c)
    confirmed_at, gone_at, births = None, None, 0
    for k in range(60):
        t = k * DT
        p = np.array([40.0 - 2 * t, 3.0]) if 10 <= k < 35 else np.full(2, np.nan)
        res = tracker.step(t, _scan(rng, [p]), X_EGO, P_EGO)
        births += res.births
        if confirmed_at is None and res.ids.size:
            confirmed_at = k
        if confirmed_at is not None and gone_at is None and tracker.n_tracks == 0:
            gone_at = k
    assert births == 1
    assert 12 <= confirmed_at <= 14  # born at the 2nd detection, confirmed at the 4th (3 of 4)
    cfg = tracker.config
    assert gone_at == 34 + cfg.delete_misses  # deleted at the third miss


def test_a_target_leaving_the_field_of_view_is_deleted(model_c):
    """A car overtaken on the left leaves the 120° field of view at 60° bearing; its track dies at
    the first scan whose prediction lies outside."""
    rng = np.random.default_rng(6)
    tracker = _tracker(model_c)
    died = None
    for k in range(80):
        t = k * DT
        p = np.array([20.0 - 4 * t, 8.0])
        res = tracker.step(t, _scan(rng, [p]), X_EGO, P_EGO)
        if k > 10 and died is None and res.deaths:
            died = k
            predicted = p  # the track's prediction is near the truth
    assert died is not None
    bearing = np.degrees(np.arctan2(predicted[1], predicted[0]))
    assert 55 < bearing < 70
    assert tracker.n_tracks == 0


# -- bad input -----------------------------------------------------------------------------------

def _snapshot(tracker):
    st = tracker.state
    return (None if st is None else (st.x.copy(), st.P.copy()), tracker.track_ids, tracker.status, tracker.scores)


def _same(a, b):
    if a[0] is None or b[0] is None:
        assert a[0] is b[0] is None
    else:
        np.testing.assert_array_equal(a[0][0], b[0][0])
        np.testing.assert_array_equal(a[0][1], b[0][1])
    for u, v in zip(a[1:], b[1:], strict=True):
        np.testing.assert_array_equal(u, v)


def test_rejected_scans_change_nothing(model_c):
    """NaN detections, a scan out of time order, a wrong width: a clear InputError, and the run
    goes on exactly as if the bad scan had never come."""
    rng = np.random.default_rng(8)
    scans = [(k * DT, _scan(rng, [[30.0 - k * 0.1, 1.0], [50.0, -4.0]], pd=0.9, clutter=2.0)) for k in range(30)]
    clean = _tracker(model_c)
    for t, z in scans:
        ref = clean.step(t, z, X_EGO, P_EGO)
    tracker = _tracker(model_c)
    for k, (t, z) in enumerate(scans):
        if k == 15:
            before = _snapshot(tracker)
            bad = z.copy()
            bad[0, 1] = np.nan
            with pytest.raises(InputError, match="non-finite detection.*row 0"):
                tracker.step(t, bad, X_EGO, P_EGO)
            with pytest.raises(InputError, match="time order"):
                tracker.step(scans[k - 2][0], z, X_EGO, P_EGO)
            with pytest.raises(InputError, match=r"expected shape \(D, 2\)"):
                tracker.step(t, z[:, :1], X_EGO, P_EGO)
            with pytest.raises(InputError, match="detections: expected an array of numbers"):
                tracker.step(t, [[1.0, 2.0], [3.0]], X_EGO, P_EGO)
            with pytest.raises(InputError, match="detections: expected numbers"):
                tracker.step(t, "abc", X_EGO, P_EGO)
            with pytest.raises(InputError, match="t: expected a finite time"):
                tracker.step("abc", z, X_EGO, P_EGO)
            _same(before, _snapshot(tracker))
        res = tracker.step(t, z, X_EGO, P_EGO)
    np.testing.assert_array_equal(res.ids, ref.ids)
    np.testing.assert_array_equal(res.x, ref.x)


def test_an_empty_scan_is_a_scan_of_misses(model_c):
    rng = np.random.default_rng(9)
    tracker = _tracker(model_c)
    for k in range(10):
        tracker.step(k * DT, _scan(rng, [[30.0, 0.0]]), X_EGO, P_EGO)
    n = tracker.n_tracks
    res = tracker.step(1.0, np.zeros((0, 2)), X_EGO, P_EGO)
    assert tracker.n_tracks == n and res.detection_track.size == 0
    res = tracker.step(1.1, [], X_EGO, P_EGO)  # an empty list is an empty scan too
    assert res.births == 0


def test_ten_thousand_clutter_points_cost_a_bounded_time(model_c):
    """One scan with 10⁴ clutter points among 20 tracked targets: no crash, the targets keep their
    tracks, births are capped, and association sees only the gated pairs, a small share of the
    T·D that gating looks at (its time is printed, not asserted: speed lives in bench/tracker.py)."""
    rng = np.random.default_rng(10)
    tracker = _tracker(model_c, max_births_per_scan=50)
    targets = np.column_stack([np.linspace(10, 70, 20), np.tile([-6.0, 6.0], 10)])
    for k in range(10):
        res = tracker.step(k * DT, _scan(rng, targets), X_EGO, P_EGO)
    before = set(res.ids.tolist())
    assert len(before) == 20
    z = np.concatenate([_scan(rng, targets), FOV.sample(10_000, rng)])
    tic = time.perf_counter()
    res = tracker.step(1.0, z, X_EGO, P_EGO)
    seconds = time.perf_counter() - tic
    print(f"scan with {z.shape[0]} detections and {tracker.n_tracks} tracks: {seconds * 1e3:.1f} ms, "
          f"{res.gated_pairs} gated pairs")
    assert res.gated_pairs < 0.01 * tracker.n_tracks * z.shape[0]  # measured: 334 of 20 x 10 020
    assert res.births <= 50
    for k in range(11, 16):
        res = tracker.step(k * DT, _scan(rng, targets), X_EGO, P_EGO)
    assert before <= set(res.ids.tolist())  # no target lost its track


# -- the PDA update, outputs, settings ----------------------------------------------------------

def test_jpda_of_one_track_is_the_textbook_pda_update(model_c):
    """One track, three detections in its gate: the merged estimate equals Bar-Shalom & Fortmann's
    PDA update x + K Σ β_j ν_j, β_0 P⁻ + (1 - β_0) P⁺ + K (Σ β ν νᵀ - ν̄ ν̄ᵀ) Kᵀ."""
    m, ekf, sensor = model_c
    tracker = _tracker(model_c, association="jpda")
    tracker.step(0.0, [[30.0, 1.0]], X_EGO, P_EGO)
    tracker.step(DT, [[29.9, 1.0]], X_EGO, P_EGO)
    state = tracker.state
    prior = ekf.predict(state, DT, X_EGO[None], P_EGO)
    pm = ekf.predict_measurement(prior, sensor, X_EGO[None], P_EGO)
    z = pm.z[0] + np.array([[0.3, -0.2], [-0.5, 0.4], [0.1, 0.9]])
    tracker.step(2 * DT, z, X_EGO, P_EGO)
    cfg = tracker.config
    S, H, P = pm.S[0], pm.H[0], prior.P[0]
    K = P @ H.T @ np.linalg.inv(S)
    nu = z - pm.z[0]
    g = np.array([np.exp(-0.5 * v @ np.linalg.solve(S, v)) / np.sqrt(np.linalg.det(2 * np.pi * S)) for v in nu])
    e = cfg.detection_probability * g / cfg.clutter_density
    b0 = 1 - cfg.detection_probability * cfg.gate_probability
    beta = e / (b0 + e.sum())
    beta0 = b0 / (b0 + e.sum())
    nu_bar = beta @ nu
    P_c = (np.eye(m.n) - K @ H) @ P
    spread = (nu * beta[:, None]).T @ nu - np.outer(nu_bar, nu_bar)
    x_expect = prior.x[0] + K @ nu_bar
    P_expect = beta0 * P + (1 - beta0) * P_c + K @ spread @ K.T
    np.testing.assert_allclose(tracker.state.x[0], x_expect, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(tracker.state.P[0], P_expect, rtol=1e-7, atol=1e-9)


def test_tracks_table_and_global_frame(model_c):
    rng = np.random.default_rng(12)
    tracker = _tracker(model_c)
    results = [tracker.step(k * DT, _scan(rng, [[30.0, 2.0], [45.0, -3.0]]), X_EGO, P_EGO) for k in range(12)]
    m = model_c[0]
    cols = tracks_table(results, m.state_names)
    rows = sum(r.ids.size for r in results)
    assert rows > 0 and all(v.shape == (rows,) for v in cols.values())
    assert {"scan", "t", "track_id", "x_rel", "psi_rel", "cov_x_rel_y_rel", "cov_a_a"} <= set(cols)
    last = results[-1]
    np.testing.assert_array_equal(cols[m.state_names[0]][-last.ids.size:], last.x[:, 0])
    # global frame: mean by the rotation, covariance by finite differences of the map
    p, P = np.array([[20.0, 5.0]]), np.array([[[0.3, 0.1], [0.1, 0.2]]])
    pose, P_pose = np.array([[100.0, -50.0, 0.7]]), np.diag([0.04, 0.09, 0.01])
    pg, Pg = global_positions(p, P, pose, P_pose)

    def f(v):
        c, s = np.cos(v[4]), np.sin(v[4])
        return np.array([v[2] + c * v[0] - s * v[1], v[3] + s * v[0] + c * v[1]])

    v0 = np.array([20.0, 5.0, 100.0, -50.0, 0.7])
    J = np.column_stack([(f(v0 + h) - f(v0 - h)) / 2e-6 for h in np.eye(5) * 1e-6])
    C = np.zeros((5, 5))
    C[:2, :2], C[2:, 2:] = P[0], P_pose
    np.testing.assert_allclose(pg[0], f(v0), rtol=1e-12)
    np.testing.assert_allclose(Pg[0], J @ C @ J.T, rtol=1e-6)


def test_score_thresholds_and_settings_are_checked():
    cfg = TrackerConfig(false_confirmation_probability=1e-5, true_deletion_probability=1e-3)
    assert cfg.confirm_score == pytest.approx(np.log((1 - 1e-3) / 1e-5))
    assert cfg.delete_score == pytest.approx(np.log(1e-3 / (1 - 1e-5)))
    with pytest.raises(ConfigError, match="confirm_hits"):
        TrackerConfig(confirm_hits=5, confirm_window=4)
    with pytest.raises(ConfigError, match="association"):
        TrackerConfig(association="mht")
    with pytest.raises(ConfigError, match="gate_probability"):
        TrackerConfig(gate_probability=1.0)
    assert gate_threshold(0.99, 2) == pytest.approx(-2 * np.log(0.01))


def test_the_score_logic_confirms_and_deletes(model_c):
    """Score confirmation: a steadily detected target is confirmed once its log-likelihood ratio
    passes ln((1 - β)/α), and deleted once it has dropped ln((1 - α)/β) below its peak."""
    rng = np.random.default_rng(13)
    tracker = _tracker(model_c, confirmation="score")
    for k in range(30):
        p = np.array([30.0, 0.0]) if k < 20 else np.full(2, np.nan)
        res = tracker.step(k * DT, _scan(rng, [p]), X_EGO, P_EGO)
        if k == 19:
            assert res.ids.size == 1 and tracker.scores[0] >= tracker.config.confirm_score
    assert tracker.n_tracks == 0


def test_the_tracker_refuses_what_is_not_a_filter_sensor_or_initiator(model_c):
    m, ekf, sensor = model_c
    with pytest.raises(InputError, match="filter: expected a filter"):
        Tracker(object(), sensor, Initiator(m, sensor))
    with pytest.raises(InputError, match="sensor: expected"):
        Tracker(ekf, "radar", Initiator(m, sensor))
    with pytest.raises(InputError, match="initiator"):
        Tracker(ekf, sensor, None)
    with pytest.raises(InputError, match="method"):
        Initiator(m, sensor, "three_point")


def test_position_indices_are_two_components_of_the_state(model_c):
    """The compiled management reads P at the position indices without bounds checks: (0, 10**6)
    had crashed the process and (0, 9) read stray memory (review)."""
    m, ekf, sensor = model_c
    for bad in [(0, 10**6), (0, 6), (-1, 1), (1, 1), (0,), (0, 1, 2), (0.0, 1), (True, 1), "xy", 3]:
        with pytest.raises(InputError, match="position_indices"):
            Tracker(ekf, sensor, Initiator(m, sensor), position_indices=bad)
    assert Tracker(ekf, sensor, Initiator(m, sensor), position_indices=(np.int64(1), 0)).position_indices == (1, 0)


def test_a_run_with_a_bad_scan_changes_nothing(model_c):
    """Tracker.run checks its scans one by one as step does: one refused had left the tracker at
    the scans before it (review); it is now as it was before the run, and the error names the scan."""
    rng = np.random.default_rng(5)
    K = 8
    times = DT * np.arange(K)
    scans = [_scan(rng, [[20.0 + 0.2 * k, 1.0]], clutter=1.0) for k in range(2 * K)]
    xe = np.tile(X_EGO, (K, 1))
    tracker = _tracker(model_c)
    tracker.run(times, scans[:K], xe, P_EGO)  # tracks to keep
    before = _snapshot(tracker)
    bad = [s.copy() for s in scans[K:]]
    bad[5][0, 0] = np.nan
    refused = r"^scan 5: detections: 1 non-finite detection.*the tracker is as it was before it$"
    with pytest.raises(InputError, match=refused):
        tracker.run(times + K * DT, bad, xe, P_EGO)
    _same(before, _snapshot(tracker))
    with pytest.raises(InputError, match=r"^scan 0: t: .*time order"):
        tracker.run(times, scans[K:], xe, P_EGO)  # times before the tracker's last scan
    _same(before, _snapshot(tracker))
    fresh = _tracker(model_c)
    fresh.run(times, scans[:K], xe, P_EGO)
    a = tracker.run(times + K * DT, scans[K:], xe, P_EGO)  # goes on as if the bad runs never came
    b = fresh.run(times + K * DT, scans[K:], xe, P_EGO)
    assert a == b


@pytest.mark.parametrize("method", ["paper", "two_point"])
def test_a_radar_detection_at_range_zero_starts_no_track_and_refuses_no_scan(model_c, method):
    """At range 0 a radar's position covariance J R Jᵀ is singular: such a detection (or one at a
    negative range) starts no track, and the scan goes on; it had refused the whole scan with a
    message about R (a fuzzing review)."""
    from egotrack.sensors import radar
    from egotrack.tracking.birth import can_start

    m, ekf, _ = model_c
    sensor = radar(m, 0.5, 0.01, 0.3)
    assert can_start(sensor, np.array([[0.0, 0.0, 0.0], [1e-4, 0.0, 0.0], [-2.0, 0.1, 0.0], [1.0, 0.1, 0.0]])
                     ).tolist() == [False, False, False, True]
    tracker = Tracker(ekf, sensor, Initiator(m, sensor, method))
    for k in range(3):
        scan = np.array([[0.0, 0.0, 0.0], [20.0 + 0.2 * k, 0.05, -1.0], [-3.0, 0.2, 0.0]])
        result = tracker.step(DT * k, scan, X_EGO, P_EGO)
    assert tracker.n_tracks == 1 and result.births_dropped == 0
    assert np.hypot(*tracker.state.x[0, :2]) == pytest.approx(20.4, abs=1.0)


def test_run_takes_one_ego_covariance_for_every_scan_and_names_the_egos_shapes(model_c):
    """run's P_ego may be one (n_ego, n_ego) for every scan, as the tracker's step and the
    filters take one for every track: the same tracks as per scan. A wrong ego shape is named
    by the run's shapes (one per scan), and a step's by the scan's: a (6, 6) for every scan had
    been refused as 'expected shape (6, 6) or (1, 6, 6), got (6,)', a scan's ego as '(N, 6)' and
    'track 0' (walkthrough review)."""
    rng = np.random.default_rng(4)
    K = 6
    times = DT * np.arange(K)
    scans = [_scan(rng, [[20.0 + 0.2 * k, 1.0]]) for k in range(K)]
    xe = np.tile(X_EGO, (K, 1))
    one = _tracker(model_c).run(times, scans, xe, P_EGO)
    each = _tracker(model_c).run(times, scans, xe, np.tile(P_EGO, (K, 1, 1)))
    assert len(one) == K and one[-1].ids.size >= 1
    rows = _tracker(model_c).run(times, scans, xe[:, None], np.tile(P_EGO, (K, 1, 1, 1)))  # (K, 1, ...): as before
    for a, b, c in zip(one, each, rows, strict=True):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.P, b.P)
        np.testing.assert_array_equal(a.x, c.x)
    assert _tracker(model_c).run([], [], [], []) == []
    with pytest.raises(InputError, match=r"x_ego: expected one ego state per scan, shape \(6, 6\), got \(6,\)"):
        _tracker(model_c).run(times, scans, X_EGO, P_EGO)
    with pytest.raises(InputError, match=r"P_ego: expected one ego covariance per scan, shape \(6, 6, 6\), or one "
                                         r"for every scan, \(6, 6\); got \(5, 6, 6\)"):
        _tracker(model_c).run(times, scans, xe, np.tile(P_EGO, (5, 1, 1)))
    tr = _tracker(model_c)
    with pytest.raises(InputError, match=r"x_ego: expected the scan's ego state, shape \(6,\), got \(2, 6\)"):
        tr.step(0.0, scans[0], np.tile(X_EGO, (2, 1)), P_EGO)
    with pytest.raises(InputError, match=r"x_ego: non-finite entry in the scan's ego state"):
        tr.step(0.0, scans[0], np.full(6, np.nan), P_EGO)
    with pytest.raises(InputError, match=r"P_ego: expected the scan's ego covariance, shape \(6, 6\), got \(6,\)"):
        tr.step(0.0, scans[0], X_EGO, np.ones(6))
    assert tr.n_tracks == 0


def test_a_bad_ego_estimate_is_refused_and_the_tracker_goes_on(model_c):
    """A scan whose ego estimate has the wrong width or a P_ego that is not PSD is refused by name
    and changes nothing; a reused ego buffer does not change a later prediction; a gap longer
    than the filter's step limit ends the tracks instead of wedging every later scan."""
    from egotrack.validation import MAX_STEP_S

    det = np.array([[20.0, 1.0]])
    tr = _tracker(model_c)
    with pytest.raises(InputError, match="x_ego"):
        tr.step(0.0, det, X_EGO[:3], P_EGO)
    with pytest.raises(InputError, match="P_ego"):
        tr.step(0.0, det, X_EGO, -np.eye(6))
    assert tr.n_tracks == 0
    for k in range(4):
        tr.step(DT * k, det + np.array([DT * k, 0.0]), X_EGO, P_EGO)  # goes on normally afterwards
    assert tr.n_tracks >= 1
    before = _snapshot(tr)  # with live tracks too (an audit's point: only the empty tracker was tested)
    bad_x, bad_P = X_EGO.copy(), P_EGO.copy()
    bad_x[4], bad_P[5, 5] = np.nan, np.inf
    for x_ego, P_ego, match in ((bad_x, P_EGO, "x_ego: non-finite"), (X_EGO, bad_P, "P_ego: .*non-finite"),
                                (X_EGO, -np.eye(6), "P_ego: .*positive semi-definite")):
        with pytest.raises(InputError, match=match):
            tr.step(4 * DT, det + np.array([4 * DT, 0.0]), x_ego, P_ego)
        _same(before, _snapshot(tr))
    # the same scans with one ego buffer refilled in place: the same tracks
    a, b = _tracker(model_c), _tracker(model_c)
    buf = X_EGO.copy()
    for k in range(4):
        ego_k = X_EGO + np.array([0, 0, 0, 0.01 * k, 0, 0])
        a.step(DT * k, det + np.array([DT * k, 0.0]), ego_k, P_EGO)
        buf[:] = ego_k
        b.step(DT * k, det + np.array([DT * k, 0.0]), buf, P_EGO)
    np.testing.assert_array_equal(a.state.x, b.state.x)
    # a gap past the step limit ends the tracks; the next scans are processed
    res = a.step(3 * DT + MAX_STEP_S + 1.0, det, X_EGO, P_EGO)
    assert res.deaths >= 1
    a.step(4 * DT + MAX_STEP_S + 1.0, det, X_EGO, P_EGO)
