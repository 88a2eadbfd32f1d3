"""The estimate types, and the extended Kalman filter's two equations written as stacked NumPy
matrix products: the readable reference of the fused kernels (``filters/kernels.py``), which the
tests compare with them.

``predict``: P' = A P A^T + Q (Q = B P_ego B^T + G V G^T for relative models, section
"Solution"). ``update``: Joseph form, which keeps P symmetric positive semi-definite even
when the gain is not optimal (after linearisation it never is exactly); angle components of
the innovation and of the state are wrapped to (-pi, pi]. Tracks whose mask is False keep
their state and covariance and report NaN NIS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from .. import validation as check
from .._records import ArrayRecord
from ..errors import InputError
from ..geometry import wrap_angle


def symmetric(P: np.ndarray) -> np.ndarray:
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def full_array(a, shape: tuple[int, ...], dtype=float) -> np.ndarray:
    """*a* as a C-contiguous array of *shape* and *dtype* (float unless given), broadcast where it
    is smaller: what the hand-written compiled loops read (they index every entry and check
    nothing)."""
    a = np.asarray(a, dtype=dtype)
    return np.ascontiguousarray(a if a.shape == shape else np.broadcast_to(a, shape))


def owned_copy(a: np.ndarray) -> np.ndarray:
    """A C-contiguous copy of *a* that nobody else can change; an array that repeats one row for
    every track (a broadcast view: one ego estimate or covariance for all targets) stays a
    broadcast, of a copy of that row, so that the kernels read the row in place
    (:func:`egotrack.codegen.generate.track_rows`) instead of a copy of all N rows at every call."""
    if a.ndim and a.shape[0] > 1 and a.strides[0] == 0:
        return np.broadcast_to(np.array(a[:1], order="C"), a.shape)
    return np.array(a, order="C")


def reset_to_prior(x: np.ndarray, P: np.ndarray, cap: np.ndarray, prior: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Components not finite or less certain than their cap reset to their prior, uncorrelated.

    Parameters
    ----------
    x : numpy.ndarray, shape (N, n)
        Means.
    P : numpy.ndarray, shape (N, n, n)
        Symmetric covariances.
    cap : numpy.ndarray, shape (n,)
        The largest variance a component may keep (``inf``: never reset for its variance).
    prior : numpy.ndarray, shape (n,)
        The variance a reset component gets.

    Returns
    -------
    (x, P, reset)
        The means (a reset non-finite mean becomes 0), covariances (copies where anything was
        reset, the inputs otherwise) and the (N, n) mask of reset components.
    """
    diag = np.diagonal(P, axis1=1, axis2=2)
    # a non-finite P[a, b] comes from a non-finite row a or b of J, so P[a, a] or P[b, b] is not
    # finite either: resetting those rows and columns leaves a finite P
    reset = ~np.isfinite(diag) | (diag > cap) | ~np.isfinite(x)
    if not np.any(reset):
        return x, P, reset
    x, P = x.copy(), P.copy()
    rows, cols = np.nonzero(reset)
    P[rows, cols, :] = 0.0
    P[rows, :, cols] = 0.0
    P[rows, cols, cols] = prior[cols]
    x[rows, cols] = np.where(np.isfinite(x[rows, cols]), x[rows, cols], 0.0)
    return x, P, reset


