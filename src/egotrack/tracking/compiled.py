"""The tracker's per-scan bookkeeping, compiled (numba): one call each for the gate, the tracks
alone in their cluster, the score and hit-count management, and the pairs of two-point births.

With a handful of tracks per scan, the tracker's time goes to the fixed cost of the many small
NumPy calls its vectorised steps make, not to arithmetic. These functions do the same work in one
compiled call each. The vectorised NumPy functions of :mod:`.gating`, :mod:`.association`,
:mod:`.birth` and :mod:`.tracker` stay the reference: they run when the filter's backend is NumPy
(``EGOTRACK_BACKEND=numpy``) and in the cases these do not cover (an innovation covariance
without a Cholesky factor, a GNN cluster of more than ``association.ENUMERATED_ASSIGNMENTS`` joint
events, pairs not sorted by track, many birth candidates);
``tests/test_tracking_compiled.py`` holds the two equal. numba caches the machine code beside this
file (or in its user-wide cache folder) on first use.
"""

from __future__ import annotations

import math

import numpy as np

from .._jit import cached_jit
from .._wrap import wrap

_jit = cached_jit


@_jit
def gate_pairs(z_pred, S, z, threshold, angles):  # pragma: no cover - compiled
    """The χ² gate of :func:`.gating.gate`: every (track, detection) pair with d² <= *threshold*,
    in the order track, then detection.

    Parameters
    ----------
    z_pred : (T, m) float; S : (T, m, m) float, symmetric (its lower triangle is read);
    z : (D, m) float; threshold : float; angles : (m,) bool, the components wrapped to (-π, π]
    in the innovation.

    Returns
    -------
    (track, detection, d2, log_g, ok)
        The pairs (G,) and log N(ν; 0, S); ``ok`` False if some S has no Cholesky factor (the
        caller then uses the NumPy gate, which decides with S⁻¹).
    """
    T, m = z_pred.shape
    D = z.shape[0]
    size = max(16, min(T * D, 4096))
    track = np.empty(size, np.intp)
    det = np.empty(size, np.intp)
    d2s = np.empty(size)
    log_g = np.empty(size)
    L = np.empty((m, m))
    nu = np.empty(m)
    g = 0
    for i in range(T):
        log_det = 0.0
        for c in range(m):  # S_i = L Lᵀ
            s = S[i, c, c]
            for k in range(c):
                s -= L[c, k] * L[c, k]
            if not s > 0.0:
                return track[:0], det[:0], d2s[:0], log_g[:0], False
            L[c, c] = math.sqrt(s)
            log_det += math.log(s)
            for r in range(c + 1, m):
                t = S[i, r, c]
                for k in range(c):
                    t -= L[r, k] * L[c, k]
                L[r, c] = t / L[c, c]
        log_norm = -0.5 * (log_det + m * math.log(2.0 * math.pi))
        for j in range(D):
            d2 = 0.0
            for c in range(m):  # d² = |L⁻¹ ν|²
                v = z[j, c] - z_pred[i, c]
                if angles[c]:
                    v = wrap(v)
                for k in range(c):
                    v -= L[c, k] * nu[k]
                nu[c] = v / L[c, c]
                d2 += nu[c] * nu[c]
            if d2 <= threshold:
                if g == size:
                    size *= 2
                    track = _grow(track, size)
                    det = _grow(det, size)
                    d2s = _grow(d2s, size)
                    log_g = _grow(log_g, size)
                track[g], det[g], d2s[g], log_g[g] = i, j, d2, log_norm - 0.5 * d2
                g += 1
    return track[:g], det[:g], d2s[:g], log_g[:g], True


@_jit
def _grow(a, size):  # pragma: no cover - compiled
    out = np.empty(size, a.dtype)
    out[:a.size] = a
    return out


