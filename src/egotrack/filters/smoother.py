"""The Rauch-Tung-Striebel fixed-interval smoother over any extended Kalman filter, batched.

After a forward pass (:func:`~egotrack.filters.run_filter`: filtered x_k, P_k), the RTS smoother
runs backwards (Rauch, Tung, Striebel 1965; Bar-Shalom, Li, Kirubarajan, sec. 8.6):

    C_k     = P_k A_{k+1}^T (P_{k+1|k})^-1
    x_{k|K} = x_k + C_k (x_{k+1|K} - x_{k+1|k})
    P_{k|K} = P_k + C_k (P_{k+1|K} - P_{k+1|k}) C_k^T

with the EKF's own prediction: ``x_{k+1|k}``, ``P_{k+1|k} = A P_k A^T + Q`` and the state
Jacobian ``A_{k+1}`` at the filtered x_k, all from the filter's process (``process.terms``, the
call its predict makes), so Q is exactly the filter's: B P_ego B^T + G V G^T for a relative model
(section "Solution"), the second-order terms and any ``extra_noise`` where the filter has them.
The predictions of all steps are computed in one batched call (they depend only on the
filtered estimates); only the backward recursion is a loop over steps. Angle components of the
difference are wrapped to (-pi, pi]. Steps without a measurement need no special case: there
the filtered estimate is the prediction. :func:`rts_backward` is the recursion alone, on given
moments (the smoother bound of :mod:`egotrack.analysis.bounds` runs it along the truth).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .. import validation as check
from .._batched_solve import solve as batched_solve
from .._records import ArrayRecord
from ..errors import InputError
from ..geometry import wrap_angle
from . import _rts_backward
from .core import Gaussian, full_array, is_produced, predict, run_space, symmetric, trusted, update
from .ekf import ExtendedKalmanFilter
from .mixture import difference
from .run import History, run_filter


@dataclass(frozen=True, eq=False)
class Smoothed(ArrayRecord):
    """Smoothed estimates over K steps for N tracks: x (K, N, n), P (K, N, n, n)."""

    x: np.ndarray
    P: np.ndarray


#: A predicted covariance whose smallest eigenvalue is below this fraction of its largest counts as
#: singular (:func:`smoother_gain`). Rounding leaves the zero eigenvalue of a rank-deficient converted
#: prediction near zero, of either sign (measured in the study, six trajectories: -2e-19 to 4e-19
#: of the largest, and the smallest regular ones 6e-6).
SINGULAR_RTOL = 1e-12


def smoother_gain(C: np.ndarray, P_pred: np.ndarray, compiled: bool = False) -> np.ndarray:
    """G = C P_pred^-1 from the solve P_pred G^T = C^T (P_pred symmetric); where P_pred is singular
    (a converted prediction can be: at zero speed C's velocity converts to a B velocity of rank
    one) its pseudo-inverse, which is exact there because C lies in the range of P_pred.

    Singular means numerically: the smallest eigenvalue below ``SINGULAR_RTOL`` of the largest.
    A solve with such a matrix does not fail but returns a gain of rounding noise (entries up to
    5.6e4, and a smoothed error of 30 m at step 0 where the filter had 1.6 m, in the study's IMM
    smoother). Row by row: no row's gain depends on the other rows of the batch. Rows that are not
    finite get NaN. ``compiled``: the solves in one compiled loop (:mod:`egotrack._batched_solve`,
    on the numba backend). The IMM smoother's gains; the RTS smoother's where a solve finds a
    prediction exactly singular (a component known exactly: it raised, found by review)."""
    finite = np.isfinite(P_pred).all(axis=(1, 2)) & np.isfinite(C).all(axis=(1, 2))
    regular = np.zeros(len(P_pred), dtype=bool)
    if np.any(finite):
        w = np.linalg.eigvalsh(P_pred[finite])  # ascending
        regular[finite] = w[:, 0] > SINGULAR_RTOL * np.abs(w[:, -1])
    Ct = np.swapaxes(C, 1, 2)
    if np.all(regular):
        return np.swapaxes(batched_solve(P_pred, Ct, compiled), 1, 2)
    G = np.full(C.shape, np.nan)
    G[regular] = np.swapaxes(batched_solve(P_pred[regular], Ct[regular], compiled), 1, 2)
    singular = finite & ~regular
    G[singular] = C[singular] @ np.linalg.pinv(P_pred[singular], rtol=SINGULAR_RTOL, hermitian=True)
    return G


def rts_backward(P: np.ndarray, P_pred: np.ndarray, A: np.ndarray, x: np.ndarray | None = None,
                 x_pred: np.ndarray | None = None, angle_indices: Sequence[int] | np.ndarray = (), *,
                 compiled: bool = False) -> tuple[np.ndarray | None, np.ndarray]:
    """The RTS backward recursion on given moments.

    Parameters
    ----------
    P : ndarray (K, N, n, n)
        Filtered covariances P_k.
    P_pred, A : ndarray (K - 1, N, n, n)
        Row k: the predicted covariance P_{k+1|k} and the Jacobian A_{k+1} of the step k -> k+1.
    x, x_pred : ndarray (K, N, n) and (K - 1, N, n), optional
        Filtered means and predicted means (row k: x_{k+1|k}); None: covariances only.
    angle_indices : sequence of int, or bool ndarray (N, n)
        Components wrapped to (-pi, pi]: the same for every track, or per track (tracks of
        several models smoothed together).
    compiled : bool
        The recursion in one compiled call (:mod:`._rts_backward`, for filters on the numba
        backend) instead of NumPy's loop; the same up to rounding.

    Returns
    -------
    (x_s, P_s)
        Smoothed means (None without *x*) and covariances, shaped like *x* and *P*.
    """
    P, x = np.asarray(P, dtype=float), None if x is None else np.asarray(x, dtype=float)
    K, n = P.shape[0], P.shape[2]
    angles = np.asarray(angle_indices)
    if angles.dtype != bool:
        mask = np.zeros(n, dtype=bool)
        mask[angles.astype(int)] = True
        angles = mask
    wrap = bool(np.any(angles))
    # C_k = P_k A^T P_pred^-1 = (P_pred^-1 A P_k)^T, P_pred symmetric: one batched solve.
    try:
        gain = np.swapaxes(batched_solve(P_pred, A @ P[:-1], compiled), -1, -2)
    except np.linalg.LinAlgError:  # a prediction exactly singular: its pseudo-inverse, row by row where needed
        cross, P_pred = np.broadcast_arrays(P[:-1] @ np.swapaxes(A, -1, -2), P_pred)
        gain = smoother_gain(cross.reshape(-1, n, n), P_pred.reshape(-1, n, n), compiled).reshape(cross.shape)
    if compiled:  # the arrays at their full shapes: the compiled loop checks nothing
        N = P.shape[1]
        means = [np.zeros((0, 0, 0))] * 2 if x is None else \
            [full_array(x, (K, N, n)), full_array(x_pred, (K - 1, N, n))]
        xs, Ps = _rts_backward.backward(full_array(P, P.shape), full_array(P_pred, (K - 1, N, n, n)),
                                        full_array(gain, (K - 1, N, n, n)), *means,
                                        full_array(angles, (N, n), bool))
        return (None if x is None else xs), symmetric(Ps)
    gain_t = np.swapaxes(gain, -1, -2)
    Ps = np.empty_like(P)
    Ps[-1] = P[-1]
    xs = None
    if x is not None:
        xs = np.empty_like(x)
        xs[-1] = x[-1]
    for k in range(K - 2, -1, -1):  # symmetrised once at the end: each step adds C (sym) C^T
        Ps[k] = P[k] + gain[k] @ (Ps[k + 1] - P_pred[k]) @ gain_t[k]
        if xs is not None:
            d = xs[k + 1] - x_pred[k]
            if wrap:
                d = np.where(angles, wrap_angle(d), d)
            xk = x[k] + np.einsum("nij,nj->ni", gain[k], d)
            xs[k] = np.where(angles, wrap_angle(xk), xk) if wrap else xk
    return xs, symmetric(Ps)


def step_grid(dt, K: int, N: int) -> np.ndarray:
    """The steps *dt* (a scalar, (K,) or (K, N), seconds) as a (K, N) array; ``dt[k]`` leads into
    step k, as in ``run_filter``. Values are checked where they are used (``dt[1:]``)."""
    dts = check.seconds("dt", dt, f"a number of seconds, or seconds of shape ({K},) or ({K}, {N})")
    if dts.shape not in ((), (K,), (K, N)):
        raise InputError(f"dt: expected a scalar or shape ({K},) or ({K}, {N}), got {dts.shape}")
    return np.broadcast_to(dts if dts.ndim == 2 else dts.reshape((K, 1) if dts.ndim else ()), (K, N))


def _egos(ekf: ExtendedKalmanFilter, x_ego, P_ego, K: int, N: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """x_ego (K·N, n_ego) and P_ego (K·N, n_ego, n_ego) flattened step by step, each checked per
    step and track first (so that a fault names both, not a flattened row); None where not given.
    A global model's filter takes none (or an empty one, as ``run_filter`` does)."""
    n_ego = ekf.process.n_ego
    if n_ego == 0:
        if (x_ego is not None and np.size(x_ego)) or (P_ego is not None and np.size(P_ego)):
            raise InputError("x_ego, P_ego: this filter's process takes no ego state (a global model); pass neither")
        return None, None
    xe = None if x_ego is None else \
        check.batch_per_step("x_ego", x_ego, n_ego, K, N, one_for_all=True).reshape(K * N, n_ego)
    pe = None if P_ego is None else \
        check.covariance_per_step("P_ego", P_ego, n_ego, K, N, one_for_all=True).reshape(K * N, n_ego, n_ego)
    return xe, pe