@dataclass(frozen=True, eq=False)
class Gaussian(ArrayRecord):
    """Batched Gaussian estimate: mean (N, n), covariance (N, n, n)."""

    x: np.ndarray
    P: np.ndarray
    #: Set on estimates the filter produced (their arrays are read-only, so they stay valid):
    #: the filter does not validate them again. User-made Gaussians are always validated:
    #: ``checked=True`` given to the constructor, or kept by ``dataclasses.replace`` (which
    #: passes it on with the new arrays), is dropped; ``validated()`` is the way to check once.
    checked: bool = field(default=False, compare=False, repr=False)
    #: The state space the estimate is in (a model's ``state_space``), where known: a filter
    #: refuses an estimate of another space (model A's in model B's filter: both have 6
    #: components). Set on the filters' estimates, the initialisations' and the conversions';
    #: None (a user's arrays) is taken as the filter's own.
    state_space: str | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.checked:  # (the filter's own estimates are made past __init__: frozen, trusted)
            object.__setattr__(self, "checked", False)

    def __setstate__(self, state: dict) -> None:
        """A copy or an unpickled estimate stays checked only with its arrays read-only, as the
        filter's own are: they are frozen here (``copy.deepcopy`` and pickle freeze their new
        arrays, in C order, which the filters trust; ``copy.copy`` shares the originals, which a
        checked estimate has frozen already)."""
        if state.get("checked"):
            for key, value in state.items():
                if isinstance(value, np.ndarray):
                    if not value.flags.c_contiguous:  # (a deep copy of a broadcast comes in another order)
                        value = state[key] = np.ascontiguousarray(value)
                    value.setflags(write=False)
        self.__dict__.update(state)

    @property
    def n_tracks(self) -> int:
        return self.x.shape[0]

    def validated(self) -> Gaussian:
        """This estimate checked once (x finite (N, n), P (N, n, n) symmetric positive
        semi-definite) and marked checked, so that filters take it without checking again: the
        way to hand an ego estimate that does not change to many calls. The arrays are copied
        (C-contiguous); one ego broadcast to every target stays a broadcast, of a copy of its row,
        which the kernels read in place. Such a broadcast handed to a filter as the targets' own
        estimate is checked again there (the kernels need the targets' arrays in full).

        Raises
        ------
        InputError
            If x or P is malformed, not finite or P not positive semi-definite.
        """
        if self.checked:
            return self
        x = check.batch("x", self.x, np.shape(self.x)[-1] if np.ndim(self.x) == 2 else -1)
        P = check.covariance("P", self.P, x.shape[1], x.shape[0])
        return frozen(owned_copy(x), owned_copy(P), self.state_space)

    def take(self, index) -> Gaussian:
        """The tracks at *index* (integer indices or a boolean mask), as a new estimate; a subset
        of a checked estimate stays checked."""
        x, P = self.x[index], self.P[index]
        if self.checked:
            return frozen(np.array(x), np.array(P), self.state_space)
        return Gaussian(x, P, state_space=self.state_space)

    @classmethod
    def concatenate(cls, states: Sequence[Gaussian]) -> Gaussian:
        """The tracks of *states*, one after the other (all of the same state dimension and, where
        known, state space: estimates of two spaces raise InputError)."""
        spaces = {s.state_space for s in states} - {None}
        if len(spaces) > 1:
            raise InputError(f"states: estimates in different state spaces ({', '.join(sorted(spaces))}) cannot be "
                             "concatenated")
        space = spaces.pop() if spaces else None
        x = np.ascontiguousarray(np.concatenate([s.x for s in states]))  # (broadcasts come out in another order)
        P = np.ascontiguousarray(np.concatenate([s.P for s in states]))
        return frozen(x, P, space) if all(s.checked for s in states) else Gaussian(x, P, state_space=space)


@dataclass(frozen=True, eq=False)
class History(ArrayRecord):
    """Estimates over K steps for N tracks: x (K, N, n), P (K, N, n, n) (None if not recorded),
    nis and log_likelihood (K, N) (NaN at step 0 and where no measurement was used),
    innovation (K, N, m), status (K, N) (0 where the step went through, else the reason code of
    ``egotrack.filters.kernels.STATUS_REASONS``: the track kept its prior)."""

    x: np.ndarray
    P: np.ndarray | None
    nis: np.ndarray
    log_likelihood: np.ndarray
    innovation: np.ndarray
    status: np.ndarray | None = None


def _arrays(history) -> list[np.ndarray]:
    """Every array of a history (its fields', and those of fields that are tuples of arrays)."""
    out = []
    for f in fields(history):
        value = getattr(history, f.name)
        for a in (value if isinstance(value, tuple) else (value,)):
            if isinstance(a, np.ndarray):
                out.append(a)
    return out


def produced(history, space=None):
    """*history*, marked as a run's own (its arrays made from checked inputs by the filter, and
    made read-only here), of the filter whose state space (or, for an IMM, whose spaces) is
    *space*: the smoothers take it as it is, and refuse it for a filter of another space. Any
    other History, a user's, a ``dataclasses.replace`` of a run's, or a deep copy or unpickled
    one (writable arrays), is checked in full by the smoother it is handed to."""
    for a in _arrays(history):
        a.setflags(write=False)
    object.__setattr__(history, "_produced", True)  # not fields: replace() drops them
    object.__setattr__(history, "_space", space)
    return history


def run_space(history):
    """The state space (or spaces) of the filter whose run made *history* (:func:`produced`),
    None for any other history."""
    return getattr(history, "__dict__", {}).get("_space")


def is_produced(history) -> bool:
    """Whether *history* came from a run as it is (:func:`produced`): marked, every array still
    read-only."""
    if not getattr(history, "__dict__", {}).get("_produced", False):
        return False
    return not any(a.flags.writeable for a in _arrays(history))


