"""The multi-target tracker: scans of unlabelled detections from a moving ego → tracks.

One :class:`Tracker` holds all its tracks in **one** filter state (N tracks), whatever the
filter (:mod:`.protocol`). Per scan at time t with detections z_1..z_D and the ego estimate
(x_ego, P_ego):

1. **predict** every track over Δt = t - t_prev in one call, with the previous scan's ego
   estimate (the start of the step, as :func:`egotrack.filters.run_filter` does);
   with ``delete_outside_coverage``, tracks predicted outside the sensor's field of view die;
2. **gate** (:mod:`.gating`): d²_ij of every detection against every track's predicted
   measurement and innovation covariance, χ² gate;
3. **associate** (:mod:`.association`): GNN (optimal 2-D assignment) or JPDA (joint events per
   cluster);
4. **update**: GNN — one masked update of all tracks; JPDA — one batched update of every gated
   (track, detection) pair, merged with the prediction by the association probabilities
   (``filter.merge``, or for Gaussian states moment matching, :func:`egotrack.filters.mixture.moment_match`:
   for an EKF exactly the PDA update of Bar-Shalom & Fortmann 1988);
5. **manage** (:class:`~.config.TrackerConfig`): the log-likelihood-ratio score (Blackman &
   Popoli 1999, §6.2) gains ``ln(P_D g_ij / λ)`` for a detection (GNN),
   ``ln(1 - P_D P_G + Σ_j P_D g_ij / λ)`` for a JPDA scan, ``ln(1 - P_D P_G)`` for a miss,
   starting from ``ln(β_NT / λ)`` (two-point births of a Cartesian sensor add their second
   detection's ``ln(P_D / (λ π (v_max Δt)²))``: uniform over the pairing disc for a target);
   tentative → confirmed by the score thresholds or M-of-N counts, confirmed → deleted after
   M misses in N scans or a score drop; a track also dies when its position standard deviation
   (largest axis) passes ``max_position_std_m``;
6. **births** (:mod:`.birth`) from the detections no track used (GNN: unassigned; JPDA: in no
   gate): two-point (paired with the previous scan's unused detections) or the paper's one-point
   start.

A scan is checked before anything changes: a time not after the previous scan's, a malformed
or non-finite detection, raises :class:`~egotrack.errors.InputError` and leaves every track as
it was; an empty scan is a scan in which every track is missed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .. import validation as check
from .._records import ArrayRecord
from ..codegen.generate import default_backend
from ..errors import InputError
from ..filters import Gaussian
from ..filters.core import frozen
from ..filters.mixture import moment_match
from ..geometry import angle_mask
from ..simulation.detections import FieldOfView
from ..validation import MAX_STEP_S
from .association import gnn_pairs, jpda, pair_log_ratio
from .birth import BRUTE_FORCE_PAIRS, Initiator, can_start, detection_positions, pair_detections
from .compiled import assignment_outcome, birth_pairs, jpda_outcome, manage, outside, pda_merge
from .config import TrackerConfig
from .gating import gate, gate_threshold
from .protocol import TrackFilter, is_sensor, takes_ego

TENTATIVE, CONFIRMED = 0, 1
_ALL_BITS = np.uint64(0xFFFFFFFFFFFFFFFF)


def _window(n: int) -> np.uint64:
    return np.uint64((1 << n) - 1)


def _popcount(bits: np.ndarray) -> np.ndarray:
    return np.bitwise_count(bits).astype(np.int64)


@dataclass(frozen=True, eq=False)
class ScanResult(ArrayRecord):
    """What one scan produced.

    ``t``; the confirmed tracks after the scan: ``ids`` (C,), ``x`` (C, n), ``P`` (C, n, n);
    ``detection_track`` (D,): the track id each detection was assigned to (JPDA: its most
    probable track when that probability is >= 0.5), -1 for none; counts ``n_tracks`` (all,
    tentative included), ``births``, ``deaths``, ``births_dropped`` (over the caps); ``seconds``
    spent in :meth:`Tracker.step`; ``approximated_clusters`` (JPDA clusters beyond the event cap),
    ``gated_pairs``, and ``nis`` (C,): each confirmed track's d² to the detection it was assigned
    (JPDA: its most probable one), NaN where none."""

    t: float
    ids: np.ndarray
    x: np.ndarray
    P: np.ndarray
    detection_track: np.ndarray
    n_tracks: int
    births: int
    deaths: int
    births_dropped: int
    seconds: float = field(compare=False)  # (a wall time: two equal results may differ in it)
    approximated_clusters: int = 0
    gated_pairs: int = 0
    nis: np.ndarray | None = None


#: No detections waiting for a partner (two-point births).
_NO_PENDING = np.zeros((0, 2))


#: One track's bookkeeping: its id, TENTATIVE/CONFIRMED, log-likelihood-ratio score and its
#: peak, hit bits (the last scan in the lowest bit), age (scans), this scan's NIS (NaN without a
#: detection).
_RECORD = np.dtype([("ids", np.int64), ("status", np.int8), ("score", float), ("peak", float), ("hits", np.uint64),
                    ("age", np.int64), ("nis", float)])


class _Book:
    """The tracks' bookkeeping, aligned with the filter state's batch: one record per track
    (so that deaths and births are one ``take`` or ``concatenate``, whatever the fields)."""

    __slots__ = ("rows",)

    def __init__(self, rows: np.ndarray | None = None):
        self.rows = np.zeros(0, dtype=_RECORD) if rows is None else rows

    @classmethod
    def of(cls, **fields) -> _Book:
        """A book from its fields' arrays (all of one length)."""
        rows = np.empty(len(fields["ids"]), dtype=_RECORD)
        for name, value in fields.items():
            rows[name] = value
        return cls(rows)

    def __getattr__(self, name: str) -> np.ndarray:  # the fields, as views
        if name in _RECORD.names:
            return self.rows[name]
        raise AttributeError(name)

    def take(self, keep) -> _Book:
        return _Book(self.rows[keep])

    def append(self, other: _Book) -> _Book:
        return _Book(np.concatenate([self.rows, other.rows]))