@_jit
def _root(parent, i):  # pragma: no cover - compiled
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@_jit
def cluster_labels(track, det, n_tracks, n_detections):  # pragma: no cover - compiled
    """(cluster (T,), n_clusters): 0..n_clusters-1 for the tracks of a cluster of two or more
    (tracks linked by a detection in both gates, :func:`.association.clusters`), -1 for a lone
    track; by union-find over the pairs."""
    parent = np.arange(n_tracks)
    first = np.full(n_detections, -1, np.intp)
    for p in range(det.size):
        j = det[p]
        if first[j] < 0:
            first[j] = track[p]
        else:
            a, b = _root(parent, track[p]), _root(parent, first[j])
            if a != b:
                parent[max(a, b)] = min(a, b)
    size = np.zeros(n_tracks, np.intp)
    for i in range(n_tracks):
        size[_root(parent, i)] += 1
    cluster = np.full(n_tracks, -1, np.intp)
    label = np.full(n_tracks, -1, np.intp)
    n_clusters = 0
    for i in range(n_tracks):
        root = _root(parent, i)
        if size[root] >= 2:
            if label[root] < 0:
                label[root] = n_clusters
                n_clusters += 1
            cluster[i] = label[root]
    return cluster, n_clusters


@_jit
def lone_assignment(track, det, r, n_tracks, n_detections):  # pragma: no cover - compiled
    """GNN for the tracks alone in their cluster (:func:`.association.gnn`): each one's best
    pair, if it beats a miss (r > 0; the first of equals); and the clusters of two or more tracks,
    for the caller to solve by 2-D assignment.

    Returns
    -------
    (pair, cluster, n_clusters)
        ``pair`` (T,): the chosen pair of each lone track, -1 for none (and for every track of a
        larger cluster); ``cluster``, ``n_clusters``: as :func:`cluster_labels`.
    """
    cluster, n_clusters = cluster_labels(track, det, n_tracks, n_detections)
    pair = np.full(n_tracks, -1, np.intp)
    for p in range(track.size):
        i = track[p]
        if cluster[i] < 0 and r[p] > 0.0 and (pair[i] < 0 or r[p] > r[pair[i]]):
            pair[i] = p
    return pair, cluster, n_clusters


@_jit
def lone_marginals(track, r, cluster, n_tracks):  # pragma: no cover - compiled
    """JPDA for the tracks alone in their cluster (:func:`.association.jpda`):
    β_ij = e^r_ij / (1 + Σ_j e^r_ij), computed about m_i = max(0, max_j r_ij) as the reference does;
    0 for the pairs of larger clusters.

    Returns
    -------
    (beta, log_ratio)
        ``beta`` (G,); ``log_ratio`` (T,): log(1 + Σ_j e^r_ij) over every pair of each track
        (``JPDAResult.log_ratio``).
    """
    peak = np.zeros(n_tracks)
    for p in range(track.size):
        peak[track[p]] = max(peak[track[p]], r[p])
    total = np.zeros(n_tracks)
    for p in range(track.size):
        total[track[p]] += math.exp(r[p] - peak[track[p]])
    log_ratio = np.empty(n_tracks)
    for i in range(n_tracks):
        total[i] += math.exp(-peak[i])
        log_ratio[i] = peak[i] + math.log(total[i])
    beta = np.zeros(track.size)
    for p in range(track.size):
        i = track[p]
        if cluster[i] < 0:
            beta[p] = math.exp(r[p] - peak[i]) / total[i]
    return beta, log_ratio


@_jit
def _runs(track, n_tracks):  # pragma: no cover - compiled
    """(first, count) (T,): where each track's run of pairs starts in the sorted *track*, and its length."""
    first = np.full(n_tracks, track.size, np.intp)
    count = np.zeros(n_tracks, np.intp)
    for p in range(track.size):
        first[track[p]] = min(first[track[p]], p)
        count[track[p]] += 1
    return first, count


@_jit
def _events(members, count):  # pragma: no cover - compiled
    """Π (|gate_i| + 1) over a cluster's tracks: its joint events, counted with the invalid ones."""
    events = 1.0
    for t in members:
        events *= count[t] + 1.0
    return events