def _ego_rows(xe: np.ndarray | None, pe: np.ndarray | None, rows: int):
    """The first *rows* of the ego arrays :func:`_egos` checked, as the filter's calls take them:
    one trusted Gaussian where both are given (so that they are not checked once more), else the
    arrays themselves (None where not given)."""
    if xe is not None and pe is not None:
        return trusted(xe[:rows], pe[:rows]), None
    return (None if xe is None else xe[:rows]), (None if pe is None else pe[:rows])


def _predictions(ekf: ExtendedKalmanFilter, history: History, dt, x_ego, P_ego):
    """(x, P, x_pred, P_pred, A) of one forward pass: the filter's own predictions, in one batched call."""
    if not isinstance(ekf, ExtendedKalmanFilter):
        raise InputError(f"ekf: expected an ExtendedKalmanFilter, got {type(ekf).__name__}")
    if not isinstance(history, History) or history.P is None:
        raise InputError("history: expected a run_filter History with covariances (record_covariance=True)")
    x, P = history.x, history.P
    produced = is_produced(history)
    if not produced:  # a user's: any array-like (lists too), as numbers first
        x, P = check.numbers("history.x", x), check.numbers("history.P", P)
    if x.ndim != 3 or x.shape[2] != ekf.n or P.shape != (*x.shape, ekf.n):
        raise InputError(f"history: expected x (K, N, {ekf.n}) and P (K, N, {ekf.n}, {ekf.n}), "
                         f"got {x.shape} and {P.shape}")
    K, N, n = x.shape
    space = run_space(history)
    if isinstance(space, tuple):  # an IMM's run: its combined estimate's space (the output mode's)
        space = space[0]
    if space is not None and space != ekf.state_space:
        raise InputError(f"history: a run of another model's filter (state space {space}); this filter's is "
                         f"{ekf.state_space}")
    if not produced:  # a user's history: checked once, as any estimate a user hands in
        x = check.batch_per_step("history.x", x, n, K, N)
        P = check.covariance_per_step("history.P", P, n, K, N)
    steps = step_grid(dt, K, N)
    xe, pe = _egos(ekf, x_ego, P_ego, K, N)
    if K < 2:
        return x, P, x[:0], P[:0], P[:0]
    m = (K - 1) * N
    h = check.steps_per_step("dt", steps, K, N)[1:].reshape(m)  # a fault named by step and track
    flat = np.ascontiguousarray(x[:-1]).reshape(m, n)  # (finite: a run's own, or checked above)
    F, A, Q = ekf.process.terms(flat, h, *_ego_rows(xe, pe, m))
    pred = predict(F, A, P[:-1].reshape(m, n, n), Q, ekf.angle_indices)
    return x, P, pred.x.reshape(K - 1, N, n), pred.P.reshape(K - 1, N, n, n), A.reshape(K - 1, N, n, n)