def _position_indices(indices, n: int) -> tuple[int, int]:
    """*indices* checked: two distinct state components in [0, n) (the compiled management reads
    the covariance at them without bounds checks)."""
    try:
        pair = tuple(indices)
    except TypeError:
        pair = None
    if pair is None or len(pair) != 2 or not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool)
                                                 for i in pair):
        raise InputError(f"position_indices: expected two integers (the state's x and y components), got {indices!r}")
    i, j = (int(v) for v in pair)
    if not (0 <= i < n and 0 <= j < n) or i == j:
        raise InputError(f"position_indices: expected two distinct components of the filter's {n}-component state, "
                         f"0 to {n - 1}, got ({i}, {j})")
    return i, j


class _Ego:
    """One scan's ego estimate, checked once by the tracker, in the form the filter takes for
    *n* tracks: a checked :class:`~egotrack.filters.Gaussian` of one row per track (read-only
    broadcast views, which the filter does not check again), built once per track count; without
    P_ego the mean alone."""

    def __init__(self, x: np.ndarray | None, P: np.ndarray | None):
        self.x, self.P = x, P
        self._tiles: dict[int, tuple] = {}

    def arguments(self, n: int) -> tuple:
        """(x_ego, P_ego) for the filter's calls on *n* tracks."""
        tiles = self._tiles.get(n)
        if tiles is None:
            if self.x is None:
                tiles = (None, self.P)
            elif self.P is None:
                tiles = (np.broadcast_to(self.x, (n, self.x.size)), None)
            else:  # broadcast views: the filters' kernels read the one row in place for every track
                tiles = (frozen(np.broadcast_to(self.x, (n, self.x.size)), np.broadcast_to(self.P, (n, *self.P.shape))),
                         None)
            self._tiles[n] = tiles
        return tiles

    def rows(self, n: int) -> np.ndarray | None:
        """The mean, one row per track (for the initiator)."""
        return None if self.x is None else np.repeat(self.x[None], n, axis=0)