@_jit
def _event_log_weight(e, members, first, count, det, r, stamp, usable):  # pragma: no cover - compiled
    """Σ r of joint event *e* of a cluster (mixed radix over its tracks: digit 0 a miss, q the
    track's q-th pair), or -inf if it uses a detection twice or a pair not *usable*; *stamp*
    (D,) all -1 on entry and on return."""
    s = 0.0
    valid = True
    rem = e
    for t in members:
        q = rem % (count[t] + 1)
        rem //= count[t] + 1
        if q:
            p = first[t] + q - 1
            if stamp[det[p]] == e or not usable[p]:
                valid = False
            stamp[det[p]] = e
            s += r[p]
    rem = e
    for t in members:  # unmark
        q = rem % (count[t] + 1)
        rem //= count[t] + 1
        if q:
            stamp[det[first[t] + q - 1]] = -1
    return s if valid else -np.inf


@_jit
def cluster_marginals(track, det, r, cluster, n_clusters, n_detections, max_events):  # pragma: no cover
    """JPDA's marginals β of the pairs of every cluster of two or more tracks (the loop of
    :func:`.association.jpda` over ``_exact`` and ``_cheap``): by enumerating the cluster's joint
    events while there are at most *max_events* of them (counted as Π (|gate_i| + 1)), else cheap
    JPDA. *track* sorted (the gate's order), so each track's pairs are one run.

    Returns
    -------
    (beta, approximated)
        ``beta`` (G,), 0 outside the clusters; the number of clusters solved by cheap JPDA.
    """
    T = cluster.size
    first, count = _runs(track, T)
    beta = np.zeros(track.size)
    approximated = 0
    stamp = np.full(n_detections, -1, np.int64)
    usable = np.ones(track.size, np.bool_)
    for c in range(n_clusters):
        members = np.flatnonzero(cluster == c)
        events = _events(members, count)
        if events > max_events:  # cheap JPDA (Fitzgerald 1990)
            approximated += 1
            row = np.zeros(T)
            col = np.zeros(n_detections)
            for t in members:
                for p in range(first[t], first[t] + count[t]):
                    g = math.exp(min(r[p], 700.0))
                    row[t] += g
                    col[det[p]] += g
            for t in members:
                for p in range(first[t], first[t] + count[t]):
                    g = math.exp(min(r[p], 700.0))
                    beta[p] = g / (row[t] + col[det[p]] - g + 1.0)
            continue
        n_events = int(events)
        logw = np.empty(n_events)
        for e in range(n_events):
            logw[e] = _event_log_weight(e, members, first, count, det, r, stamp, usable)
        top = logw.max()
        total = 0.0
        for e in range(n_events):
            if logw[e] > -np.inf:
                total += math.exp(logw[e] - top)
        for e in range(n_events):
            if logw[e] == -np.inf:
                continue
            w = math.exp(logw[e] - top) / total
            rem = e
            for t in members:
                q = rem % (count[t] + 1)
                rem //= count[t] + 1
                if q:
                    beta[first[t] + q - 1] += w
    return beta, approximated


@_jit
def cluster_assignment(track, det, r, cluster, n_clusters, n_detections, pair, max_events):  # pragma: no cover
    """GNN for the clusters of two or more tracks: the joint event of largest Σ r over pairs with
    r > 0 (the 2-D assignment of :func:`.association.gnn`; the first in enumeration order of
    exactly equal totals), written into *pair*, for every cluster of at most *max_events* events.

    Returns
    -------
    numpy.ndarray of bool, (n_clusters,)
        The clusters left undecided (more events: the caller solves them by 2-D assignment).
    """
    first, count = _runs(track, cluster.size)
    stamp = np.full(n_detections, -1, np.int64)
    usable = r > 0.0
    left = np.zeros(n_clusters, np.bool_)
    for c in range(n_clusters):
        members = np.flatnonzero(cluster == c)
        events = _events(members, count)
        if events > max_events:
            left[c] = True
            continue
        best, best_e = -np.inf, 0
        for e in range(int(events)):
            s = _event_log_weight(e, members, first, count, det, r, stamp, usable)
            if s > best:
                best, best_e = s, e
        rem = best_e
        for t in members:
            q = rem % (count[t] + 1)
            rem //= count[t] + 1
            pair[t] = first[t] + q - 1 if q else -1
    return left


