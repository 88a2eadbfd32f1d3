"""The interacting multiple model (IMM) filter over relative models, batched over N tracks.

The IMM of Blom and Bar-Shalom (IEEE TAC 33(8), 1988), as written in Bar-Shalom, Li and
Kirubarajan, *Estimation with Applications to Tracking and Navigation* (2001), sec. 11.6.6:
M mode-matched EKFs (:class:`~egotrack.filters.ExtendedKalmanFilter` over relative models)
and a Markov chain over the modes, ``p_ij = P(mode j at k+1 | mode i at k)``.

``predict`` (one cycle's first half):

1. predicted mode probabilities ``c_j = sum_i p_ij mu_i`` and mixing probabilities
   ``mu_i|j = p_ij mu_i / c_j`` (11.6.6-6, -7);
2. mixed initial condition of each mode, the moment-matched mixture of the modes' estimates in
   mode j's state space (11.6.6-8, -9; :func:`egotrack.filters.mixture.moment_match`);
3. each mode's EKF prediction from it.

``update`` (the second half): each mode's EKF update with its likelihood
``Lambda_j = N(nu_j; 0, S_j)`` (11.6.6-12), mode probabilities
``mu_j = Lambda_j c_j / sum_l Lambda_l c_l`` (11.6.6-15, in logarithms), and the combined
estimate (11.6.6-16, -17).

**Modes with different state spaces.** Mode i's estimate enters mode j's mixing (and the
combined output) through :mod:`egotrack.filters.conversion`: mean by the exact map between
the two models, covariance to first order (J P J^T, plus the ego's uncertainty where the map
depends on the ego). The output state space (``x``, ``P`` of the IMM's state) is that of one
mode (``output``, default the first). Modes that share a state space (C with two noise levels,
or a model in its two variants) need no conversion at all.

**Sensors.** A sensor is compiled for one model's state. :meth:`InteractingMultipleModel.update`
takes a :class:`ModeSensors` (one sensor per mode; build it with
:meth:`InteractingMultipleModel.sensor` from a factory such as
``lambda model: relative_position(model, 0.5)``), a sequence of M sensors, or a single sensor
when every mode shares its state space.

**The measurement result.** ``update`` returns an :class:`IMMUpdate`: ``innovation``, ``S`` and
``nis`` of the moment-matched predictive measurement mixture (weights ``c_j``),
``log_likelihood`` the logarithm of the exact mixture density ``sum_j c_j Lambda_j`` (what an
association step compares), and ``modes`` the modes' own updates. With one mode (or M
identical modes) every number equals the EKF's.

The Markov matrix is applied once per prediction whatever the step (a per-step matrix, as in
the reference); choose it for the nominal step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .. import validation as check
from .._batched_solve import quadratic_forms
from ..compiled.relative import RelativeModel
from ..errors import InputError
from ..geometry import angle_mask, wrap_angle
from ..sensors import Sensor
from . import _imm_update
from .conversion import StateConversion, state_conversion
from .conversion import conversion_order as conversion_order_checked
from .core import Gaussian, History, Update, frozen, produced, trusted
from .ekf import ExtendedKalmanFilter, MeasurementPrediction, RelativeProcess, ego_arrays, refuse_lone_covariance
from .mixture import components, heading_symmetry, moment_match

#: Rows of a Markov matrix and probability vectors must sum to one within this.
PROBABILITY_TOLERANCE = 1e-9


def markov_matrix(name: str, value, modes: int) -> np.ndarray:
    """A validated (modes, modes) Markov matrix: finite entries in [0, 1], rows summing to one.

    Parameters
    ----------
    name : str
        The argument's name (for the error).
    value : array_like
        The matrix, ``value[i, j] = P(mode j next | mode i now)``.
    modes : int
        The number of modes.

    Returns
    -------
    numpy.ndarray
        A read-only float copy, each row renormalised to sum to exactly one.

    Raises
    ------
    InputError
        If the shape, an entry or a row sum is wrong.
    """
    arr = check.numbers(name, value)
    if arr.shape != (modes, modes):
        raise InputError(f"{name}: expected a ({modes}, {modes}) Markov matrix (one row and column per mode), "
                         f"got shape {arr.shape}")
    for i, row in enumerate(arr):
        check_probabilities(f"{name}[{i}]", row)
    arr = arr / arr.sum(axis=1, keepdims=True)
    arr.flags.writeable = False
    return arr


def mode_probabilities(name: str, value, modes: int, n: int | None = None) -> np.ndarray:
    """Validated mode probabilities, (modes,) or (n, modes): finite, in [0, 1], summing to one.

    Returns a float array of shape (modes,) or (n, modes) (renormalised); raises
    :class:`~egotrack.errors.InputError` naming *name* otherwise."""
    arr = check.numbers(name, value)
    if arr.shape != (modes,) and (n is None or arr.shape != (n, modes)):
        want = f"({modes},)" + ("" if n is None else f" or ({n}, {modes})")
        raise InputError(f"{name}: expected mode probabilities of shape {want}, got {arr.shape}")
    rows = np.atleast_2d(arr)
    bad = first_bad_probabilities(rows)
    if bad is not None:
        check_probabilities(name if arr.ndim == 1 else f"{name}[{bad[0]}]", rows[bad])
    return arr / arr.sum(axis=-1, keepdims=True)


def first_bad_probabilities(rows: np.ndarray) -> tuple[int, ...] | None:
    """The index (over the leading axes) of the first row of *rows* (..., M) that the rule of
    :func:`mode_probabilities` refuses (finite, in [0, 1], summing to one), or None: the rule
    applied to every row at once; :func:`check_probabilities` then says what is wrong with that row."""
    ok = np.all(np.isfinite(rows) & (rows >= 0) & (rows <= 1), axis=-1)
    ok &= np.abs(np.where(ok[..., None], rows, 0.0).sum(axis=-1) - 1.0) <= PROBABILITY_TOLERANCE
    bad = np.argwhere(~ok)
    return None if not bad.size else tuple(int(v) for v in bad[0])


def check_probabilities(name: str, row: np.ndarray) -> None:
    """Raise InputError naming *name* unless *row* is finite probabilities in [0, 1] summing to one."""
    if not np.all(np.isfinite(row)) or np.any(row < 0) or np.any(row > 1):
        raise InputError(f"{name}: probabilities must be finite and in [0, 1], got {row.tolist()}")
    if abs(row.sum() - 1.0) > PROBABILITY_TOLERANCE:
        raise InputError(f"{name}: probabilities must sum to 1, got {row.tolist()} (sum {row.sum():.12g})")


@dataclass(frozen=True, kw_only=True, eq=False)
class IMMState(Gaussian):
    """N tracks of an IMM: the combined estimate ``x`` (N, n), ``P`` (N, n, n) in the output
    state space (a :class:`Gaussian`, so it goes wherever an estimate goes), the modes' own
    estimates ``modes`` (M Gaussians, each in its mode's state space) and
    ``mode_probabilities`` (N, M)."""

    modes: tuple[Gaussian, ...]
    mode_probabilities: np.ndarray

    def take(self, index) -> IMMState:
        """The tracks at *index* (integer indices or a boolean mask)."""
        mu = np.array(self.mode_probabilities[index])
        return _state(np.array(self.x[index]), np.array(self.P[index]), tuple(m.take(index) for m in self.modes),
                      mu, self.checked, self.state_space)

    @classmethod
    def concatenate(cls, states: Sequence[IMMState]) -> IMMState:
        """The tracks of *states* (IMM states of the same IMM), one after the other."""
        states = list(states)
        if not states or not all(isinstance(s, IMMState) for s in states) \
                or len({len(s.modes) for s in states}) != 1:
            raise InputError("states: expected a non-empty sequence of IMMStates with the same modes")
        modes = tuple(Gaussian.concatenate([s.modes[j] for s in states]) for j in range(len(states[0].modes)))
        combined = Gaussian.concatenate(states)  # (new arrays; refuses estimates of two state spaces)
        return _state(combined.x, combined.P, modes,
                      np.concatenate([s.mode_probabilities for s in states]), all(s.checked for s in states),
                      combined.state_space)


def _in_spaces(state: IMMState, imm: InteractingMultipleModel) -> bool:
    """Whether *state*'s combined estimate and modes are in *imm*'s state spaces (or unknown ones)."""
    if state.state_space not in (None, imm.state_space):
        return False
    return all(g.state_space in (None, mm.state_space) for g, mm in zip(state.modes, imm.models, strict=True))


def _state(x, P, modes, mu, checked: bool, space: str | None = None) -> IMMState:
    """An IMMState of these arrays in the output state space *space*; *checked*: the IMM's own."""
    state = IMMState(x, P, modes=tuple(modes), mode_probabilities=mu, state_space=space)
    if checked:  # the IMM's own arrays: frozen and trusted (the constructor drops a checked flag)
        for a in (x, P, mu):
            a.flags.writeable = False
        object.__setattr__(state, "checked", True)
    return state


def _mixture_update(c, ll, mask, z, pred, S_modes, status_modes, angles, from_innovation):
    """The NumPy form (the reference) of :func:`._imm_update.mixture_update`, the IMM update's
    step after the modes' own updates: the same arguments and results."""
    z_arr = np.where(mask[:, None], z, 0.0)
    if from_innovation:  # each mode's predicted measurement from its innovation (z - h(x), angles wrapped)
        if not np.all(np.isfinite(pred[mask])):
            return (False,) + (None,) * 7
        pred = np.where(mask[:, None, None], z_arr[:, None, :] - pred, 0.0)
    used = mask & np.any(np.isfinite(ll), axis=1)
    with np.errstate(divide="ignore"):
        log_joint = np.log(c) + np.where(np.isfinite(ll), ll, -np.inf)
    top = np.max(np.where(used[:, None], log_joint, 0.0), axis=1, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        joint = np.exp(log_joint - top)
        total = joint.sum(axis=1, keepdims=True)
        mu = np.where(used[:, None], joint / total, c)
        log_likelihood = np.where(used, top[:, 0] + np.log(total[:, 0]), np.nan)
    angle_z = tuple(int(i) for i in np.flatnonzero(angles))
    z_mix, S = moment_match(c, pred, S_modes, angle_indices=angle_z)
    innov = np.where(used[:, None], z_arr - z_mix, 0.0)
    for i in angle_z:
        innov[:, i] = wrap_angle(innov[:, i])
    nis = np.full(used.shape, np.nan)
    rows = np.flatnonzero(used)
    nis[rows] = quadratic_forms(S, innov, rows)  # NaN where NumPy finds S singular, for that track alone
    innov[~used] = np.nan
    return True, mu, log_likelihood, innov, S, nis, used, status_modes.max(axis=1).astype(np.int8)


@dataclass(frozen=True, kw_only=True, eq=False)
class IMMUpdate(Update):
    """An :class:`~egotrack.filters.Update` whose ``state`` is an :class:`IMMState`; the
    measurement fields describe the mixture (module docstring); ``modes`` are the M modes' own
    updates."""

    modes: tuple[Update, ...] = field(repr=False)


@dataclass(frozen=True, kw_only=True, eq=False)
class IMMHistory(History):
    """A :class:`~egotrack.filters.History` of the combined estimates, with the mode probabilities
    ``mode_probabilities`` (K, N, M) and each mode's own estimates ``mode_x`` (M arrays
    (K, N, n_j)) and ``mode_cov`` (M arrays (K, N, n_j, n_j), None if not recorded)."""

    mode_probabilities: np.ndarray
    mode_x: tuple[np.ndarray, ...]
    mode_cov: tuple[np.ndarray, ...] | None


@dataclass(frozen=True)
class ModeSensors:
    """One sensor per IMM mode, all measuring the same quantities (same components, noise and
    angle components). ``name``, ``component_names``, ``dim``, ``R``, ``angle_components`` and
    ``n_aux`` are the common ones, so gating code can treat it like a :class:`Sensor`."""

    sensors: tuple[Sensor, ...]

    def __post_init__(self) -> None:
        first = self.sensors[0] if self.sensors else None
        if first is None or not all(isinstance(s, Sensor) for s in self.sensors):
            raise InputError("sensors: expected one Sensor per mode")
        for j, s in enumerate(self.sensors):
            if (s.component_names != first.component_names or s.angle_components != first.angle_components
                    or not np.allclose(s.R, first.R, rtol=1e-12, atol=0.0)):
                raise InputError(f"sensors[{j}]: {s.name!r} measures {s.component_names} with R {s.R.tolist()}, "
                                 f"sensors[0] {first.component_names} with R {first.R.tolist()}: the modes' sensors "
                                 "must measure the same quantities with the same noise")

    @property
    def name(self) -> str:
        return self.sensors[0].name

    @property
    def component_names(self) -> tuple[str, ...]:
        return self.sensors[0].component_names

    @property
    def dim(self) -> int:
        return self.sensors[0].dim

    @property
    def R(self) -> np.ndarray:
        return self.sensors[0].R

    @property
    def angle_components(self) -> tuple[int, ...]:
        return self.sensors[0].angle_components

    @property
    def n_aux(self) -> int:
        return max(s.n_aux for s in self.sensors)


class InteractingMultipleModel:
    """Batched IMM over relative-model EKFs (see the module docstring).

    Parameters
    ----------
    filters : sequence of ExtendedKalmanFilter
        The modes: EKFs over :class:`~egotrack.filters.RelativeProcess` es with the same ego
        model (e.g. ``relative_ekf(model_B, V_B)``, ``relative_ekf(model_C, V_C)``).
    markov : array_like, shape (M, M)
        ``markov[i, j] = P(mode j at k+1 | mode i at k)``: entries in [0, 1], rows summing to 1.
    initial_probabilities : array_like, shape (M,), optional
        The mode probabilities a new track starts with (default: uniform).
    output : int
        The mode whose state space the combined estimate is given in (default 0).
    conversion_order : int
        The order of the moments of an estimate converted between modes' state spaces
        (:func:`~egotrack.filters.conversion.state_conversion`): 2 (default) or 1.

    Raises
    ------
    InputError
        On a filter that is not a relative-model EKF, a bad matrix or probability vector, or a
        conversion order other than 1 or 2.
    ModelError
        If two modes' state spaces cannot be converted into each other.

    Examples
    --------
    >>> import numpy as np
    >>> import egotrack as et
    >>> from egotrack.filters import relative_ekf
    >>> from egotrack.filters.imm import InteractingMultipleModel
    >>> C = et.relative_model("C")
    >>> quiet, agile = (relative_ekf(C, np.diag([s, 25 * s, 1.0, 25.0])) for s in (0.1, 1.0))
    >>> imm = InteractingMultipleModel([quiet, agile], [[0.95, 0.05], [0.05, 0.95]])
    >>> imm.n, imm.initial_probabilities.tolist()
    (6, [0.5, 0.5])
    """

    def __init__(self, filters: Sequence[ExtendedKalmanFilter], markov, initial_probabilities=None, *,
                 output: int = 0, conversion_order: int = 2):
        try:
            self.filters = tuple(filters)
        except TypeError:
            raise InputError(f"filters: expected a sequence of ExtendedKalmanFilters, got {type(filters).__name__}"
                             ) from None
        if not self.filters:
            raise InputError("filters: expected at least one mode (an ExtendedKalmanFilter over a relative model)")
        for j, f in enumerate(self.filters):
            if not isinstance(f, ExtendedKalmanFilter) or not isinstance(f.process, RelativeProcess):
                raise InputError(f"filters[{j}]: expected an ExtendedKalmanFilter over a relative model "
                                 f"(relative_ekf), got {type(f).__name__}")
        m = len(self.filters)
        self.models: tuple[RelativeModel, ...] = tuple(f.process.model for f in self.filters)
        self.markov = markov_matrix("markov", markov, m)
        mu0 = np.full(m, 1.0 / m) if initial_probabilities is None else \
            mode_probabilities("initial_probabilities", initial_probabilities, m)
        mu0.flags.writeable = False
        self.initial_probabilities = mu0
        if isinstance(output, bool) or not isinstance(output, int | np.integer) or not 0 <= output < m:
            raise InputError(f"output: expected the index of a mode, 0 .. {m - 1}, got {output!r}")
        self.output = int(output)
        self.model = self.models[self.output]
        self.n = self.model.n
        #: Width of the ego state the modes take.
        self.n_ego = self.model.n_ego
        self.angle_indices = self.model.angle_indices
        self.state_space = self.model.state_space
        #: The combined estimate's state space and each mode's: what a run of this IMM carries.
        self.spaces = (self.state_space, tuple(mm.state_space for mm in self.models))
        #: The order of the conversions' moments between state spaces (1 or 2).
        self.conversion_order = conversion_order_checked("conversion_order", conversion_order)
        # conversions[i][j]: mode i's state space into mode j's (identity within a state space)
        self._conversions: tuple[tuple[StateConversion, ...], ...] = tuple(
            tuple(state_conversion(a, b, self.conversion_order) for b in self.models) for a in self.models)
        #: Each mode's heading symmetry (:func:`~egotrack.filters.mixture.heading_symmetry`), or None.
        self.symmetries = tuple(heading_symmetry(mm.state_names) for mm in self.models)
        #: Moment matching, and the update's mixture step (:mod:`._imm_update`), in one compiled call
        #: each when every mode's filter runs on the numba backend (False: the NumPy forms).
        self.compiled = all(f.backend == "numba" for f in self.filters)

    @property
    def n_modes(self) -> int:
        return len(self.filters)

    def __repr__(self) -> str:
        return (f"InteractingMultipleModel({[mm.name for mm in self.models]}, output={self.output}, "
                f"markov={self.markov.tolist()})")

    # -- states ----------------------------------------------------------------------------

    def sensor(self, factory: Callable[[RelativeModel], Sensor]) -> ModeSensors:
        """One sensor per mode, ``factory(model)`` for each mode's model (e.g.
        ``lambda m: relative_position(m, 0.5)``); the same model gets the same sensor."""
        built: dict[int, Sensor] = {}
        return ModeSensors(tuple(built.setdefault(id(mm), factory(mm)) for mm in self.models))

    def _needs_ego(self, pairs) -> bool:
        return any(self._conversions[i][j].needs_ego for i, j in pairs)

    def _ego(self, x_ego, P_ego, n: int, needed: bool, names: tuple[str, str] = ("x_ego", "P_ego")
             ) -> tuple[np.ndarray, np.ndarray | None]:
        """The validated ego state for conversions (zeros where no conversion uses it); *names*:
        the arguments' names in the messages."""
        n_ego = self.model.n_ego
        if x_ego is None:
            if needed:
                raise InputError("x_ego: this IMM's modes live in state spaces whose conversion depends on the ego "
                                 "state; pass x_ego (and P_ego)")
            return np.zeros((n, n_ego)), None
        return ego_arrays(x_ego, P_ego, n_ego, n, need_covariance=False, names=names)  # a checked Gaussian as it is

    def _checked_ego(self, x_ego, P_ego, n: int, names: tuple[str, str] = ("x_ego", "P_ego")):
        """The ego arguments to hand on to the modes, conversions and sensors of one call: checked
        here once and passed as a checked Gaussian (so nothing below checks them again)."""
        if x_ego is None:
            return None, P_ego
        xe, pe = self._ego(x_ego, P_ego, n, False, names)
        return (xe, None) if pe is None else (trusted(xe, pe), None)

    def conversion(self, i: int, j: int) -> StateConversion:
        """The conversion of mode *i*'s state space into mode *j*'s."""
        return self._conversions[i][j]

    def _convert(self, i: int, j: int, mode: Gaussian, xe, pe, reference: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
        return self._conversions[i][j].moments(mode.x, mode.P, xe, pe, reference=reference)

    def combine(self, modes: Sequence[Gaussian], mu: np.ndarray, xe: np.ndarray, pe: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray]:
        """The combined estimate (x, P) in the output space of mode estimates *modes* with
        probabilities *mu* (N, M) (11.6.6-16, -17), on validated arrays (*xe* (N, n_ego) and *pe*
        or None: the ego for the conversions)."""
        o = self.output
        parts = [self._convert(i, o, mode, xe, pe, modes[o].x) for i, mode in enumerate(modes)]
        return moment_match(mu, components([p[0] for p in parts]), components([p[1] for p in parts]),
                            angle_indices=self.angle_indices, symmetry=self.symmetries[o], compiled=self.compiled)

    def initial_state(self, estimate: Gaussian | Sequence[Gaussian], probabilities=None, *, x_ego=None,
                      P_ego=None) -> IMMState:
        """The IMM state of new tracks.

        Parameters
        ----------
        estimate : Gaussian or sequence of Gaussian
            Either one Gaussian in the output state space (converted into every mode's), or one
            per mode, each in its mode's state space (e.g. each model's own
            :func:`~egotrack.filters.initialize_paper`).
        probabilities : array_like, optional
            (M,) or (N, M) mode probabilities (default: :attr:`initial_probabilities`).
        x_ego, P_ego : array_like, optional
            The ego state (N, n_ego) and covariance; needed where a conversion uses them.

        Returns
        -------
        IMMState

        Raises
        ------
        InputError
            On malformed estimates or probabilities.
        """
        m = self.n_modes
        if isinstance(estimate, Gaussian):
            base = self.filters[self.output].check_state(estimate)
            n = base.n_tracks
            xe, pe = self._ego(x_ego, P_ego, n, self._needs_ego((self.output, j) for j in range(m)))
            modes = []
            for j in range(m):
                x, P = self._convert(self.output, j, base, xe, pe)
                modes.append(frozen(np.array(x), np.array(P), self.models[j].state_space))
        else:
            try:
                ests = list(estimate)
            except TypeError:
                raise InputError(f"estimate: expected a Gaussian or one per mode, got {type(estimate).__name__}"
                                 ) from None
            if len(ests) != m:
                raise InputError(f"estimate: expected one Gaussian per mode ({m}), got {len(ests)}")
            modes = [frozen(np.array(g.x), np.array(g.P), f.state_space) for f, g in
                     ((f, f.check_state(e)) for f, e in zip(self.filters, ests, strict=True))]
            n = modes[0].n_tracks
            if any(g.n_tracks != n for g in modes):
                raise InputError(f"estimate: the modes' estimates have different numbers of tracks "
                                 f"{[g.n_tracks for g in modes]}")
            xe, pe = self._ego(x_ego, P_ego, n, self._needs_ego((j, self.output) for j in range(m)))
        mu = self.initial_probabilities if probabilities is None else \
            mode_probabilities("probabilities", probabilities, m, n)
        mu = np.array(np.broadcast_to(mu, (n, m)))
        x, P = self.combine(modes, mu, xe, pe)
        return _state(x, P, modes, mu, True, self.state_space)

    def check_state(self, state: Gaussian, x_ego=None, P_ego=None) -> IMMState:
        """*state* as a validated IMM state; a plain Gaussian in the output space is taken as new
        tracks (:meth:`initial_state` with the initial probabilities)."""
        if not isinstance(state, IMMState):
            return self.initial_state(state, x_ego=x_ego, P_ego=P_ego)
        m = self.n_modes
        if len(state.modes) != m:
            raise InputError(f"state: an IMM state of {len(state.modes)} modes, this IMM has {m}")
        if state.checked and state.x.shape[1:] == (self.n,) and _in_spaces(state, self):
            return state
        if state.state_space not in (None, self.state_space):
            raise InputError(f"state: an IMM state of another IMM (its estimate in state space {state.state_space}, "
                             f"this IMM's {self.state_space})")
        modes = tuple(f.check_state(g) for f, g in zip(self.filters, state.modes, strict=True))
        n = modes[0].n_tracks
        if any(g.n_tracks != n for g in modes):
            raise InputError(f"state.modes: one estimate of every track per mode, got {[g.n_tracks for g in modes]} "
                             "tracks")
        mu = mode_probabilities("state.mode_probabilities", state.mode_probabilities, m, n)
        if mu.shape != (n, m):
            raise InputError(f"state.mode_probabilities: expected shape ({n}, {m}), got {mu.shape}")
        x = check.batch("state.x", state.x, self.n, n)
        P = check.covariance("state.P", state.P, self.n, n)
        return IMMState(x, P, modes=modes, mode_probabilities=mu, state_space=self.state_space)

    # -- the cycle -------------------------------------------------------------------------

    def mix(self, state: IMMState, x_ego=None, P_ego=None) -> tuple[np.ndarray, tuple[Gaussian, ...]]:
        """Predicted mode probabilities c (N, M) and each mode's mixed initial condition
        (11.6.6-6 to -9), on a validated state."""
        m, mu = self.n_modes, state.mode_probabilities
        n = mu.shape[0]
        c = mu @ self.markov
        with np.errstate(invalid="ignore", divide="ignore"):
            w = self.markov[None] * mu[:, :, None] / c[:, None, :]  # (N, i, j) = mu_i|j
        empty = c <= 0  # a mode nobody can reach: keep its own estimate (its weight is zero)
        if np.any(empty):
            rows, cols = np.nonzero(empty)
            w[rows, :, cols] = 0.0
            w[rows, cols, cols] = 1.0
        xe, pe = self._ego(x_ego, P_ego, n, self._needs_ego((i, j) for i in range(m) for j in range(m)))
        mixed = []
        for j in range(m):
            parts = [self._convert(i, j, state.modes[i], xe, pe, state.modes[j].x) for i in range(m)]
            x0, P0 = moment_match(w[:, :, j], components([p[0] for p in parts]),
                                  components([p[1] for p in parts]), angle_indices=self.models[j].angle_indices,
                                  symmetry=self.symmetries[j], reference=np.full(n, j), compiled=self.compiled)
            mixed.append(frozen(x0, P0, self.models[j].state_space))
        return c, tuple(mixed)

    def predict(self, state: Gaussian, dt, x_ego=None, P_ego=None) -> IMMState:
        """Time update over per-track steps ``dt`` (scalar or (N,), s > 0): mixing, then each
        mode's EKF prediction (module docstring). A plain Gaussian is taken as new tracks."""
        state = self.check_state(state, x_ego, P_ego)
        x_ego, P_ego = self._checked_ego(x_ego, P_ego, state.n_tracks)
        c, modes = self._predicted_modes(state, dt, x_ego, P_ego)
        xe, pe = self._ego(x_ego, P_ego, state.n_tracks, self._needs_ego((i, self.output) for i in range(self.n_modes)))
        x, P = self.combine(modes, c, xe, pe)
        return _state(x, P, modes, c, True, self.state_space)

    def _predicted_modes(self, state: IMMState, dt, x_ego, P_ego) -> tuple[np.ndarray, tuple[Gaussian, ...]]:
        """The predicted mode probabilities c and each mode's prediction from its mixed initial
        condition, on a validated state and the ego as :meth:`_checked_ego` hands it on."""
        c, mixed = self.mix(state, x_ego, P_ego)
        return c, tuple(f.predict(g, dt, x_ego, P_ego) for f, g in zip(self.filters, mixed, strict=True))

    def _mode_sensors(self, sensor) -> tuple[Sensor, ...]:
        m = self.n_modes
        if isinstance(sensor, ModeSensors):
            sensors = sensor.sensors
        elif isinstance(sensor, Sensor):
            bad = [j for j, mm in enumerate(self.models) if sensor.state_space not in (None, mm.state_space)]
            if bad:
                raise InputError(f"sensor: {sensor.name!r} was built for one state space, but modes {bad} live in "
                                 "others; give one sensor per mode (imm.sensor(factory) or a sequence)")
            return (sensor,) * m
        elif isinstance(sensor, Sequence) and not isinstance(sensor, str):
            sensors = ModeSensors(tuple(sensor)).sensors
        else:
            raise InputError(f"sensor: expected a Sensor, ModeSensors or one Sensor per mode, got "
                             f"{type(sensor).__name__}")
        if len(sensors) != m:
            raise InputError(f"sensor: expected one sensor per mode ({m}), got {len(sensors)}")
        return sensors

    def _measurement_mixture(self, preds: Sequence[MeasurementPrediction], c: np.ndarray,
                             angle_components: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        return moment_match(c, components([p.z for p in preds]), components([p.S for p in preds]),
                            angle_indices=angle_components, compiled=self.compiled)

    def predict_measurement(self, state: Gaussian, sensor, x_ego=None, P_ego=None) -> MeasurementPrediction:
        """The mixture's predicted measurement and innovation covariance (for gating).

        Parameters
        ----------
        state : IMMState
            The predicted IMM state (a plain Gaussian is taken as new tracks).
        sensor : Sensor, ModeSensors or sequence of Sensor
            See the module docstring.
        x_ego, P_ego : array_like, optional
            The ego state and covariance, for sensors (and conversions) that use them.

        Returns
        -------
        MeasurementPrediction
            ``z`` = sum_j c_j z_j, ``S`` = sum_j c_j (S_j + (z_j - z)(z_j - z)^T) (the S the
            update's NIS uses), ``H`` the output mode's sensor Jacobian at the combined estimate.

        Raises
        ------
        InputError
            On a sensor for the wrong models or malformed arguments.
        """
        sensors = self._mode_sensors(sensor)
        state = self.check_state(state, x_ego, P_ego)
        x_ego, P_ego = self._checked_ego(x_ego, P_ego, state.n_tracks)
        preds = [f.predict_measurement(g, s, x_ego, P_ego)
                 for f, g, s in zip(self.filters, state.modes, sensors, strict=True)]
        z, S = self._measurement_mixture(preds, state.mode_probabilities, sensors[0].angle_components)
        out = sensors[self.output]
        aux = (x_ego.x if isinstance(x_ego, Gaussian) else x_ego) if out.n_aux else None
        H = out.evaluate(state.x, aux)[1]
        return MeasurementPrediction(z, S, H)

    def update(self, state: Gaussian, z, sensor, x_ego=None, P_ego=None, mask=None) -> IMMUpdate:
        """Measurement update: each mode's EKF update, the mode probabilities (11.6.6-15), the
        combined estimate; tracks whose ``mask`` is False keep their prediction and mode
        probabilities (module docstring for the sensor and the returned fields)."""
        sensors = self._mode_sensors(sensor)
        state = self.check_state(state, x_ego, P_ego)
        x_ego, P_ego = self._checked_ego(x_ego, P_ego, state.n_tracks)
        return self._update(state.modes, state.mode_probabilities, z, sensors, x_ego, P_ego, mask)

    def _update(self, priors: Sequence[Gaussian], c: np.ndarray, z, sensors: Sequence[Sensor], x_ego, P_ego,
                mask) -> IMMUpdate:
        """:meth:`update` of the modes' predictions *priors* with the predicted mode probabilities
        *c* (N, M), the sensors as :meth:`_mode_sensors` gives them and the ego as
        :meth:`_checked_ego` hands it on."""
        n, m = c.shape
        per_mode = list(zip(self.filters, priors, sensors, strict=True))
        ups = tuple(f.update(g, z, s, x_ego, P_ego, mask) for f, g, s in per_mode)
        mask = ups[0].mask
        z_arr = np.asarray(z, dtype=float)  # validated by the modes' updates (complex refused there)
        ll = np.stack([u.log_likelihood for u in ups], axis=1)  # (N, M); NaN where a mode left its prior
        S_modes = components([u.S for u in ups])
        status_modes = np.stack([np.zeros(n, dtype=np.int8) if u.status is None else u.status for u in ups], axis=1)
        angles = angle_mask(sensors[0].dim, tuple(sensors[0].angle_components))
        update = _imm_update.mixture_update if self.compiled else _mixture_update
        complete, *out = update(c, ll, mask, z_arr, components([u.innovation for u in ups]), S_modes, status_modes,
                                angles, True)
        if not complete:  # a mode left a track at its prior: ask the modes (the rare path)
            preds = [f.predict_measurement(g, s, x_ego, P_ego) for f, g, s in per_mode]
            _, *out = update(c, ll, mask, z_arr, components([p.z for p in preds]), components([p.S for p in preds]),
                             status_modes, angles, False)
        mu, log_likelihood, innov, S, nis, used, status = out
        modes = tuple(u.state for u in ups)
        xe, pe = self._ego(x_ego, P_ego, n, self._needs_ego((i, self.output) for i in range(m)))
        x, P = self.combine(modes, mu, xe, pe)
        return IMMUpdate(_state(x, P, modes, mu, True, self.state_space), innov, S, nis, log_likelihood, used, status,
                         modes=ups)

    def merge(self, components: IMMState, weights, counts, x_ego=None, P_ego=None) -> IMMState:
        """N tracks' alternatives merged into one IMM state each (the JPDA combination of
        :mod:`egotrack.tracking`; Bar-Shalom, Willett and Tian, *Tracking and Data Fusion*, 2011,
        IMM-JPDA): ``components`` holds ``counts[t]`` alternatives of track t one after the other
        with weights ``weights`` (summing to 1 per track). Mode j's probability is
        sum_a w_a mu_j^a and its estimate the moment-matched mixture of the alternatives' mode-j
        estimates with the weights w_a mu_j^a.

        Parameters
        ----------
        components : IMMState
            sum(counts) alternatives.
        weights : array_like, shape (sum(counts),)
        counts : array_like of int, shape (N,), each >= 1
        x_ego, P_ego : array_like, optional
            The ego state of the N tracks, (N, n_ego), where the output's conversion needs it.

        Returns
        -------
        IMMState
            N tracks.

        Raises
        ------
        InputError
            If the shapes do not fit, the counts are not integers, or the weights are not finite,
            >= 0 and summing to 1 per track.
        """
        comps = self.check_state(components)
        cnt = np.asarray(counts)
        if cnt.dtype.kind not in "iu":
            raise InputError(f"counts: expected integers (each track's number of alternatives), got {cnt.dtype}")
        w = check.numbers("weights", weights)
        if cnt.ndim != 1 or np.any(cnt < 1) or cnt.sum() != comps.n_tracks or w.shape != (comps.n_tracks,):
            raise InputError(f"counts, weights: expected counts >= 1 summing to the {comps.n_tracks} components and "
                             f"one weight each, got counts of shape {cnt.shape} (sum {cnt.sum()}) and weights "
                             f"{w.shape}")
        bad = np.flatnonzero(~(np.isfinite(w) & (w >= 0)))
        if bad.size:
            raise InputError(f"weights: expected finite weights >= 0, got {float(w[bad[0]])!r} for component "
                             f"{int(bad[0])}")
        sums = np.add.reduceat(w, np.r_[0, np.cumsum(cnt)[:-1]]) if cnt.size else np.zeros(0)
        off = np.flatnonzero(np.abs(sums - 1.0) > PROBABILITY_TOLERANCE * cnt)
        if off.size:
            raise InputError(f"weights: expected each track's weights to sum to 1, track {int(off[0])}'s sum to "
                             f"{float(sums[off[0]]):.12g}")
        n, k = cnt.size, int(cnt.max())
        starts = np.r_[0, np.cumsum(cnt)[:-1]]
        owner = np.repeat(np.arange(n), cnt)
        slot = np.arange(cnt.sum()) - np.repeat(starts, cnt)
        index = np.repeat(starts[:, None], k, axis=1)  # padding: zero-weight copies of the first
        index[owner, slot] = np.arange(cnt.sum())
        beta = np.zeros((n, k))
        beta[owner, slot] = w
        joint = beta[:, :, None] * comps.mode_probabilities[index]  # (N, K, M)
        mu = joint.sum(axis=1)
        modes = []
        for j, g in enumerate(comps.modes):
            with np.errstate(invalid="ignore", divide="ignore"):
                wj = np.where(mu[:, j:j + 1] > 0, joint[:, :, j] / mu[:, j:j + 1], beta)
            x, P = moment_match(wj, g.x[index], g.P[index], angle_indices=self.models[j].angle_indices,
                                symmetry=self.symmetries[j], reference=np.zeros(n, dtype=int), compiled=self.compiled)
            modes.append(frozen(x, P, self.models[j].state_space))
        mu = mu / mu.sum(axis=1, keepdims=True)
        xe, pe = self._ego(x_ego, P_ego, n, self._needs_ego((i, self.output) for i in range(self.n_modes)))
        x, P = self.combine(modes, mu, xe, pe)
        return _state(x, P, modes, mu, True, self.state_space)

    def step(self, state: Gaussian, dt, z, sensor, x_ego=None, P_ego=None, *, x_ego_z=None, P_ego_z=None,
             mask=None) -> IMMUpdate:
        """:meth:`predict` over *dt* (ego at the start of the step) then :meth:`update` with *z* (the ego
        at the measurement ``x_ego_z``, ``P_ego_z``; default the prediction's): the same numbers,
        without the combined prediction that the update does not use, and each ego checked once."""
        sensors = self._mode_sensors(sensor)
        state = self.check_state(state, x_ego, P_ego)
        n = state.n_tracks
        xp, pp = self._checked_ego(x_ego, P_ego, n)
        refuse_lone_covariance(x_ego_z, P_ego_z)
        xu, pu = (xp, pp) if x_ego_z is None else self._checked_ego(x_ego_z, P_ego_z, n, ("x_ego_z", "P_ego_z"))
        c, modes = self._predicted_modes(state, dt, xp, pp)
        return self._update(modes, c, z, sensors, xu, pu, mask)

    def run(self, initial: Gaussian, dt, z, sensor, *, x_ego=None, P_ego=None, mask=None,
            record_covariance: bool = True) -> IMMHistory:
        """A whole sequence, as :func:`egotrack.filters.run_filter` (which calls this): ``initial`` at
        step 0 (an IMMState, or a Gaussian in the output space taken as new tracks), then for
        k = 1 .. K-1 :meth:`predict` over ``dt[k]`` with the ego at index k - 1 and :meth:`update`
        with ``z[k]`` and the ego at index k.

        Returns
        -------
        IMMHistory
            The combined estimates, NIS, log-likelihood, innovation and status of the mixture
            (as :class:`~egotrack.filters.History`), the mode probabilities (K, N, M) and each
            mode's own estimates; what :func:`egotrack.filters.imm_smoother.smooth_imm` needs.

        Raises
        ------
        InputError
            For malformed sequences (per-step arguments are checked by predict and update).
        """
        dts, z, masks = check.run_inputs(dt, z, mask, self._mode_sensors(sensor)[0].dim)
        k_steps, n, mdim = z.shape
        refuse_lone_covariance(x_ego, P_ego, ("x_ego", "P_ego"), "the ego estimate as both (or neither)")
        if x_ego is not None:  # the whole ego sequence checked once; each step then gets a checked Gaussian
            ne = self.n_ego
            x_ego = check.batch_per_step("x_ego", x_ego, ne, k_steps, n, one_for_all=True)
            if P_ego is not None:
                P_ego = check.covariance_per_step("P_ego", P_ego, ne, k_steps, n, one_for_all=True)
                egos = [trusted(x_ego[k], P_ego[k]) for k in range(k_steps)]
                x_ego, P_ego = egos, None
        if np.ndim(dt) == 1:  # one step for every track: a float per step (the filters' scalar path)
            dts = [float(v) for v in np.asarray(dt, dtype=float)]
        state = self.check_state(initial, None if x_ego is None else x_ego[0], None if P_ego is None else P_ego[0])
        if state.n_tracks != n:
            raise InputError(f"initial: {state.n_tracks} tracks, but z has {n}")
        m = self.n_modes
        xs = np.empty((k_steps, n, self.n))
        Ps = np.empty((k_steps, n, self.n, self.n)) if record_covariance else None
        mode_x = tuple(np.empty((k_steps, n, mm.n)) for mm in self.models)
        mode_cov = tuple(np.empty((k_steps, n, mm.n, mm.n)) for mm in self.models) if record_covariance else None
        mu = np.empty((k_steps, n, m))
        nis, ll = np.full((k_steps, n), np.nan), np.full((k_steps, n), np.nan)
        innov = np.full((k_steps, n, mdim), np.nan)
        status = np.zeros((k_steps, n), dtype=np.int8)

        def record(k: int, st: IMMState) -> None:
            xs[k], mu[k] = st.x, st.mode_probabilities
            if Ps is not None:
                Ps[k] = st.P
            for j, g in enumerate(st.modes):
                mode_x[j][k] = g.x
                if mode_cov is not None:
                    mode_cov[j][k] = g.P

        record(0, state)
        for k in range(1, k_steps):
            up = self.step(state, dts[k], z[k], sensor, None if x_ego is None else x_ego[k - 1],
                           None if P_ego is None else P_ego[k - 1], x_ego_z=None if x_ego is None else x_ego[k],
                           P_ego_z=None if P_ego is None else P_ego[k], mask=masks[k])
            state = up.state
            record(k, state)
            nis[k], ll[k], innov[k], status[k] = up.nis, up.log_likelihood, up.innovation, up.status
        return produced(IMMHistory(xs, Ps, nis, ll, innov, status, mode_probabilities=mu, mode_x=mode_x,
                                   mode_cov=mode_cov), self.spaces)


__all__ = ["PROBABILITY_TOLERANCE", "IMMHistory", "IMMState", "IMMUpdate", "InteractingMultipleModel", "ModeSensors",
           "markov_matrix", "mode_probabilities"]