def rts_smoother(ekf: ExtendedKalmanFilter, history: History, dt, *, x_ego=None, P_ego=None) -> Smoothed:
    """Smooth a forward pass of *ekf* (Rauch-Tung-Striebel, see the module docstring).

    Parameters
    ----------
    ekf : ExtendedKalmanFilter
        The filter that produced *history* (any model: relative or global).
    history : History
        Its forward pass over K steps: :func:`~egotrack.filters.run_filter` with
        ``record_covariance=True``.
    dt : float or array_like (K,) or (K, N)
        The steps the forward pass used (``dt[k]`` predicts into step k; ``dt[0]`` is unused).
    x_ego, P_ego : array_like (K, N, n_ego) and (K, N, n_ego, n_ego), optional
        The ego estimate the forward pass used (relative models): index k predicts out of step k.
        One per step for every track, (K, n_ego) and (K, n_ego, n_ego), or one P_ego
        (n_ego, n_ego) for all, as :func:`~egotrack.filters.run_filter` takes them.

    Returns
    -------
    Smoothed
        x (K, N, n) and P (K, N, n, n), the estimates given all K measurements.

    Raises
    ------
    InputError
        If the history has no covariances or an argument's shape does not match it.

    Examples
    --------
    >>> hist = run_filter(ekf, initial, dt, z, sensor, x_ego=xe, P_ego=pe)   # doctest: +SKIP
    >>> smooth = rts_smoother(ekf, hist, dt, x_ego=xe, P_ego=pe)              # doctest: +SKIP
    """
    return rts_smoother_many([(ekf, history, dt, x_ego, P_ego)])[0]