@_jit
def pda_merge(x, P, beta_missed, x_post, P_post, owner, beta, angles):  # pragma: no cover - compiled
    """JPDA's combined update of Gaussian tracks (``Tracker._jpda_update``): per track i the
    mixture of its prediction (x[i], P[i]) with weight β_i0 and of its updates (x_post[k], P_post[k])
    of ``owner[k] == i`` with weights β_k (normalised per track), moment-matched about the
    prediction as :func:`egotrack.filters.mixture.moment_match` does (angle differences wrapped,
    the mean wrapped; the covariance made symmetric)."""
    n_tracks, n = x.shape
    total = beta_missed.copy()
    for k in range(owner.size):
        total[owner[k]] += beta[k]
    shift = np.zeros((n_tracks, n))
    d = np.empty((owner.size, n))
    for k in range(owner.size):
        i = owner[k]
        for a in range(n):
            v = x_post[k, a] - x[i, a]
            if angles[a]:
                v = wrap(v)
            d[k, a] = v
            shift[i, a] += beta[k] / total[i] * v
    mean = np.empty((n_tracks, n))
    cov = np.empty((n_tracks, n, n))
    for i in range(n_tracks):
        w0 = beta_missed[i] / total[i]
        for a in range(n):
            v = x[i, a] + shift[i, a]
            mean[i, a] = wrap(v) if angles[a] else v
            for b in range(n):
                cov[i, a, b] = w0 * (P[i, a, b] + shift[i, a] * shift[i, b])  # the prediction: e = -shift
    for k in range(owner.size):
        i = owner[k]
        w = beta[k] / total[i]
        for a in range(n):
            ea = d[k, a] - shift[i, a]
            for b in range(n):
                cov[i, a, b] += w * (P_post[k, a, b] + ea * (d[k, b] - shift[i, b]))
    for i in range(n_tracks):
        for a in range(n):
            for b in range(a):
                cov[i, a, b] = cov[i, b, a] = 0.5 * (cov[i, a, b] + cov[i, b, a])
    return mean, cov


@_jit
def assignment_outcome(pair, det, r, d2, z, ids, log_miss):  # pragma: no cover - compiled
    """What the GNN assignment *pair* (T,) gives the tracker, as the
    NumPy lines of ``Tracker._associate`` compute it.

    Returns
    -------
    (z_in, hit, gain, nis, used, detection_track)
        Per track: its detection (T, m) (zeros for none), whether it has one, its score gain
        (``r + log_miss``, or ``log_miss`` for a miss) and NIS (d², NaN for a miss); per detection:
        whether a track took it, and that track's id (-1 for none).
    """
    T = pair.size
    D, m = z.shape
    z_in = np.zeros((T, m))
    hit = np.zeros(T, np.bool_)
    gain = np.full(T, log_miss)
    nis = np.full(T, np.nan)
    used = np.zeros(D, np.bool_)
    detection_track = np.full(D, -1, np.int64)
    for i in range(T):
        p = pair[i]
        if p >= 0:
            j = det[p]
            hit[i] = used[j] = True
            z_in[i] = z[j]
            gain[i] = r[p] + log_miss
            nis[i] = d2[p]
            detection_track[j] = ids[i]
    return z_in, hit, gain, nis, used, detection_track