def _merged(mean: np.ndarray, cov: np.ndarray, state_space: str | None = None) -> Gaussian:
    """JPDA's moment-matched tracks: marked checked where finite (a mixture of the filter's own
    estimates with non-negative weights is positive semi-definite by construction), so that the
    next prediction takes them as the filter's own; anything not finite is left for that
    prediction's checks to refuse."""
    if np.isfinite(mean).all() and np.isfinite(cov).all():
        return frozen(mean, cov, state_space)
    return Gaussian(mean, cov, state_space=state_space)


class Tracker:
    """Multi-target tracker over any filter with the :class:`~.protocol.TrackFilter` interface.

    Parameters
    ----------
    filter : TrackFilter
        The filter all tracks run (e.g. ``egotrack.filters.relative_ekf(model, V)``).
    sensor : Sensor
        The sensor whose detections arrive (built for the filter's model).
    initiator : Initiator
        How births start (two-point or the paper's).
    config : TrackerConfig, optional
        Gating, association and management (default ``TrackerConfig()``).
    coverage : FieldOfView, optional
        The sensor's field of view (tracks leaving it are deleted with
        ``config.delete_outside_coverage``).
    position_indices : tuple of int
        The state components that are the relative position (x, y).

    Raises
    ------
    InputError
        If the filter lacks the interface, the sensor, initiator or config is of another kind, or
        the position indices are not two distinct components of the filter's state.

    Examples
    --------
    >>> tracker = Tracker(ekf, sensor, Initiator(model, sensor))          # doctest: +SKIP
    >>> for t, z, xe, pe in scans:                                         # doctest: +SKIP
    ...     result = tracker.step(t, z, xe, pe)
    """

    def __init__(self, filter, sensor, initiator: Initiator, config: TrackerConfig | None = None, *,
                 coverage: FieldOfView | None = None, position_indices: tuple[int, int] = (0, 1)):
        if not isinstance(filter, TrackFilter):
            raise InputError(f"filter: expected a filter with n, predict, predict_measurement and update (the "
                             f"interface of egotrack.filters.ExtendedKalmanFilter), got {type(filter).__name__}")
        if not is_sensor(sensor):
            raise InputError(f"sensor: expected an egotrack Sensor (dim, component_names, angle_components, R), "
                             f"got {type(sensor).__name__}")
        if not isinstance(initiator, Initiator):
            raise InputError(f"initiator: expected an egotrack.tracking.Initiator, got {type(initiator).__name__}")
        if config is not None and not isinstance(config, TrackerConfig):
            raise InputError(f"config: expected a TrackerConfig, got {type(config).__name__}")
        space = getattr(filter, "state_space", None)  # (every scan after the first births had refused them)
        for what, other in (("sensor", getattr(sensor, "state_space", None)),
                            ("initiator", initiator.model.state_space)):
            if space is not None and other is not None and other != space:
                raise InputError(f"{what}: built for another model than the filter's (state space {other}, the "
                                 f"filter's {space})")
        self.filter, self.sensor, self.initiator = filter, sensor, initiator
        self._config = config or TrackerConfig()
        self.coverage = coverage
        self.position_indices = _position_indices(position_indices, filter.n)
        self.gate = gate_threshold(self.config.gate_probability, sensor.dim)
        #: The per-scan bookkeeping runs compiled (:mod:`.compiled`) with a numba-backend filter.
        self._compiled = (getattr(filter, "backend", None) or default_backend()) == "numba"
        cfg = self.config
        self._rules = (cfg.max_position_std_m**2, cfg.confirmation == "score", cfg.confirm_score, cfg.delete_score,
                       cfg.confirm_hits, cfg.confirm_window, cfg.deletion == "score", cfg.score_drop,
                       cfg.delete_misses, cfg.delete_window)  # the management's settings, as compiled manage takes them
        self._state = None
        self._book = _Book()
        self._t: float | None = None
        self._ego: _Ego | None = None
        self._n_ego = max(int(getattr(filter, "n_ego", 0)), int(getattr(sensor, "n_aux", 0)))
        #: Whether the filter's JPDA ``merge`` takes the scan's ego estimate (an IMM whose modes'
        #: conversions depend on it: ``x_ego``, ``P_ego`` keywords); the protocol's three arguments
        #: otherwise.
        merge = getattr(filter, "merge", None)
        self._merge_takes_ego = merge is not None and takes_ego(merge)
        #: The positions of the previous scan's detections that no track used and no birth took
        #: (two-point births pair them with this scan's).
        self._pending = _NO_PENDING
        self._next_id = 0

    # -- what it holds ---------------------------------------------------------------------------

    def _held(self) -> tuple:
        """What the scans change (each scan replaces these objects, never changes them in place)."""
        return self._state, self._book, self._t, self._ego, self._pending, self._next_id

    def _restore(self, held: tuple) -> None:
        self._state, self._book, self._t, self._ego, self._pending, self._next_id = held

    @property
    def config(self) -> TrackerConfig:
        """The settings (fixed at construction: the gate and the compiled management are built
        from them; make a new tracker for others)."""
        return self._config

    @property
    def n_tracks(self) -> int:
        return int(self._book.ids.size)

    @property
    def state(self):
        """The filter state of every track (None before the first birth)."""
        return self._state

    @property
    def track_ids(self) -> np.ndarray:
        return self._book.ids.copy()

    @property
    def status(self) -> np.ndarray:
        """(N,) TENTATIVE (0) or CONFIRMED (1)."""
        return self._book.status.copy()

    @property
    def scores(self) -> np.ndarray:
        return self._book.score.copy()

    # -- one scan --------------------------------------------------------------------------------

    def _check_scan(self, t, detections, x_ego, P_ego):
        """(t, detections, ego) checked; the arrays are copies (the caller may reuse its buffers)."""
        if isinstance(t, bool) or not isinstance(t, int | float | np.integer | np.floating) or not math.isfinite(t):
            raise InputError(f"t: expected a finite time in seconds, got {t!r}")
        t = float(t)
        if self._t is not None and not t > self._t:
            raise InputError(f"t: scans must come in time order; got t = {t!r} after the scan at {self._t!r}")
        z = check.numbers("detections", detections)
        if z.size == 0:
            z = z.reshape(0, self.sensor.dim)
        if z.ndim != 2 or z.shape[1] != self.sensor.dim:
            raise InputError(f"detections: expected shape (D, {self.sensor.dim}) "
                             f"({', '.join(self.sensor.component_names)}), got {z.shape}")
        if not np.isfinite(z).all():
            bad = ~np.isfinite(z).all(axis=1)
            raise InputError(f"detections: {int(bad.sum())} non-finite detection(s), the first at row "
                             f"{int(np.flatnonzero(bad)[0])}: {z[bad][0].tolist()}; the scan was rejected")
        n_ego = self._n_ego
        if x_ego is not None:  # checked as the filter will use it
            x_ego = check.numbers("x_ego", x_ego)
            if x_ego.shape not in ((n_ego,), (1, n_ego)):  # (the scan's one ego, not one per track)
                raise InputError(f"x_ego: expected the scan's ego state, shape ({n_ego},), got {x_ego.shape}")
            if not np.isfinite(x_ego).all():
                raise InputError(f"x_ego: non-finite entry in the scan's ego state {x_ego.ravel().tolist()}; "
                                 "the scan was rejected")
            x_ego = x_ego.reshape(n_ego)  # (numbers made it a copy)
        elif n_ego:
            raise InputError(f"x_ego: the filter needs the ego estimate ({n_ego} components) with every scan")
        if P_ego is not None:
            P_ego = check.numbers("P_ego", P_ego)
            if P_ego.shape not in ((n_ego, n_ego), (1, n_ego, n_ego)):
                raise InputError(f"P_ego: expected the scan's ego covariance, shape ({n_ego}, {n_ego}), "
                                 f"got {P_ego.shape}")
            P_ego = check.covariance("P_ego", P_ego.reshape(1, n_ego, n_ego), n_ego, 1,
                                     where=lambda _: "of the scan's ego")[0]
        return t, z, _Ego(x_ego, P_ego)

    def step(self, t: float, detections, x_ego=None, P_ego=None) -> ScanResult:
        """Process one scan (module docstring).

        Parameters
        ----------
        t : float
            The scan's time (s), after the previous scan's.
        detections : array_like, shape (D, m)
            The scan's detections in the sensor's components (D may be 0).
        x_ego : array_like, shape (n_ego,), optional
            The ego estimate at *t* (needed by relative models).
        P_ego : array_like, shape (n_ego, n_ego), optional
            Its covariance.

        Returns
        -------
        ScanResult

        Raises
        ------
        InputError
            If the scan is out of time order, its detections are malformed or non-finite, or the
            ego estimate is malformed (shape, non-finite, P_ego not positive semi-definite); the
            tracker is then unchanged. A gap of more than ``MAX_STEP_S`` since the previous scan
            ends every track (they cannot be predicted that far) and the scan starts afresh: its
            detections pair with none of the scan before.
        """
        tic = time.perf_counter()
        t, z, ego = self._check_scan(t, detections, x_ego, P_ego)
        D = z.shape[0]
        state, book = self._state, self._book
        deaths = approximated = pairs = 0
        used = detection_track = None  # (no tracks: every detection unused)
        if book.ids.size and t - self._t > MAX_STEP_S:  # too long a gap to predict over: every track ends
            deaths += book.ids.size
            state, book = None, _Book()
        if book.ids.size:
            dt = t - self._t
            state = self.filter.predict(state, dt, *self._ego.arguments(book.ids.size))
            state, book, gone = self._drop(state, book, self._outside(state))
            deaths += gone
        if book.ids.size:
            state, hit, gain, nis, used, detection_track, approximated, pairs = self._associate(state, book, z, ego)
            book, dead = self._manage(state, book, hit, gain, nis)
            state, book, gone = self._drop(state, book, dead)
            deaths += gone
        if used is None:
            used, detection_track = np.zeros(D, dtype=bool), np.full(D, -1, dtype=np.int64)
        births, dropped, state, book, pending = self._births(state, book, z, used, t, ego)
        # commit: nothing above changed the tracker
        self._state, self._book, self._t, self._ego, self._pending = state, book, t, ego, pending
        self._next_id += births
        conf = np.flatnonzero(book.status == CONFIRMED)
        if conf.size:  # (fancy indexing copies: the result's arrays are the caller's)
            x, P = np.asarray(state.x)[conf], np.asarray(state.P)[conf]
        else:
            n = self.filter.n
            x, P = np.zeros((0, n)), np.zeros((0, n, n))
        return ScanResult(t, book.ids[conf].copy(), x, P, detection_track, int(book.ids.size), births, deaths,
                          dropped, time.perf_counter() - tic, approximated, pairs, book.nis[conf].copy())

    def run(self, times: Sequence[float], detections: Sequence, x_ego=None, P_ego=None,
            progress: Callable[[int, int], None] | None = None) -> list[ScanResult]:
        """:meth:`step` over a sequence of K scans.

        Parameters
        ----------
        times, detections
            The scans' times (s, increasing) and detections, (D_k, m) each.
        x_ego : array_like (K, n_ego), optional
            The ego estimate at each scan.
        P_ego : array_like (K, n_ego, n_ego) or (n_ego, n_ego), optional
            Its covariance at each scan, or one for every scan.
        progress : callable, optional
            Called as ``progress(k, K)`` after each scan.

        Returns
        -------
        list of ScanResult
            One per scan.

        Raises
        ------
        InputError
            As :meth:`step`, for any scan (named); the tracker is then as it was before the run
            (as it is after an interruption, Ctrl-C, during the run).
        """
        if len(times) != len(detections):
            raise InputError(f"times, detections: {len(times)} times but {len(detections)} scans")
        K, n_ego = len(times), self._n_ego
        if K == 0:
            return []
        if x_ego is not None:  # (each scan's entry is checked as step checks it)
            x_ego = check.numbers("x_ego", x_ego)
            if x_ego.ndim not in (2, 3) or x_ego.shape[0] != K:
                raise InputError(f"x_ego: expected one ego state per scan, shape ({K}, {n_ego}), got {x_ego.shape}")
        if P_ego is not None:
            P_ego = check.numbers("P_ego", P_ego)
            if P_ego.shape == (n_ego, n_ego):  # one covariance for every scan
                P_ego = np.broadcast_to(P_ego, (K, n_ego, n_ego))
            elif P_ego.ndim not in (3, 4) or P_ego.shape[0] != K:
                raise InputError(f"P_ego: expected one ego covariance per scan, shape ({K}, {n_ego}, {n_ego}), or "
                                 f"one for every scan, ({n_ego}, {n_ego}); got {P_ego.shape}")
        out = []
        before = self._held()
        k = 0
        try:
            for k, (t, z) in enumerate(zip(times, detections, strict=True)):
                out.append(self.step(t, z, None if x_ego is None else x_ego[k], None if P_ego is None else P_ego[k]))
                if progress is not None:
                    progress(k + 1, len(times))
        except InputError as exc:  # a scan refused: named, and the tracker as it was before the run
            self._restore(before)
            raise InputError(f"scan {k}: {exc}; the run was refused: the tracker is as it was before it") from None
        except BaseException:  # any other failure, or Ctrl-C: the tracker as it was before the run too
            self._restore(before)
            raise
        return out

    # -- the parts ---------------------------------------------------------------------------------

    @staticmethod
    def _drop(state, book: _Book, dead: np.ndarray):
        if not np.any(dead):
            return state, book, 0
        keep = np.flatnonzero(~dead)
        return state.take(keep), book.take(keep), int(dead.sum())

    def _outside(self, state) -> np.ndarray:
        if self.coverage is None or not self.config.delete_outside_coverage:
            return np.zeros(state.n_tracks, dtype=bool)
        c = self.coverage
        if self._compiled and type(c) is FieldOfView:
            return outside(np.asarray(state.x), *self.position_indices, c.min_range_m, c.range_m, 0.5 * c.angle_rad,
                           c.fov_deg < 360.0)
        return ~self.coverage.contains(np.asarray(state.x)[:, list(self.position_indices)])

    def _dead(self, state, book: _Book) -> np.ndarray:
        i, j = self.position_indices
        P = np.asarray(state.P)
        a, b, c = P[:, i, i], P[:, j, j], P[:, i, j]
        largest = 0.5 * (a + b) + np.sqrt(0.25 * (a - b) ** 2 + c**2)
        return largest > self.config.max_position_std_m**2

    def _associate(self, prior, book: _Book, z, ego: _Ego):
        cfg = self.config
        n = book.ids.size
        xe, pe = ego.arguments(n)
        pred = self.filter.predict_measurement(prior, self.sensor, xe, pe)
        g = gate(np.asarray(pred.z), np.asarray(pred.S), z, self.gate, self.sensor.angle_components,
                 compiled=self._compiled)
        r = pair_log_ratio(g, cfg.detection_probability, cfg.gate_probability, cfg.clutter_density)
        log_miss = math.log1p(-cfg.detection_probability * cfg.gate_probability)
        approximated = 0
        if cfg.association == "gnn":
            pair = gnn_pairs(g, r, compiled=self._compiled)
            if self._compiled:
                z_in, hit, gain, nis, used, detection_track = assignment_outcome(pair, g.detection, r, g.d2, z,
                                                                                 book.ids, log_miss)
            else:
                hit = pair >= 0
                k = pair[hit]  # the assigned pairs, by track
                assigned = g.detection[k]
                z_in = np.zeros((n, z.shape[1]))
                z_in[hit] = z[assigned]
                gain = np.full(n, log_miss)
                gain[hit] = r[k] + log_miss
                nis = np.full(n, np.nan)
                nis[hit] = g.d2[k]
                used = np.zeros(z.shape[0], dtype=bool)
                used[assigned] = True
                detection_track = np.full(z.shape[0], -1, dtype=np.int64)
                detection_track[assigned] = book.ids[hit]
            post = self.filter.update(prior, z_in, self.sensor, xe, pe, hit).state
        else:
            res = jpda(g, r, cfg.jpda_max_events, compiled=self._compiled)
            approximated = res.approximated
            post = self._jpda_update(prior, g, res, z, ego)
            if self._compiled:
                gain, hit, used, detection_track, nis = jpda_outcome(res.beta, res.beta_missed, res.log_ratio, g.track,
                                                                     g.detection, g.d2, book.ids, log_miss, z.shape[0])
            else:
                gain = log_miss + res.log_ratio
                hit = res.beta_missed <= 0.5
                used = g.gated_detections
                likely = np.flatnonzero(res.beta >= 0.5)  # at most one track per detection (Σ_i β_ij <= 1)
                detection_track = np.full(z.shape[0], -1, dtype=np.int64)
                detection_track[g.detection[likely]] = book.ids[g.track[likely]]
                nis = np.full(n, np.nan)
                nis[g.track[likely]] = g.d2[likely]
        return post, hit, gain, nis, used, detection_track, approximated, int(g.track.size)

    def _jpda_update(self, prior, g, res, z, ego: _Ego):
        n = prior.n_tracks
        keep = np.flatnonzero(res.beta > 1e-12)
        if keep.size == 0:
            return prior
        tr = g.track[keep]
        rep = prior.take(tr)
        posts = self.filter.update(rep, z[g.detection[keep]], self.sensor, *ego.arguments(tr.size)).state
        merge = getattr(self.filter, "merge", None)
        if merge is None and self._compiled and type(prior) is Gaussian:
            angles = angle_mask(self.filter.n, tuple(getattr(self.filter, "angle_indices", ())))
            return _merged(*pda_merge(prior.x, prior.P, res.beta_missed, posts.x, posts.P, tr, res.beta[keep], angles),
                           prior.state_space)
        counts = 1 + np.bincount(tr, minlength=n)
        # alternatives track after track: the prediction first, then its updates
        owner = np.concatenate([np.arange(n), tr])
        kind = np.concatenate([np.zeros(n), np.ones(tr.size)])
        order = np.lexsort((kind, owner))
        weights = np.concatenate([res.beta_missed, res.beta[keep]])[order]
        starts = np.r_[0, np.cumsum(counts)[:-1]]
        weights = weights / np.repeat(np.add.reduceat(weights, starts), counts)
        both = type(prior).concatenate([prior, posts])
        if merge is not None:
            if self._merge_takes_ego:
                x_ego, P_ego = ego.arguments(n)  # for the n merged tracks
                return merge(both.take(order), weights, counts, x_ego=x_ego, P_ego=P_ego)
            return merge(both.take(order), weights, counts)
        if type(prior) is not Gaussian:
            raise InputError(f"JPDA: the filter's states are {type(prior).__name__}, not plain Gaussians, and the "
                             "filter has no merge(components, weights, counts) to combine them")
        # moment matching over (track, alternative), padded with zero-weight copies of the prediction
        K = int(counts.max())
        slot = np.arange(order.size) - np.repeat(starts, counts)
        index = np.repeat(np.arange(n)[:, None], K, axis=1)
        w = np.zeros((n, K))
        index[owner[order], slot] = order
        w[owner[order], slot] = weights
        mean, cov = moment_match(w, both.x[index], both.P[index],
                                 angle_indices=getattr(self.filter, "angle_indices", ()), reference=np.zeros(n, int))
        return _merged(mean, cov, prior.state_space)

    def _manage(self, state, book: _Book, hit: np.ndarray, gain: np.ndarray, nis: np.ndarray
                ) -> tuple[_Book, np.ndarray]:
        """The book after this scan's hits and score gains, and which tracks die (module docstring, 5)."""
        if self._compiled:
            rows = book.rows.copy()
            dead = manage(rows, hit, gain, nis, np.asarray(state.P), *self.position_indices, *self._rules)
            return _Book(rows), dead
        book = self._scored(book, hit, gain, nis)
        return book, self._dead(state, book) | self._dying(book)

    def _scored(self, book: _Book, hit: np.ndarray, gain: np.ndarray, nis: np.ndarray) -> _Book:
        cfg = self.config
        hits = ((book.hits << np.uint64(1)) | hit.astype(np.uint64)) & _ALL_BITS
        age = book.age + 1
        score = book.score + gain
        peak = np.maximum(book.peak, score)
        status = book.status.copy()
        tentative = status == TENTATIVE
        if cfg.confirmation == "score":
            confirm = tentative & (score >= cfg.confirm_score)
        else:
            confirm = tentative & (_popcount(hits & _window(cfg.confirm_window)) >= cfg.confirm_hits)
        status[confirm] = CONFIRMED
        peak[confirm] = score[confirm]
        return _Book.of(ids=book.ids, status=status, score=score, peak=peak, hits=hits, age=age, nis=nis)

    def _dying(self, book: _Book) -> np.ndarray:
        cfg = self.config
        tentative = book.status == TENTATIVE
        if cfg.confirmation == "score":
            dead_t = book.score <= cfg.delete_score
        else:  # it can no longer reach confirm_hits in its window
            misses_t = np.minimum(book.age, cfg.confirm_window) - _popcount(book.hits & _window(cfg.confirm_window))
            dead_t = misses_t > cfg.confirm_window - cfg.confirm_hits
        if cfg.deletion == "score":
            dead_c = book.peak - book.score >= cfg.score_drop
        else:
            misses_c = np.minimum(book.age, cfg.delete_window) - _popcount(book.hits & _window(cfg.delete_window))
            dead_c = misses_c >= cfg.delete_misses
        return np.where(tentative, dead_t, dead_c)

    def _pair_births(self, positions: np.ndarray, used: np.ndarray, dt: float, room: int):
        """(i_previous, i_detection, pending, found): the unused detections paired with the
        previous scan's leftovers (:func:`.birth.pair_detections`), the first *room* pairs; the
        unpaired ones' positions; the number of pairs before the cut."""
        previous, radius = self._pending, self.config.max_birth_speed_mps * dt
        if self._compiled and previous.shape[0] * (used.size - np.count_nonzero(used)) <= BRUTE_FORCE_PAIRS:
            return birth_pairs(np.ascontiguousarray(positions), used, previous, radius, room)
        free = np.flatnonzero(~used)
        i_prev, i_cur = pair_detections(previous, positions[free], radius, compiled=self._compiled)
        paired = np.zeros(free.size, dtype=bool)
        paired[i_cur[:room]] = True
        return i_prev[:room], free[i_cur[:room]], positions[free[~paired]], i_prev.size

    def _births(self, state, book: _Book, z, used, t, ego: _Ego):
        used = used | ~can_start(self.sensor, z)  # (a radar detection at range 0 gives no position to start from)
        cfg = self.config
        room = max(0, min(cfg.max_births_per_scan, cfg.max_tracks - int(book.ids.size)))
        init = self.initiator
        if init.two_point:
            positions, covariances = detection_positions(self.sensor, z)
            if self._t is None or t - self._t > MAX_STEP_S:
                # nothing to pair with: the first scan, or one after a gap too long to predict over
                # (its leftovers had made pairs 1500 s apart, a confident wrong motion; review)
                return 0, 0, state, book, positions[~used]
            i_prev, i_now, pending, found = self._pair_births(positions, used, t - self._t, room)
            dropped = max(0, found - room)
            if i_now.size == 0:
                return 0, dropped, state, book, pending
            born = init.start_at(positions[i_now], covariances[i_now], ego.rows(i_now.size),
                                 previous=self._pending[i_prev], dt=t - self._t, P_ego=ego.P)
        else:
            pending = _NO_PENDING
            free = np.flatnonzero(~used)
            dropped = max(0, free.size - room)
            take = free[:room]
            if take.size == 0:
                return 0, dropped, state, book, pending
            born = init.start_at(*detection_positions(self.sensor, z[take]), ego.rows(take.size), P_ego=ego.P)
        b = born.n_tracks
        start = np.log(cfg.new_target_density / cfg.clutter_density)
        if init.two_point and init.cartesian:
            # the pair's second detection: uniform over the pairing disc for a target, clutter otherwise
            disc = np.pi * (cfg.max_birth_speed_mps * (t - self._t)) ** 2
            start += np.log(cfg.detection_probability / (cfg.clutter_density * disc))
        new = _Book.of(ids=self._next_id + np.arange(b, dtype=np.int64), status=TENTATIVE, score=start, peak=start,
                       hits=1, age=1, nis=np.nan)
        state = born if state is None or state.n_tracks == 0 else type(state).concatenate([state, born])
        return b, dropped, state, book.append(new), pending


__all__ = ["CONFIRMED", "TENTATIVE", "ScanResult", "Tracker"]