def rts_smoother_many(passes: Sequence[tuple]) -> list[Smoothed]:
    """:func:`rts_smoother` of several forward passes ``(ekf, history, dt, x_ego, P_ego)`` at once.

    Passes of the same length and state dimension (models A, B, C over one batch of tracks) share
    one backward loop, their tracks side by side with per-track angle components: the loop's
    cost is per step, not per track, so this is several times faster than one call each.
    """
    moments = [_predictions(*p) for p in passes]
    out: list[Smoothed | None] = [None] * len(passes)
    groups: dict[tuple[int, int], list[int]] = {}
    for i, (x, *_rest) in enumerate(moments):
        groups.setdefault((x.shape[0], x.shape[2]), []).append(i)
    for (K, n), members in groups.items():
        if K < 2:
            for i in members:
                out[i] = Smoothed(moments[i][0].copy(), moments[i][1].copy())
            continue
        sizes = [moments[i][0].shape[1] for i in members]
        angles = np.zeros((sum(sizes), n), dtype=bool)
        start = 0
        for i, size in zip(members, sizes, strict=True):
            angles[start:start + size, list(passes[i][0].angle_indices)] = True
            start += size
        x, P, x_pred, P_pred, A = (np.concatenate([moments[i][j] for i in members], axis=1) for j in range(5))
        xs, Ps = rts_backward(P, P_pred, A, x, x_pred, angles,
                              compiled=all(passes[i][0].backend == "numba" for i in members))
        start = 0
        for i, size in zip(members, sizes, strict=True):
            out[i] = Smoothed(xs[:, start:start + size], Ps[:, start:start + size])
            start += size
    return out


def check_trajectory(name: str, value, ekf: ExtendedKalmanFilter) -> np.ndarray:
    """*value* as a (K, N, n) array of finite states of *ekf*'s model (K >= 1), or an InputError
    naming *name* (and *ekf* checked to be an ExtendedKalmanFilter)."""
    if not isinstance(ekf, ExtendedKalmanFilter):
        raise InputError(f"ekf: expected an ExtendedKalmanFilter, got {type(ekf).__name__}")
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 3 or arr.shape[2] != ekf.n or arr.shape[0] < 1:
        raise InputError(f"{name}: expected shape (K, N, {ekf.n}), got {arr.shape}")
    check.batch_per_step(name, arr, ekf.n, arr.shape[0], arr.shape[1])  # a fault named by step and track
    return arr


@dataclass(frozen=True, eq=False)
class LinearizedPass(ArrayRecord):
    """A Kalman filter linearised about a nominal trajectory, K steps, N tracks: filtered ``x``
    (K, N, n) and ``P`` (K, N, n, n), predicted ``x_pred`` and ``P_pred`` (K - 1, N, ...; row k is
    step k + 1) and the Jacobians ``A`` (K - 1, N, n, n) of each step at the nominal."""

    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    A: np.ndarray