@_jit
def jpda_outcome(beta, beta_missed, log_ratio, track, det, d2, ids, log_miss, n_detections):  # pragma: no cover
    """What a JPDA association gives the tracker, as the NumPy lines of ``Tracker._associate``
    compute it.

    Returns
    -------
    (gain, hit, used, detection_track, nis)
        Per track: its score gain (``log_miss`` + the scan's log-likelihood ratio), whether it
        was more likely detected than not, and the NIS of its most probable detection (β ≥ 0.5;
        NaN for none); per detection: whether it lies in a gate, and the id of the track it most
        probably belongs to (β ≥ 0.5; -1 for none).
    """
    gain = log_miss + log_ratio
    hit = beta_missed <= 0.5
    used = np.zeros(n_detections, np.bool_)
    detection_track = np.full(n_detections, -1, np.int64)
    nis = np.full(beta_missed.size, np.nan)
    for p in range(track.size):
        used[det[p]] = True
        if beta[p] >= 0.5:
            detection_track[det[p]] = ids[track[p]]
            nis[track[p]] = d2[p]
    return gain, hit, used, detection_track, nis


@_jit
def outside(x, i, j, min_range, max_range, half_angle, sector):  # pragma: no cover - compiled
    """(N,) bool: the positions (x[:, i], x[:, j]) outside the sensor's coverage, as
    ``not FieldOfView.contains``: a range in [min_range, max_range] and, for a *sector*, a
    bearing within ±*half_angle*; a non-finite position is outside."""
    n = x.shape[0]
    out = np.empty(n, np.bool_)
    for k in range(n):
        r = math.hypot(x[k, i], x[k, j])
        inside = math.isfinite(r) and min_range <= r <= max_range
        if sector:
            inside = inside and abs(math.atan2(x[k, j], x[k, i])) <= half_angle
        out[k] = not inside
    return out


@_jit
def _window(scans):  # pragma: no cover - compiled
    """The hit bits of the last *scans* scans (1..64)."""
    if scans >= 64:
        return np.uint64(0xFFFFFFFFFFFFFFFF)
    return (np.uint64(1) << np.uint64(scans)) - np.uint64(1)


@_jit
def _popcount(bits):  # pragma: no cover - compiled
    n = 0
    while bits:
        bits &= bits - np.uint64(1)
        n += 1
    return n


@_jit
def manage(rows, hit, gain, nis, P, i, j, max_variance, by_score, confirm_score, delete_score, confirm_hits,
           confirm_window, delete_by_score, score_drop, delete_misses, delete_window):  # pragma: no cover
    """One scan of :meth:`.tracker.Tracker._manage` on every track's record (``tracker._RECORD``,
    changed in place): the hit bits, age, score and its peak, the status and this scan's NIS; and
    which tracks die (the position's largest variance above *max_variance*, a tentative track that
    cannot be confirmed, a confirmed one after its misses or its score's drop)."""
    dead = np.zeros(rows.size, np.bool_)
    confirm_mask = _window(confirm_window)
    delete_mask = _window(delete_window)
    for k in range(rows.size):
        row = rows[k]
        row.hits = (row.hits << np.uint64(1)) | np.uint64(1 if hit[k] else 0)
        row.age += 1
        row.score += gain[k]
        if row.score > row.peak or math.isnan(row.score):  # np.maximum: a NaN wins
            row.peak = row.score
        row.nis = nis[k]
        confirm = row.score >= confirm_score if by_score else _popcount(row.hits & confirm_mask) >= confirm_hits
        if row.status == 0 and confirm:
            row.status = 1
            row.peak = row.score
        if row.status == 0:
            if by_score:
                dead[k] = row.score <= delete_score
            else:
                misses = min(row.age, confirm_window) - _popcount(row.hits & confirm_mask)
                dead[k] = misses > confirm_window - confirm_hits
        elif delete_by_score:
            dead[k] = row.peak - row.score >= score_drop
        else:
            dead[k] = min(row.age, delete_window) - _popcount(row.hits & delete_mask) >= delete_misses
        a, b, c = P[k, i, i], P[k, j, j], P[k, i, j]
        largest = 0.5 * (a + b) + math.sqrt(0.25 * (a - b) ** 2 + c * c)
        dead[k] |= largest > max_variance
    return dead


