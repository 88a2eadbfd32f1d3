"""Observability of the linearised relative dynamics: observability matrices and Gramians, batched.

The paper (sec_numerical_observability_analysis, tab_estimation_errors) judges models A, B and C
by the determinant of the stochastic observability Gramian

    𝒢 = Oᵀ diag(W, …, W)⁻¹ O,

with O the observability matrix of the linearised pair (A_k, H) and W the measurement
covariance; it reports |𝒢| = 960400 Δt¹² for A and B (W = I, relative 2-D position measured) and
a range 0 … 3.2·10⁻³ for C, which becomes unobservable when the target's speed and acceleration
over ground vanish. Two forms of O are provided:

* :func:`observability_matrix`, the **local** form the paper uses: the Jacobian A_k at one state
  is frozen and raised to powers, ``O_k = [H; H A_k; H A_k²; …]``;
* :func:`time_varying_observability_matrix`, along a trajectory:
  ``O_k = [H_k; H_{k+1} A_k; H_{k+2} A_{k+1} A_k; …]``, the observability matrix of the
  linear time-varying system the EKF actually linearises.

:func:`gramian` forms 𝒢, :func:`observability_report` condenses O into an
:class:`ObservabilityReport` (determinant of 𝒢, numerical rank, singular values, condition
number, weakest directions named by state component), and :func:`analyze` does all of it for
a :class:`~egotrack.relative.RelativeModel` at given states. Every function takes a leading
batch axis N (one track is N = 1); the time-varying form adds a leading time axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .. import validation as check
from ..codegen.generate import default_backend
from ..errors import InputError
from ..sensors import Sensor
from ._singular_values import singular_values

Form = Literal["local", "time_varying"]


# -- argument checks -------------------------------------------------------------------------


def _array(name: str, value: Any, ndims: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim not in ndims:
        want = " or ".join(f"{d}-D" for d in ndims)
        raise InputError(f"{name}: expected a {want} array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(f"{name}: non-finite entry {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    return arr


def _blocks(blocks: Any, m: int, n: int) -> int:
    """The number of blocks: default n; an integer >= 1 with blocks * m >= n (else rank n is impossible)."""
    if blocks is None:
        return n
    if isinstance(blocks, bool) or not isinstance(blocks, int | np.integer):
        raise InputError(f"blocks: expected an integer number of blocks, got {blocks!r}")
    b = int(blocks)
    if b < 1:
        raise InputError(f"blocks: need at least 1 block, got {b}")
    if b * m < n:
        raise InputError(f"blocks: {b} blocks of {m} measurement rows give {b * m} rows, fewer than the "
                         f"state dimension n = {n}, so O can never have rank n; use blocks >= {-(-n // m)}")
    return b


def _transition_matrices(A: Any) -> np.ndarray:
    a = _array("A", A, (3,))
    if a.shape[1] != a.shape[2]:
        raise InputError(f"A: expected shape (N, n, n), got {a.shape}")
    return a


def _measurement_matrix(name: str, H: Any, lead: tuple[int, ...], n: int) -> np.ndarray:
    """H as a (m, n) matrix shared by every track or one per track with leading shape *lead*."""
    h = _array(name, H, (2, 2 + len(lead)))
    if h.shape[-1] != n:
        raise InputError(f"{name}: expected {n} columns (the state dimension of A), got shape {h.shape}")
    if h.ndim > 2 and h.shape[:-2] != lead:
        shape = ", ".join(str(i) for i in (*lead, "m", n))
        raise InputError(f"{name}: expected shape (m, {n}) or ({shape}), got {h.shape}")
    return h


# -- observability matrices ------------------------------------------------------------------


def observability_matrix(A: Any, H: Any, blocks: int | None = None) -> np.ndarray:
    """Local observability matrix ``O_k = [H; H A_k; …; H A_k^(blocks-1)]``, shape (N, blocks·m, n).

    The form of sec_numerical_observability_analysis: the Jacobian A_k = ∂F_rel/∂ξ_rel at one state
    is frozen and raised to powers. ``A``: (N, n, n); ``H``: (m, n) or (N, m, n); ``blocks``
    defaults to the state dimension n (the Kalman rank test), and must satisfy blocks·m >= n.
    """
    a = _transition_matrices(A)
    N, n = a.shape[0], a.shape[1]
    h = _measurement_matrix("H", H, (N,), n)
    b = _blocks(blocks, h.shape[-2], n)
    row = np.broadcast_to(h, (N, *h.shape[-2:]))
    rows = []
    for j in range(b):
        rows.append(row)
        if j + 1 < b:
            row = row @ a
    return np.concatenate(rows, axis=1)


def time_varying_observability_matrix(A_seq: Any, H_seq: Any, blocks: int | None = None) -> np.ndarray:
    """Observability matrices along a trajectory, shape (K - blocks + 1, N, blocks·m, n).

    For each start k with enough steps left: ``O_k = [H_k; H_{k+1} A_k; H_{k+2} A_{k+1} A_k; …]``
    up to ``H_{k+blocks-1} A_{k+blocks-2} ⋯ A_k``: row block j maps the state at step k to the
    measurement at step k + j through the linearised transitions. ``A_seq``: (K, N, n, n), the
    Jacobian of the step from k to k + 1 (the last one, A_{K-1}, is not needed); ``H_seq``: (m, n)
    shared, or (K, N, m, n) per step and track. ``blocks`` defaults to n; it needs K >= blocks.
    With A_k = A and H_k = H for all k this equals :func:`observability_matrix`.
    """
    a = _array("A_seq", A_seq, (4,))
    if a.shape[2] != a.shape[3]:
        raise InputError(f"A_seq: expected shape (K, N, n, n), got {a.shape}")
    K, N, n = a.shape[0], a.shape[1], a.shape[2]
    h = _measurement_matrix("H_seq", H_seq, (K, N), n)
    b = _blocks(blocks, h.shape[-2], n)
    if b > K:
        raise InputError(f"A_seq: {K} steps are fewer than blocks = {b}; the time-varying form needs "
                         f"K >= blocks (it returns K - blocks + 1 matrices)")
    S = K - b + 1
    hk = np.broadcast_to(h, (K, N, *h.shape[-2:]))
    phi = np.broadcast_to(np.eye(n), (S, N, n, n))  # A_{k+j-1} ⋯ A_k for every start k
    rows = []
    for j in range(b):
        rows.append(hk[j:j + S] @ phi)
        if j + 1 < b:
            phi = a[j:j + S] @ phi
    return np.concatenate(rows, axis=2)


# -- Gramian ---------------------------------------------------------------------------------


def _whiten(O: Any, W: Any) -> np.ndarray:
    """diag(L, …, L)⁻¹ O with W = L Lᵀ, so that (result)ᵀ(result) = 𝒢."""
    o = np.asarray(O, dtype=float)
    if o.ndim < 3:
        raise InputError(f"O: expected shape (N, rows, n) (or with more leading axes), got {o.shape}")
    if not np.all(np.isfinite(o)):
        raise InputError("O: non-finite entries")
    if W is None:
        return o
    w_arr = np.asarray(W, dtype=float)
    if w_arr.ndim not in (2, 3) or w_arr.shape[-1] != w_arr.shape[-2]:
        raise InputError(f"W: the measurement covariance must be square, (m, m) or (N, m, m); got {w_arr.shape}")
    m = w_arr.shape[-1]
    rows = o.shape[-2]
    if m == 0 or rows % m:
        raise InputError(f"W: O has {rows} rows, not a whole number of blocks of m = {m} (W of shape {w_arr.shape})")
    N = o.shape[-3]
    w = check.covariance("W", w_arr, m, N, definite=True)
    L = np.linalg.cholesky(w)  # (N, m, m), broadcast over any leading time axis
    blocks = o.reshape(*o.shape[:-2], rows // m, m, o.shape[-1])
    white = np.linalg.solve(L[:, None], blocks)
    return white.reshape(o.shape)


def gramian(O: Any, W: Any = None) -> np.ndarray:
    """Stochastic observability Gramian 𝒢 = Oᵀ diag(W, …, W)⁻¹ O, shape (…, n, n).

    As in the caption of tab_estimation_errors. ``O``: (N, blocks·m, n), or with more leading
    axes (e.g. from :func:`time_varying_observability_matrix`); ``W``: the measurement
    covariance (m, m), or (N, m, m) per track, symmetric positive definite; ``None`` means the
    identity, the normalisation under which the paper quotes |𝒢| = 960400 Δt¹² for A and B.
    """
    white = _whiten(O, W)
    return np.swapaxes(white, -1, -2) @ white


# -- report ----------------------------------------------------------------------------------


def describe_direction(v: Sequence[float] | np.ndarray, names: Sequence[str], digits: int = 2) -> str:
    """A unit vector in words, e.g. ``"0.71 v + 0.71 a"``.

    Components that round to zero at *digits* decimals are left out; the sign is chosen so that
    the largest component is positive (a direction and its negative are the same direction)."""
    u = np.asarray(v, dtype=float)
    if u.ndim != 1 or u.shape[0] != len(names):
        raise InputError(f"v: expected a vector of {len(names)} components, got shape {u.shape}")
    norm = np.linalg.norm(u)
    if norm == 0:
        return "0"
    u = u / norm
    u = u if u[np.argmax(np.abs(u))] > 0 else -u
    terms = [(c, name) for c, name in zip(u, names, strict=True) if round(abs(c), digits) > 0]
    text = ""
    for c, name in terms:
        mag = f"{abs(c):.{digits}f}"
        if not text:
            text = f"{'-' if c < 0 else ''}{mag} {name}"
        else:
            text += f" {'-' if c < 0 else '+'} {mag} {name}"
    return text


def _canonical_basis(Z: np.ndarray) -> np.ndarray:
    """A canonical basis of the row space of Z (k, n): reduced to the identity on k pivot
    columns chosen by column-pivoted QR, rows then normalised to unit length and signed so that
    the largest entry is positive. For coordinate subspaces it returns the unit vectors."""
    import scipy.linalg

    k = Z.shape[0]
    if k == 0:
        return Z.copy()
    _, _, piv = scipy.linalg.qr(Z, pivoting=True, mode="economic")
    cols = np.sort(piv[:k])
    basis = np.linalg.solve(Z[:, cols], Z)
    basis[np.abs(basis) < 1e-13 * np.max(np.abs(basis))] = 0.0
    basis /= np.linalg.norm(basis, axis=1, keepdims=True)
    signs = np.sign(basis[np.arange(k), np.argmax(np.abs(basis), axis=1)])
    return basis * signs[:, None]


@dataclass(frozen=True, eq=False)
class ObservabilityReport:
    """Observability of a batch of linearised systems (arrays with leading shape ``batch``).

    ``batch`` is (N,) for the local form and (K - blocks + 1, N) for the time-varying form.

    * ``matrix`` (…, blocks·m, n): the observability matrix O;
    * ``gramian`` (…, n, n): 𝒢 = Oᵀ diag(W, …, W)⁻¹ O;
    * ``singular_values`` (…, n): those of the whitened O (diag(L)⁻¹ O with W = L Lᵀ; of O itself
      for W = I), descending; the eigenvalues of 𝒢 are their squares (:attr:`eigenvalues`);
    * ``directions`` (…, n, n): row i is the right singular vector of singular value i, a unit
      vector in state space signed so that its largest component is positive; the last row is the
      weakest (least observable) direction (:attr:`weakest`); None for a report made with ``directions=False``;
    * ``determinant`` (…,): |𝒢|, computed as the product of the squared singular values (more
      accurate than an LU determinant of the ill-conditioned 𝒢);
    * ``rank`` (…,): the numerical rank, the number of singular values above ``tolerance``;
    * ``tolerance`` (…,): ``rtol · s_max``, with ``rtol`` defaulting to max(blocks·m, n)·ε
      (NumPy's ``matrix_rank`` convention, ε the float64 machine epsilon);
    * ``condition`` (…,): s_max / s_min of the whitened O (inf when s_min = 0); cond(𝒢) is its square.

    Singular values depend on the units of the state components (m, rad, m/s, …); the rank
    test is relative to the largest one, so a state component measured in tiny units can look
    unobservable. The determinant is what the paper reports.
    """

    state_names: tuple[str, ...]
    matrix: np.ndarray
    gramian: np.ndarray
    singular_values: np.ndarray
    directions: np.ndarray | None
    determinant: np.ndarray
    rank: np.ndarray
    tolerance: np.ndarray
    condition: np.ndarray

    @property
    def batch(self) -> tuple[int, ...]:
        return self.determinant.shape

    @property
    def n(self) -> int:
        return len(self.state_names)

    @property
    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of 𝒢, ascending (…, n)."""
        return self.singular_values[..., ::-1] ** 2

    def _directions(self) -> np.ndarray:
        if self.directions is None:
            raise InputError("this report holds no directions: it was made with directions=False")
        return self.directions

    @property
    def weakest(self) -> np.ndarray:
        """The least observable direction (…, n): unit right singular vector of s_min."""
        return self._directions()[..., -1, :]

    @property
    def observable(self) -> np.ndarray:
        """True where the numerical rank is n."""
        return self.rank == self.n

    def _index(self, index: int | tuple[int, ...]) -> tuple[int, ...]:
        idx = (index,) if isinstance(index, int | np.integer) else tuple(index)
        if len(idx) != len(self.batch):
            raise InputError(f"index: expected {len(self.batch)} indices for a report of batch shape "
                             f"{self.batch}, got {index!r}")
        return idx

    def unobservable_directions(self, index: int | tuple[int, ...]) -> np.ndarray:
        """A basis (n - rank, n) of the numerically unobservable subspace of one system.

        One direction: the unit singular vector. Several: the canonical basis of their span
        (identity on pivot components, rows normalised), so that e.g. span{ψ_rel, ψ̇} comes out as
        those two unit vectors rather than an arbitrary rotation of them."""
        idx = self._index(index)
        k = self.n - int(self.rank[idx])
        Z = self._directions()[idx][self.n - k:]
        return Z.copy() if k <= 1 else _canonical_basis(Z)

    def weakest_name(self, index: int | tuple[int, ...], digits: int = 2) -> str:
        """The weakest direction of one system in words, e.g. ``"1.00 psi_dot"``."""
        return describe_direction(self.weakest[self._index(index)], self.state_names, digits)

    def describe(self, index: int | tuple[int, ...], digits: int = 2) -> str:
        """One system in words: determinant, rank, condition and the unobservable (or weakest) directions."""
        idx = self._index(index)
        head = (f"|G| = {self.determinant[idx]:.4g}, rank {int(self.rank[idx])}/{self.n}, "
                f"condition {self.condition[idx]:.3g}")
        if self.rank[idx] == self.n:
            return f"{head}; weakest direction: {self.weakest_name(idx, digits)}"
        dirs = [describe_direction(v, self.state_names, digits) for v in self.unobservable_directions(idx)]
        return f"{head}; unobservable: " + "; ".join(dirs)


def observability_report(O: Any, W: Any = None, state_names: Sequence[str] | None = None,
                         rtol: float | None = None, *, directions: bool = True,
                         compiled: bool | None = None) -> ObservabilityReport:
    """Condense observability matrices O (…, rows, n) into an :class:`ObservabilityReport`.

    ``W``: measurement covariance (m, m) or (N, m, m), None for the identity (see :func:`gramian`);
    ``state_names``: names of the n state components (default ``x0, x1, …``); ``rtol``: relative
    rank tolerance (default max(rows, n)·ε); ``directions=False``: singular values only (the
    report's ``directions`` None; an SVD without vectors, about half the time); ``compiled``: the
    singular values without vectors from the compiled pass (:mod:`._singular_values`, 1.4–3.0×
    faster than LAPACK's per-matrix calls on the study's (12, 6) matrices, within 1e-13 of the
    largest singular value of LAPACK's), default on the numba backend
    (:func:`~egotrack.codegen.generate.default_backend`)."""
    white = _whiten(O, W)
    rows, n = white.shape[-2:]
    names = tuple(state_names) if state_names is not None else tuple(f"x{i}" for i in range(n))
    if len(names) != n:
        raise InputError(f"state_names: expected {n} names, got {len(names)}")
    if rtol is None:
        rtol = max(rows, n) * np.finfo(float).eps
    elif not (np.isfinite(rtol) and 0 <= rtol < 1):
        raise InputError(f"rtol: expected a relative tolerance in [0, 1), got {rtol!r}")
    if compiled is None:
        compiled = default_backend() == "numba"
    if directions:
        _, s, vh = np.linalg.svd(white, full_matrices=False)
    elif compiled and rows >= n and white.size:
        s, vh = singular_values(white), None
    else:
        s, vh = np.linalg.svd(white, compute_uv=False), None
    if s.shape[-1] < n:  # fewer rows than states (blocks·m < n is refused by the builders)
        s = np.concatenate([s, np.zeros((*s.shape[:-1], n - s.shape[-1]))], axis=-1)
        if directions:
            vh = np.linalg.svd(white, full_matrices=True)[2]
    if directions:
        signs = np.sign(np.take_along_axis(vh, np.argmax(np.abs(vh), axis=-1)[..., None], axis=-1))
        vh = vh * np.where(signs == 0, 1.0, signs)
    tol = rtol * s[..., 0]
    s_min = s[..., -1]
    cond = np.divide(s[..., 0], s_min, out=np.full(s_min.shape, np.inf), where=s_min > 0)
    return ObservabilityReport(
        state_names=names, matrix=np.asarray(O, dtype=float), gramian=np.swapaxes(white, -1, -2) @ white,
        singular_values=s, directions=vh, determinant=np.prod(s**2, axis=-1),
        rank=np.sum(s > tol[..., None], axis=-1), tolerance=tol, condition=cond)


# -- convenience -----------------------------------------------------------------------------


def _sensor_jacobian(sensor: Sensor, x_rel: np.ndarray, x_ego: np.ndarray) -> np.ndarray:
    if sensor.n_state != x_rel.shape[-1]:
        raise InputError(f"H: sensor {sensor.name!r} acts on {sensor.n_state} states, the model has "
                         f"{x_rel.shape[-1]}")
    return sensor.evaluate(x_rel, x_ego if sensor.n_aux else None)[1]


def local_linearization(model: Any, x_rel: Any, x_ego: Any, dt: Any, H: Any) -> tuple[np.ndarray, Any]:
    """(A, H) of :func:`analyze`'s local form: the model's Jacobians A_k at the states (N, n, n)
    and H as given or, for a Sensor, its Jacobian there (N, m, n).

    Parameters
    ----------
    model, x_rel, x_ego, dt, H
        As for :func:`analyze` (``form="local"``).

    Returns
    -------
    tuple
        ``(A, H)``, what :func:`observability_matrix` takes.
    """
    if not hasattr(model, "jacobians") or not hasattr(model, "state_names"):
        raise InputError(f"model: expected a RelativeModel, got {type(model).__name__}")
    xr = check.batch("x_rel", x_rel, model.n)
    xe = check.batch("x_ego", x_ego, model.n_ego, xr.shape[0])
    A = model.jacobians(xr, xe, dt)[0]
    return A, (_sensor_jacobian(H, xr, xe) if isinstance(H, Sensor) else H)


def analyze(model: Any, x_rel: Any, x_ego: Any, dt: Any, H: Any, W: Any = None, blocks: int | None = None,
            form: Form = "local", rtol: float | None = None, *, directions: bool = True) -> ObservabilityReport:
    """Observability of *model* at given states (sec_numerical_observability_analysis).

    Parameters
    ----------
    model : RelativeModel
        The compiled relative model.
    x_rel, x_ego : array_like
        ``form="local"`` (the paper's): states (N, n) and ego states (N, n_ego); A_k is the
        model's Jacobian there and the report has batch shape (N,). ``form="time_varying"``:
        trajectories (K, N, n) and (K, N, n_ego), the states at steps 0 … K-1; the report has
        batch shape (K - blocks + 1, N) (see :func:`time_varying_observability_matrix`).
    dt : float or array_like
        The step (s): scalar or (N,) (local); scalar, (K,) or (K, N) (time-varying: ``dt[k]``
        is the step from k to k + 1, one index earlier than the filters' ``run_filter`` and
        :func:`~egotrack.analysis.bounds.pcrb`, whose ``dt[k]`` is the step into k: pass their
        ``dt[1:]`` here, padded with any last value).
    H : array_like or Sensor
        A (m, n) measurement matrix, (N, m, n) per track (local form), or a
        :class:`~egotrack.sensors.Sensor` whose Jacobian is evaluated at the states (with the ego
        state if the sensor needs it).
    W : array_like, optional
        The measurement covariance of the Gramian Oᵀ diag(W, …, W)⁻¹ O; default the identity
        (the paper's normalisation of tab_estimation_errors); ``sensor.R`` gives the stochastic
        Gramian of that sensor.
    blocks : int, optional
        Blocks of the observability matrix (default: enough for rank n).
    form : str
        ``"local"`` or ``"time_varying"``.
    rtol : float, optional
        Relative tolerance of the rank decision.
    directions : bool
        Also the singular vectors (the weakest and unobservable directions); False: singular
        values only (determinant, rank, condition), in about half the time.

    Returns
    -------
    ObservabilityReport
        Determinant, rank, singular values, condition and the weakest directions per state.

    Raises
    ------
    InputError
        For inconsistent shapes, non-finite entries or a W that is not positive definite.

    Examples
    --------
    >>> import numpy as np, egotrack as et
    >>> from egotrack.analysis.observability import analyze
    >>> m = et.relative_model("B")
    >>> x = np.array([[20.0, 1.0, 10.0, 0.0, 0.0, 0.0]]); ego = np.array([[0, 0, 0, 0.1, 12.0, 0]])
    >>> rep = analyze(m, x, ego, 0.04, et.sensors.relative_position(m, 1.0))
    >>> round(float(rep.determinant[0] / 0.04**12))   # 960400 dt^12, the paper's value for A and B
    960400
    """
    if not hasattr(model, "jacobians") or not hasattr(model, "state_names"):
        raise InputError(f"model: expected a RelativeModel, got {type(model).__name__}")
    n, n_ego = model.n, model.n_ego
    if form == "local":
        A, h = local_linearization(model, x_rel, x_ego, dt, H)
        O = observability_matrix(A, h, blocks)
    elif form == "time_varying":
        xr = _array("x_rel", x_rel, (3,))
        xe = _array("x_ego", x_ego, (3,))
        if xr.shape[-1] != n:
            raise InputError(f"x_rel: expected shape (K, N, {n}), got {xr.shape}")
        if xe.shape != (*xr.shape[:2], n_ego):
            raise InputError(f"x_ego: expected shape ({xr.shape[0]}, {xr.shape[1]}, {n_ego}), got {xe.shape}")
        K, N = xr.shape[:2]
        steps = np.asarray(dt, dtype=float)
        if steps.ndim == 1 and steps.shape == (K,):
            steps = np.repeat(steps[:, None], N, axis=1)
        elif steps.ndim != 0 and steps.shape != (K, N):
            raise InputError(f"dt: expected a scalar, shape ({K},) or ({K}, {N}), got {steps.shape}")
        flat_dt = np.broadcast_to(steps, (K, N)).reshape(K * N)
        flat_r, flat_e = xr.reshape(K * N, n), xe.reshape(K * N, n_ego)
        A = model.jacobians(flat_r, flat_e, flat_dt)[0].reshape(K, N, n, n)
        if isinstance(H, Sensor):
            h = _sensor_jacobian(H, flat_r, flat_e)
            h = h.reshape(K, N, *h.shape[1:])
        else:
            h = H
        O = time_varying_observability_matrix(A, h, blocks)
    else:
        raise InputError(f"form: expected 'local' or 'time_varying', got {form!r}")
    m, w_shape = np.shape(h)[-2], np.shape(W)
    if W is not None and len(w_shape) in (2, 3) and w_shape[-1] == w_shape[-2] != m:
        raise InputError(f"W: expected shape ({m}, {m}) (or (N, {m}, {m})) for the {m} measurement rows of H, "
                         f"got {np.shape(W)}")
    return observability_report(O, W, model.state_names, rtol, directions=directions,
                                compiled=getattr(model, "backend", None) == "numba")


__all__ = [
    "ObservabilityReport", "analyze", "describe_direction", "gramian", "local_linearization",
    "observability_matrix", "observability_report", "time_varying_observability_matrix",
]