def linearized_pass(ekf: ExtendedKalmanFilter, nominal, dt, sensor, initial: Gaussian, *, z=None, x_ego=None,
                    P_ego=None, mask=None, _nominal: str = "nominal") -> LinearizedPass:
    """The filter *ekf* with every Jacobian, Q_k and R_k evaluated along the *nominal* trajectory.

    The time update is ``x_{k+1|k} = F(xbar_k) + A(xbar_k) (x_k - xbar_k)``, ``P_{k+1|k} = A P A^T +
    Q(xbar_k)``, and the measurement ``h(xbar_k) + H(xbar_k) (x - xbar_k)``; the equations are the
    filter's own (:mod:`egotrack.filters.core`, Joseph form). With ``z=None`` every innovation is
    zero and the means stay at the nominal: the covariances are then the posterior Cramér-Rao
    bound along the nominal (:func:`egotrack.analysis.bounds.pcrb`). With measurements it is one
    Gauss-Newton step of the smoother (:func:`iterated_rts_smoother`).

    Parameters
    ----------
    ekf : ExtendedKalmanFilter
        Its process gives F, A and Q, its measurement prediction h, H and R (with the ego's part).
    nominal : array_like (K, N, n)
        The trajectory the model is linearised about.
    dt : float or array_like (K,) or (K, N)
        Steps in s; ``dt[k]`` leads into step k.
    sensor : Sensor
        The measurement model.
    initial : Gaussian
        The estimate at step 0 (no update at step 0, as ``run_filter``).
    z : array_like (K, N, m), optional
        Measurements (non-finite allowed where *mask* is False); None: zero innovations.
    x_ego, P_ego : array_like (K, N, n_ego) and (K, N, n_ego, n_ego), optional
        The ego states the Jacobians are evaluated at and the ego covariance (relative models);
        also one per step for every track, as :func:`rts_smoother` takes them.
    mask : array_like (K, N) of bool, optional
        Steps that have a measurement (default all).

    Returns
    -------
    LinearizedPass

    Raises
    ------
    InputError
        On malformed arrays (shapes, non-finite entries, covariances that are not PSD).
    """
    nom = check_trajectory("nominal", nominal, ekf)
    K, N, n = nom.shape
    flat = nom.reshape(K * N, n)
    steps = step_grid(dt, K, N)
    masks = np.ones((K, N), dtype=bool) if mask is None else np.asarray(mask)
    if masks.shape != (K, N) or masks.dtype != bool:
        raise InputError(f"mask: expected a boolean array of shape ({K}, {N}), got {masks.dtype} {masks.shape}")
    xe, pe = _egos(ekf, x_ego, P_ego, K, N)
    start = ekf.check_state(initial)
    if start.n_tracks != N:
        raise InputError(f"initial: {start.n_tracks} tracks, but nominal has {N}")
    meas = ekf.predict_measurement(Gaussian(flat, np.zeros((K * N, n, n))), sensor, *_ego_rows(xe, pe, K * N))
    hz = meas.z.reshape(K, N, -1)
    H = meas.H.reshape(K, N, -1, n)
    R = meas.S.reshape(K, N, *meas.S.shape[1:])  # H 0 H^T + R (+ the ego's part): the effective R
    defined = np.isfinite(hz).all(axis=2) & np.isfinite(H).all(axis=(2, 3)) & np.isfinite(R).all(axis=(2, 3))
    undefined = masks & ~defined
    undefined[0] = False  # (no update at step 0)
    if undefined.any():  # a radar at range 0: a NaN bound or estimate from there on, without a word
        s, i = (int(v[0]) for v in np.nonzero(undefined))
        raise InputError(f"{_nominal}: the measurement and its Jacobian are not finite at step {s}, track {i} (a "
                         "radar at range 0?); mask that measurement out")
    if not defined.all():  # masked there (above): neutral rows, which the update does not use
        hz[~defined], H[~defined], R[~defined] = 0.0, 0.0, np.eye(R.shape[-1])
    if z is not None:
        zz = check.numbers("z", z)
        if zz.shape != hz.shape:
            raise InputError(f"z: expected shape {hz.shape}, got {zz.shape}")
        bad = masks & ~np.isfinite(zz).all(axis=2)
        bad[0] = False  # z[0] is not used (step 0 is the initial estimate), as in run_filter
        if bad.any():
            s, i = (int(v[0]) for v in np.nonzero(bad))
            raise InputError(f"z: non-finite measurement at step {s}, track {i}; mark it missing with mask")
        zz = np.where(masks[..., None], zz, 0.0)
    xs, Ps = np.empty((K, N, n)), np.empty((K, N, n, n))
    xs[0], Ps[0] = start.x, start.P
    x_pred, P_pred = np.empty((max(K - 1, 0), N, n)), np.empty((max(K - 1, 0), N, n, n))
    A = np.empty((max(K - 1, 0), N, n, n))
    if K > 1:
        m = (K - 1) * N
        h = check.steps_per_step("dt", steps, K, N)[1:].reshape(m)
        F_flat, A_flat, Q_flat = ekf.process.terms(flat[:m], h, *_ego_rows(xe, pe, m))
        F, A, Q = F_flat.reshape(K - 1, N, n), A_flat.reshape(K - 1, N, n, n), Q_flat.reshape(K - 1, N, n, n)
    angles = ekf.angle_indices
    for k in range(1, K):
        d = difference(xs[k - 1], nom[k - 1], angles)
        prior = predict(F[k - 1] + np.einsum("nij,nj->ni", A[k - 1], d), A[k - 1], Ps[k - 1], Q[k - 1], angles)
        x_pred[k - 1], P_pred[k - 1] = prior.x, prior.P
        if z is None:
            z_k = z_pred = hz[k]
        else:
            z_k = zz[k]
            z_pred = hz[k] + np.einsum("nij,nj->ni", H[k], difference(prior.x, nom[k], angles))
        post = update(prior, z_k, z_pred, H[k], R[k], masks[k], sensor.angle_components, angles)
        xs[k], Ps[k] = post.state.x, post.state.P
    return LinearizedPass(xs, Ps, x_pred, P_pred, A)