def frozen(x: np.ndarray, P: np.ndarray, state_space: str | None = None) -> Gaussian:
    """A checked estimate of the filter's own arrays, made read-only (so they stay valid), in
    *state_space* where known."""
    x.setflags(write=False)  # (half the cost of flags.writeable = False: this runs every step)
    P.setflags(write=False)
    return trusted(x, P, state_space)


def trusted(x: np.ndarray, P: np.ndarray, state_space: str | None = None) -> Gaussian:
    """A checked estimate of arrays the caller has just checked (or made), as they are: for the
    filter's own use within one call (a user's arrays, checked at the boundary, handed on)."""
    g = object.__new__(Gaussian)  # the fields directly, item by item: the filter's per-call hot path
    d = g.__dict__
    d["x"], d["P"], d["checked"], d["state_space"] = x, P, True, state_space
    return g


def _update_result(state, innovation, S, nis, log_likelihood, mask, status) -> Update:
    """An Update, built without the dataclass's per-field checks (the filter's hot path)."""
    u = object.__new__(Update)
    d = u.__dict__
    d["state"], d["innovation"], d["S"], d["nis"] = state, innovation, S, nis
    d["log_likelihood"], d["mask"], d["status"] = log_likelihood, mask, status
    return u


@dataclass(frozen=True, eq=False)
class Update(ArrayRecord):
    """Result of a measurement update (or of a fused predict + update step).

    ``state``: the updated estimate; ``innovation`` (N, m), angles wrapped, NaN where masked;
    ``S`` (N, m, m) the innovation covariance; ``nis`` and ``log_likelihood`` (N,), NaN where
    masked; ``mask`` (N,) True where a measurement was given; ``status`` (N,) 0 where the track
    was updated with it, else the reason code of ``egotrack.filters.kernels.STATUS_REASONS`` (the
    track was left at its prior)."""

    state: Gaussian
    innovation: np.ndarray
    S: np.ndarray
    nis: np.ndarray
    log_likelihood: np.ndarray
    mask: np.ndarray
    status: np.ndarray | None = None

    @property
    def rejected(self) -> np.ndarray:
        """Indices of the tracks left at their prior (their status is not 0)."""
        return np.zeros(0, dtype=int) if self.status is None else np.flatnonzero(self.status)


def predict(mean: np.ndarray, A: np.ndarray, P: np.ndarray, Q: np.ndarray,
            angle_indices: Sequence[int] = ()) -> Gaussian:
    """The reference time update: x' = mean (angles wrapped), P' = A P Aᵀ + Q (symmetrised)."""
    x = np.array(mean, dtype=float)
    for i in angle_indices:
        x[:, i] = wrap_angle(x[:, i])
    return frozen(x, symmetric(A @ P @ np.swapaxes(A, 1, 2) + Q))


def update(prior: Gaussian, z: np.ndarray, z_pred: np.ndarray, H: np.ndarray, R: np.ndarray,
           mask: np.ndarray, angle_z: Sequence[int] = (), angle_x: Sequence[int] = ()) -> Update:
    """The reference measurement update (Joseph form) with masks, NIS and log-likelihood."""
    x, P = prior.x, prior.P
    innov = np.where(mask[:, None], z, z_pred) - z_pred
    for i in angle_z:
        innov[:, i] = wrap_angle(innov[:, i])
    Ht = np.swapaxes(H, 1, 2)
    HP = H @ P
    S = symmetric(HP @ Ht + R)
    # One solve for the gain K = P H^T S^-1 (S symmetric) and for S^-1 innovation (NIS).
    sol = np.linalg.solve(S, np.concatenate([HP, innov[:, :, None]], axis=2))
    K = np.swapaxes(sol[:, :, :-1], 1, 2)
    x_new = x + np.einsum("nij,nj->ni", K, innov)
    for i in angle_x:
        x_new[:, i] = wrap_angle(x_new[:, i])
    I_KH = np.eye(P.shape[1]) - K @ H
    P_new = symmetric(I_KH @ P @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2))  # Joseph form
    keep = ~mask
    if np.any(keep):
        x_new[keep], P_new[keep] = x[keep], P[keep]
    nis = np.einsum("ni,ni->n", innov, sol[:, :, -1])
    _, logdet = np.linalg.slogdet(S)
    loglik = -0.5 * (nis + logdet + z.shape[1] * np.log(2 * np.pi))
    nis = np.where(mask, nis, np.nan)
    loglik = np.where(mask, loglik, np.nan)
    innov[~mask] = np.nan  # no measurement, no innovation
    return Update(frozen(x_new, P_new), innov, S, nis, loglik, mask.copy())