@_jit
def nearest_pairs(previous, current, radius):  # pragma: no cover - compiled
    """:func:`.birth.pair_detections` by direct distances: pairs of positions at most *radius*
    apart, nearest first (ties in the order current, then previous), each position used once.

    Returns
    -------
    (i_previous, i_current)
    """
    n_prev, n_cur = previous.shape[0], current.shape[0]
    cur = np.empty(n_prev * n_cur, np.intp)
    prev = np.empty(n_prev * n_cur, np.intp)
    dist = np.empty(n_prev * n_cur)
    g = 0
    for c in range(n_cur):
        for p in range(n_prev):
            d = math.hypot(current[c, 0] - previous[p, 0], current[c, 1] - previous[p, 1])
            if d <= radius:
                cur[g], prev[g], dist[g] = c, p, d
                g += 1
    return greedy_pairs(prev[:g], cur[:g], dist[:g], n_prev, n_cur)


@_jit
def greedy_pairs(prev, cur, dist, n_prev, n_cur):  # pragma: no cover - compiled
    """The candidate pairs (rows *prev* of the previous positions, *cur* of the current ones, at
    distances *dist*, in the order current, then previous) taken nearest first, ties in that
    order, each position used once: :func:`.birth.pair_detections`'s choice.

    Returns
    -------
    (i_previous, i_current)
    """
    order = np.argsort(dist, kind="mergesort")
    used_prev = np.zeros(n_prev, np.bool_)
    used_cur = np.zeros(n_cur, np.bool_)
    out_p = np.empty(min(n_prev, n_cur), np.intp)
    out_c = np.empty(min(n_prev, n_cur), np.intp)
    k = 0
    for q in order:
        p, c = prev[q], cur[q]
        if used_prev[p] or used_cur[c]:
            continue
        used_prev[p] = used_cur[c] = True
        out_p[k], out_c[k] = p, c
        k += 1
        if k == out_p.size:  # every position of the smaller side is paired
            break
    return out_p[:k], out_c[:k]


@_jit
def birth_pairs(positions, used, previous, radius, room):  # pragma: no cover - compiled
    """The pairs of one scan's two-point births (``Tracker._births``): the scan's unused
    detections (``positions`` (D, 2) where not ``used``) paired with the previous scan's
    leftovers *previous* (P, 2) as :func:`nearest_pairs` pairs them, the first *room* of them.

    Returns
    -------
    (i_previous, i_detection, pending, found)
        The pairs (rows of *previous*, rows of the scan), the positions of the unused detections
        left unpaired (the next scan's *previous*), and the number of pairs before the cut.
    """
    free = np.flatnonzero(~used)
    current = np.empty((free.size, 2))
    for k in range(free.size):
        current[k, 0], current[k, 1] = positions[free[k], 0], positions[free[k], 1]
    i_prev, i_cur = nearest_pairs(previous, current, radius)
    take = min(i_prev.size, room)
    paired = np.zeros(free.size, np.bool_)
    paired[i_cur[:take]] = True
    pending = current[~paired]
    return i_prev[:take], free[i_cur[:take]], pending, i_prev.size


@_jit
def sorted_by_track(track):  # pragma: no cover - compiled
    """Whether the pairs' tracks never decrease (the gate's order, which the cluster solvers need)."""
    for p in range(1, track.size):  # noqa: SIM110 - a loop numba compiles (not all() over a generator)
        if track[p] < track[p - 1]:
            return False
    return True


__all__ = ["assignment_outcome", "birth_pairs", "cluster_assignment", "cluster_labels", "cluster_marginals",
           "gate_pairs", "greedy_pairs", "jpda_outcome", "lone_assignment", "lone_marginals", "manage", "nearest_pairs",
           "outside", "pda_merge", "sorted_by_track"]