def iterated_rts_smoother(ekf: ExtendedKalmanFilter, initial: Gaussian, dt, z, sensor, *, x_ego=None, P_ego=None,
                          mask=None, iterations: int = 3, start: Smoothed | None = None) -> Smoothed:
    """The iterated extended RTS smoother (Bell 1994: Gauss-Newton on the whole trajectory).

    Starts from *start* (default: :func:`run_filter` and :func:`rts_smoother`), then *iterations*
    times linearises the model about the current smoothed trajectory, runs the linearised filter
    (:func:`linearized_pass`) and the RTS recursion. It removes the EKF-RTS smoother's error where
    the filter linearised about poor early estimates (an unknown initial heading or speed); each
    iteration costs about one filter pass. Arguments as :func:`~egotrack.filters.run_filter`.

    Returns
    -------
    Smoothed
        The last iteration's smoothed estimates.

    Raises
    ------
    InputError
        For ``iterations < 0`` or malformed arrays.
    """
    if isinstance(iterations, bool) or not isinstance(iterations, int | np.integer) or iterations < 0:
        raise InputError(f"iterations: expected an integer >= 0, got {iterations!r}")
    if start is None:
        if np.ndim(z) != 3:
            raise InputError(f"z: expected shape (K, N, m), got {np.shape(z)}")
        dt = np.array(step_grid(dt, *np.shape(z)[:2]))  # run_filter takes (K,) or (K, N)
        hist = run_filter(ekf, initial, dt, z, sensor, x_ego=x_ego, P_ego=P_ego, mask=mask)
        start = rts_smoother(ekf, hist, dt, x_ego=x_ego, P_ego=P_ego)
    nominal = start
    for _ in range(iterations):
        lp = linearized_pass(ekf, nominal.x, dt, sensor, initial, z=z, x_ego=x_ego, P_ego=P_ego, mask=mask)
        xs, Ps = rts_backward(lp.P, lp.P_pred, lp.A, lp.x, lp.x_pred, ekf.angle_indices,
                              compiled=ekf.backend == "numba") if lp.A.size else \
            (lp.x, lp.P)
        nominal = Smoothed(xs, Ps)
    return nominal


__all__ = ["LinearizedPass", "Smoothed", "check_trajectory", "iterated_rts_smoother", "linearized_pass", "rts_backward",
           "rts_smoother", "rts_smoother_many", "step_grid"]
