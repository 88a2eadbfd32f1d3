"""Data association on the gated pairs: global nearest neighbour and JPDA.

Both work with the log-likelihood ratio of a pair (track i produced detection j, against: track
i was missed and j is clutter),

    r_ij = log P_D + log g_ij - log λ - log(1 - P_D P_G),

with g_ij = N(ν_ij; 0, S_i) from :mod:`.gating`, P_D the detection probability, P_G the gate
probability and λ the clutter density (per unit measurement volume). Tracks and detections
linked by gated pairs fall into independent clusters (connected components of the bipartite
gate graph); each cluster is solved on its own, and a cluster of one track in closed form.

* :func:`gnn` — global nearest neighbour: the one assignment (each track at most one detection,
  each detection at most one track) that maximises Σ r_ij, i.e. the most likely joint event.
  Per cluster it is SciPy's optimal 2-D assignment (``linear_sum_assignment``) on
  ``[-r | dummy]``: each track has a private "missed" column of cost 0, so a pair is used only
  where it beats a miss.
* :func:`jpda` — joint probabilistic data association (Bar-Shalom, Fortmann & Scheffe 1983): a
  joint event θ assigns each track of a cluster at most one detection and each detection at most
  one track; P(θ) ∝ Π_{(i,j)∈θ} exp(r_ij), and the marginals β_ij = Σ_{θ∋(i,j)} P(θ),
  β_i0 = 1 - Σ_j β_ij weigh the track's update. The events are enumerated exactly while a
  cluster has at most ``max_events`` of them (counted as Π_i (|gate_i| + 1), an upper bound);
  beyond that the cluster uses **cheap JPDA** (Fitzgerald 1990): with G_ij = exp(r_ij),
  β_ij = G_ij / (Σ_k G_ik + Σ_l G_lj - G_ij + 1), which is exact for a single track and keeps
  Σ_j β_ij < 1, but ignores the exclusion between more than two competing tracks.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .._records import ArrayRecord
from .compiled import (
    cluster_assignment,
    cluster_labels,
    cluster_marginals,
    lone_assignment,
    lone_marginals,
    sorted_by_track,
)
from .gating import Gating

#: A cost no real pair reaches (keeps an impossible pair out of the assignment).
_FORBIDDEN = 1e12
#: The compiled GNN enumerates the joint events of a cluster up to this many (Π (|gate_i| + 1));
#: larger clusters go to SciPy's 2-D assignment.
ENUMERATED_ASSIGNMENTS = 512


def pair_log_ratio(gating: Gating, detection_probability: float, gate_probability: float,
                   clutter_density: float) -> np.ndarray:
    """r_ij (G,) of every gated pair (module docstring)."""
    pd = detection_probability
    return math.log(pd) + gating.log_g - math.log(clutter_density) - math.log1p(-pd * gate_probability)


@dataclass(frozen=True, eq=False)
class Clusters(ArrayRecord):
    """``track_label`` (T,): the cluster of each track; ``size`` (C,): tracks per cluster."""

    track_label: np.ndarray
    size: np.ndarray


def clusters(gating: Gating) -> Clusters:
    """Connected components of the bipartite graph of gated pairs (tracks and detections), by
    alternating min-label propagation (as many rounds as the widest cluster is deep)."""
    T = gating.n_tracks
    label = np.arange(T)
    t, d = gating.track, gating.detection
    if t.size == 0 or np.bincount(d).max() == 1:  # no detection in two gates: every track alone
        return Clusters(label, np.ones(T, dtype=np.intp))
    det_label = np.full(gating.n_detections, T)
    while True:
        det_label[d] = T
        np.minimum.at(det_label, d, label[t])
        new = label.copy()
        np.minimum.at(new, t, det_label[d])
        if np.array_equal(new, label):
            break
        label = new
    _, track_label = np.unique(label, return_inverse=True)
    return Clusters(track_label, np.bincount(track_label))


def _groups(gating: Gating, cl: Clusters):
    """(tracks, pair indices) of every cluster with two or more tracks."""
    multi = np.flatnonzero(cl.size >= 2)
    if multi.size == 0:
        return
    pair_cluster = cl.track_label[gating.track]
    keep = np.isin(pair_cluster, multi)
    idx = np.flatnonzero(keep)
    order = idx[np.argsort(pair_cluster[idx], kind="stable")]
    bounds = np.flatnonzero(np.diff(pair_cluster[order])) + 1
    for pairs in np.split(order, bounds):
        if pairs.size:
            yield np.unique(gating.track[pairs]), pairs


def _single(gating: Gating, cl: Clusters) -> np.ndarray:
    """Pair indices whose track is alone in its cluster."""
    return np.flatnonzero(cl.size[cl.track_label[gating.track]] == 1)


def gnn(gating: Gating, r: np.ndarray, *, compiled: bool = False) -> np.ndarray:
    """Global nearest neighbour (module docstring).

    Parameters
    ----------
    gating : Gating
        The gated pairs.
    r : numpy.ndarray, shape (G,)
        Their log-likelihood ratios (:func:`pair_log_ratio`).
    compiled : bool
        Decide in compiled calls: the tracks alone in their cluster (:func:`.compiled.lone_assignment`)
        and the clusters of up to ``ENUMERATED_ASSIGNMENTS`` joint events by enumeration
        (:func:`.compiled.cluster_assignment`); the same assignment, unless two have exactly equal
        totals.

    Returns
    -------
    numpy.ndarray, shape (T,)
        The detection assigned to each track, -1 for none.
    """
    pair = gnn_pairs(gating, r, compiled=compiled)
    assigned = np.full(gating.n_tracks, -1, dtype=np.intp)
    hit = pair >= 0
    assigned[hit] = gating.detection[pair[hit]]
    return assigned


def gnn_pairs(gating: Gating, r: np.ndarray, *, compiled: bool = False) -> np.ndarray:
    """:func:`gnn` as the index (T,) of the pair each track is assigned, -1 for none."""
    if compiled and sorted_by_track(gating.track):
        pair, cluster, n_clusters = lone_assignment(gating.track, gating.detection, r, gating.n_tracks,
                                                    gating.n_detections)
        if n_clusters:
            left = cluster_assignment(gating.track, gating.detection, r, cluster, n_clusters, gating.n_detections,
                                      pair, ENUMERATED_ASSIGNMENTS)
            of_pair = cluster[gating.track]
            for c in np.flatnonzero(left):
                _assign_cluster(gating, r, np.flatnonzero(cluster == c), np.flatnonzero(of_pair == c), pair)
        return pair
    pair = np.full(gating.n_tracks, -1, dtype=np.intp)
    if gating.track.size == 0:
        return pair
    cl = clusters(gating)
    single = _single(gating, cl)
    if single.size:  # one track: its best pair, if it beats a miss (pairs are sorted by track)
        order = single[np.lexsort((-r[single], gating.track[single]))]
        track = gating.track[order]
        first = order[np.concatenate(([True], track[1:] != track[:-1]))]
        good = first[r[first] > 0]
        pair[gating.track[good]] = good
    for tracks, pairs in _groups(gating, cl):
        _assign_cluster(gating, r, tracks, pairs, pair)
    return pair


def _assign_cluster(gating: Gating, r: np.ndarray, tracks: np.ndarray, pairs: np.ndarray, pair: np.ndarray) -> None:
    """The optimal 2-D assignment of one cluster (its sorted *tracks* and their *pairs*) into *pair*."""
    from scipy.optimize import linear_sum_assignment  # (imported here: scipy.optimize takes a quarter second)

    dets = np.unique(gating.detection[pairs])
    k, d = tracks.size, dets.size
    cost = np.full((k, d + k), _FORBIDDEN)
    ti = np.searchsorted(tracks, gating.track[pairs])
    di = np.searchsorted(dets, gating.detection[pairs])
    cost[ti, di] = np.where(r[pairs] > 0, -r[pairs], _FORBIDDEN)
    cost[np.arange(k), d + np.arange(k)] = 0.0
    index = np.full((k, d), -1, dtype=np.intp)
    index[ti, di] = pairs
    rows, cols = linear_sum_assignment(cost)
    real = cols < d
    pair[tracks[rows[real]]] = index[rows[real], cols[real]]


@dataclass(frozen=True, eq=False)
class JPDAResult(ArrayRecord):
    """``beta`` (G,): P(pair's detection is the track's), ``beta_missed`` (T,): P(track undetected),
    ``approximated`` — clusters solved by cheap JPDA, ``largest_cluster`` (tracks);
    ``log_ratio`` (T,): log(1 + Σ_j e^r_ij), the log-likelihood ratio of the scan for each track
    against its miss (the tracker's JPDA score gain adds log(1 - P_D P_G))."""

    beta: np.ndarray
    beta_missed: np.ndarray
    approximated: int
    largest_cluster: int
    log_ratio: np.ndarray


def _exact(ti: np.ndarray, di: np.ndarray, r: np.ndarray, k: int) -> np.ndarray:
    """Marginals β (per pair) of one cluster by enumerating its joint events; ti, di are the
    pairs' track and detection positions within the cluster (0..k-1, 0..d-1)."""
    options = [np.flatnonzero(ti == t) for t in range(k)]  # pair indices per track
    choice = np.array(list(itertools.product(*[range(o.size + 1) for o in options])), dtype=np.intp)  # 0: missed
    det = np.full(choice.shape, -1, dtype=np.intp)
    logw = np.zeros(choice.shape[0])
    for t, o in enumerate(options):
        c = choice[:, t]
        hit = c > 0
        pair = o[np.maximum(c - 1, 0)] if o.size else np.zeros(c.size, dtype=np.intp)
        det[hit, t] = di[pair[hit]]
        logw[hit] += r[pair[hit]]
    s = np.sort(det, axis=1)
    valid = ~np.any((s[:, 1:] == s[:, :-1]) & (s[:, 1:] >= 0), axis=1)
    choice, logw = choice[valid], logw[valid]
    w = np.exp(logw - logw.max())
    w /= w.sum()
    beta = np.zeros(r.size)
    for t, o in enumerate(options):
        if o.size:
            beta[o] = np.bincount(choice[:, t], weights=w, minlength=o.size + 1)[1:]
    return beta


def _cheap(ti: np.ndarray, di: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Fitzgerald's cheap JPDA β of one cluster (module docstring)."""
    G = np.exp(np.minimum(r, 700.0))
    row = np.bincount(ti, weights=G)
    col = np.bincount(di, weights=G)
    return G / (row[ti] + col[di] - G + 1.0)


def jpda(gating: Gating, r: np.ndarray, max_events: int = 5000, *, compiled: bool = False) -> JPDAResult:
    """JPDA association probabilities (module docstring).

    Parameters
    ----------
    gating : Gating
        The gated pairs.
    r : numpy.ndarray, shape (G,)
        Their log-likelihood ratios (:func:`pair_log_ratio`).
    max_events : int
        Clusters with more joint events (upper bound Π (|gate_i| + 1)) use cheap JPDA.
    compiled : bool
        Find the clusters and every marginal in compiled calls (:func:`.compiled.lone_marginals`,
        :func:`.compiled.cluster_marginals`; the same marginals up to rounding).

    Returns
    -------
    JPDAResult
    """
    T = gating.n_tracks
    beta = np.zeros(gating.track.size)
    log_ratio = np.zeros(T)
    approximated, largest = 0, 0
    groups = ()
    if gating.track.size and compiled and sorted_by_track(gating.track):
        cluster, n_clusters = cluster_labels(gating.track, gating.detection, T, gating.n_detections)
        beta, log_ratio = lone_marginals(gating.track, r, cluster, T)
        largest = 1
        if n_clusters:
            shared, approximated = cluster_marginals(gating.track, gating.detection, r, cluster, n_clusters,
                                                     gating.n_detections, max_events)
            beta = beta + shared
            largest = int(np.bincount(cluster[cluster >= 0]).max())
    elif gating.track.size:
        t = gating.track
        peak = np.zeros(T)
        np.maximum.at(peak, t, r)
        log_ratio = peak + np.log(np.bincount(t, weights=np.exp(r - peak[t]), minlength=T) + np.exp(-peak))
        cl = clusters(gating)
        largest = int(cl.size.max())
        single = _single(gating, cl)
        if single.size:  # one track: β_ij = e^r_ij / (1 + Σ_j e^r_ij), stably
            t = gating.track[single]
            peak = np.zeros(T)
            np.maximum.at(peak, t, r[single])
            e = np.exp(r[single] - peak[t])
            total = np.bincount(t, weights=e, minlength=T) + np.exp(-peak)
            beta[single] = e / total[t]
        groups = _groups(gating, cl)
    for tracks, pairs in groups:
        ti = np.searchsorted(tracks, gating.track[pairs])
        _, di = np.unique(gating.detection[pairs], return_inverse=True)
        events = np.prod(np.bincount(ti, minlength=tracks.size) + 1.0)
        if events <= max_events:
            beta[pairs] = _exact(ti, di, r[pairs], tracks.size)
        else:
            beta[pairs] = _cheap(ti, di, r[pairs])
            approximated += 1
    missed = 1.0 - np.bincount(gating.track, weights=beta, minlength=T)
    return JPDAResult(beta, np.clip(missed, 0.0, 1.0), approximated, largest, log_ratio)


__all__ = ["Clusters", "JPDAResult", "clusters", "gnn", "gnn_pairs", "jpda", "pair_log_ratio"]
