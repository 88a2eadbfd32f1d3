"""State conversion between relative models with different state spaces (for the IMM's mixing).

A relative state of model S is turned into the state of model T through egotrack's own maps
(eq_general_relative_state), at the same ego state:

    x_T = m_T( k_T^-1( kin_S( m_S^-1(x_S; ego) ) ); ego ),

``m_S^-1`` the inverse map of S (its relative state to S's global target state), ``kin_S`` the
target model's :class:`~egotrack.symbolic.models.Kinematics` (position, heading, yaw rate,
velocity and acceleration over ground) and ``k_T^-1`` the state of T's target model with
those kinematics (:func:`state_from_kinematics`):

* a Cartesian chain (white-noise acceleration, white-noise jerk) takes position, velocity and
  acceleration over ground (a chain of order 2 drops the acceleration);
* a heading model (CTRA, CTRV) takes the heading of the velocity, the yaw rate
  ``(v_x a_y - v_y a_x) / |v|^2``, the speed along the heading ``v . (cos psi, sin psi)`` and
  the tangential acceleration ``a . (cos psi, sin psi)`` (CTRV drops it).

Between model B (white-noise jerk, mixed coordinates) and model C (CTRA, mixed CTRA
coordinates) both directions are exact bijections wherever the speed is not zero: velocity
and acceleration over ground are (v, psi) and (a, v psi_dot) in polar form. What is
approximate is the Gaussian. :meth:`StateConversion.gaussian` gives its moments to second order
(``order=2``, the default; the Gaussian second-order filter's moments, Bar-Shalom, Li and
Kirubarajan 2001, 10.3.3): with z = (x_S, x_ego) of covariance blockdiag(P_S, P_ego),
Jacobians ``J_z = dx_T/dz`` and Hessians ``H_k = d²(x_T)_k/dz²``,

    mean_k  = T_k(z) + ½ tr(H_k P_z),
    P_T,kl  = (J_z P_z J_zᵀ)_kl + ½ tr(H_k P_z H_l P_z),
    C       = P_S Jᵀ                      (the cross-covariance; no second-order term for a Gaussian),

exact for a map quadratic in z. A component keeps its second-order terms only where its mean
shift is finite and within its first-order standard deviation: past that the series does not
converge (the speed of a velocity known worse than it is large, whose shift grows as
sigma_v²/|v|), and the component stays first order. ``order=1`` keeps the first-order form
``P_T = J P_S J^T + J_ego P_ego J_ego^T`` and the mapped mean. The Jacobians and Hessians are
derived symbolically from the models' ``dynamics`` and compiled by :mod:`egotrack.codegen`.
The second-order terms matter where the velocity's uncertainty is not small against the speed:
at zero speed a C estimate converts to a B velocity whose first-order covariance has rank one
(the direction across the heading gets no variance, v (cos psi, sin psi) being flat in psi
there), while the second-order term gives it P_vv P_psipsi + P_vpsi², the product's variance.
The error of either form grows with the ratio of the velocity uncertainty to the speed (the
heading of a velocity known to +-1 m/s at 15 m/s is known to about 0.07 rad, and both are good;
at 0.5 m/s neither is), and at zero speed the heading and yaw rate are undefined: a converted component
whose variance is not finite or exceeds its unmeasured prior
(:func:`egotrack.defaults.unmeasured_sigma`) is reset to that prior, uncorrelated, with a
zero mean where the mean is not finite (as two-point initialisation does). The ego's
uncertainty enters as if independent of the relative state's, as in the filters' input noise
B P_ego B^T. ``docs/imm.md`` measures both orders against a Monte Carlo of the map.
"""

from __future__ import annotations

import hashlib
from functools import cache

import numpy as np
import sympy as sp

from .. import validation as check
from ..codegen import cached_functions, kernel
from ..codegen.generate import default_backend
from ..codegen.ir import Finite, Kernel, KernelBuilder, Positive, Select, Wrap
from ..compiled.relative import RelativeModel
from ..defaults import UNMEASURED_SIGMA, unmeasured_sigma
from ..errors import InputError, ModelError
from ..geometry import wrap_angle
from ..symbolic.coordinates import rotation
from ..symbolic.derive import DERIVATION_VERSION, RelativeDynamics, tidy
from ..symbolic.models import GlobalModel, Kinematics, is_angle_name
from . import _reset
from .core import Gaussian, reset_to_prior
from .kernels import sym_product_of

#: Heading-model states that :func:`state_from_kinematics` can fill, by name (after x, y, psi).
HEADING_COMPONENTS = ("psi_dot", "v", "a")
#: A converted angle whose standard deviation exceeds this (rad) is taken as unknown:
#: the linearisation of the heading of an uncertain velocity, atan2(v_y, v_x), means nothing
#: once the velocity's uncertainty is comparable with the speed.
ANGLE_STD_LIMIT = 1.0


def state_from_kinematics(model: GlobalModel, kin: Kinematics) -> sp.Matrix:
    """The state of the global *model* whose kinematics are *kin* (see the module docstring).

    Parameters
    ----------
    model : GlobalModel
        A Cartesian chain of order <= 3 or a heading model whose states after (x, y, psi) are
        among ``psi_dot``, ``v``, ``a``.
    kin : Kinematics
        Position, heading, yaw rate, velocity and acceleration over ground (global axes).

    Returns
    -------
    sympy.Matrix
        The state, (n_states, 1).

    Raises
    ------
    ModelError
        For any other model (its state is not determined by the planar kinematics).
    """
    layout = model.layout
    if layout.kind == "cartesian" and 1 <= layout.order <= 3:
        blocks = (kin.position, kin.velocity, kin.acceleration)[:layout.order]
        return sp.Matrix([c for block in blocks for c in block])
    names = model.state_names
    if layout.kind == "heading" and names[:2] == ("x", "y") and all(n in HEADING_COMPONENTS for n in names[3:]):
        c, s = sp.cos(kin.heading), sp.sin(kin.heading)
        value = {"psi_dot": kin.yaw_rate, "v": kin.velocity[0] * c + kin.velocity[1] * s,
                 "a": kin.acceleration[0] * c + kin.acceleration[1] * s}
        return sp.Matrix([*kin.position, kin.heading, *(value[n] for n in names[3:])])
    raise ModelError(f"target model {model.name!r} (layout {layout.kind}, states {', '.join(names)}): its state "
                     "is not determined by position, heading, yaw rate, velocity and acceleration, so no state "
                     "conversion into it exists")


def conversion_expression(source: RelativeDynamics, target: RelativeDynamics) -> sp.Matrix:
    """x_T as an expression in the source's relative state and the ego state (module docstring).

    The scene is moved so that the ego sits at the origin with heading 0 (its velocity and
    acceleration rotated into its own axes): every map of egotrack expresses the target relative
    to the ego, so the conversion does not change, and only the ego's yaw rate, speed and
    acceleration remain in it (none, between B and C). The tests check it against the models'
    own maps at the ego's actual pose."""
    if source.ego_state_names != target.ego_state_names:
        raise ModelError(f"state conversion {source.name} -> {target.name}: the models have different ego states "
                         f"({', '.join(source.ego_state_names)} and {', '.join(target.ego_state_names)})")
    kin = source.ego.kinematics(source.ego_state)
    r = rotation(kin.heading)
    vel = (r * sp.Matrix(kin.velocity)).applyfunc(tidy)
    acc = (r * sp.Matrix(kin.acceleration)).applyfunc(tidy)
    ego = Kinematics((sp.Integer(0), sp.Integer(0)), sp.Integer(0), kin.yaw_rate, tuple(vel), tuple(acc),
                     tidy(kin.axes_heading - kin.heading), kin.axes_rate)
    xt = source.coordinates.inverse(source.target, source.state, ego)
    xt_new = state_from_kinematics(target.target, source.target.kinematics(xt))
    return target.coordinates.forward(target.target, xt_new, ego)


def _moments_kernel(source: RelativeDynamics, target: RelativeDynamics, x_new: sp.Matrix, order: int) -> Kernel:
    """The Gaussian through the conversion in one kernel (:meth:`StateConversion.moments`): the
    mean (angles wrapped), the covariance and the cross-covariance P Jᵀ of the module docstring,
    to first or second *order*, the structural zeros of J and H expanded away."""
    b = KernelBuilder("moments")
    xs = b.input("xs", "rows", len(source.state))
    P = b.input_matrix(b.input("P", "matrix", len(source.state), symmetric=True))
    xe = b.input("xe", "rows", len(source.ego_state))
    uses_ego = bool(x_new.free_symbols & set(source.ego_state))  # not between B and C
    Pe = b.input_matrix(b.input("P_ego", "matrix", len(source.ego_state), symmetric=True)) if uses_ego else None
    z = [*source.state, *source.ego_state] if uses_ego else list(source.state)
    J, Je = x_new.jacobian(source.state), x_new.jacobian(source.ego_state)
    hessians = [sp.hessian(e, z) for e in x_new] if order == 2 else []
    rename = dict(zip([*source.state, *source.ego_state], [*xs.symbols, *xe.symbols], strict=True))
    n, ns, ne = x_new.shape[0], len(source.state), len(source.ego_state)
    reduced = b.cse([sp.sympify(e).xreplace(rename) for e in (*x_new, *J, *Je, *(e for H in hessians for e in H))],
                    "c")
    J = b.let_matrix(sp.Matrix(n, ns, reduced[n:n + n * ns]), "j")
    JP = b.let_matrix(J * P, "jp")
    Py = sym_product_of(JP, J)
    if uses_ego:
        Je = b.let_matrix(sp.Matrix(n, ne, reduced[n + n * ns:n + n * (ns + ne)]), "je")
        Py = Py + sym_product_of(b.let_matrix(Je * Pe, "jep"), Je)
    mean = list(reduced[:n])
    if order == 2:  # ½ tr(H_k P_z) and ½ tr(H_k P_z H_l P_z), P_z = blockdiag(P, P_ego)
        Pz = sp.diag(P, Pe) if uses_ego else P
        q, start = len(z), n * (1 + ns + ne)
        H = [b.let_matrix(sp.Matrix(q, q, reduced[start + k * q * q:start + (k + 1) * q * q]), "h", symmetric=True)
             for k in range(n)]
        HP = [b.let_matrix(Hk * Pz, "hp") for Hk in H]
        first = b.let_matrix(sp.Matrix(Py), "p1", symmetric=True)
        shift = [b.let(sp.Rational(1, 2) * sum((HP[k][a, a] for a in range(q)), sp.S.Zero), "sh") for k in range(n)]
        # a component keeps its second-order terms where its mean shift is finite and within its
        # first-order standard deviation; past that the series does not converge (the speed of a
        # velocity known worse than it is large: the shift grows as sigma²/|v|) and the component
        # stays first order (module docstring)
        keep = [sp.S.One if e.is_Number and e.is_finite else
                b.let(Finite(e) * (1 - Positive(e * e - first[k, k])), "keep") for k, e in enumerate(shift)]
        # Select, not a product: a dropped term that is not finite must not reach the result (0 * NaN)
        mean = [mean[k] + Select(keep[k], shift[k], 0) for k in range(n)]
        Py = sp.Matrix(first)
        for k in range(n):
            for m in range(k, n):
                term = sp.Rational(1, 2) * sum((HP[k][a, c] * HP[m][c, a] for a in range(q) for c in range(q)),
                                               sp.S.Zero)
                Py[k, m] = Py[m, k] = first[k, m] + Select(keep[k] * keep[m], term, 0)
    angles = {i for i, name in enumerate(target.state_names) if is_angle_name(name)}
    mean = [b.let(Wrap(e) if i in angles else e, "y") for i, e in enumerate(mean)]
    b.output("y", mean, (n,))
    b.output_matrix("P_y", b.let_matrix(Py, "py", symmetric=True), symmetric=True)
    b.output_matrix("C", JP.T)
    return b.build()


def _build(source: RelativeDynamics, target: RelativeDynamics, order: int) -> list:
    x_new = conversion_expression(source, target)
    inputs = [("xs", list(source.state)), ("xe", list(source.ego_state))]
    return [kernel("convert", inputs, [("x", x_new), ("J", x_new.jacobian(source.state)),
                                       ("Je", x_new.jacobian(source.ego_state))]),
            _moments_kernel(source, target, x_new, order)]


class StateConversion:
    """x_T = T(x_S, x_ego) from one relative model's state space into another's, batched.

    Build with :func:`state_conversion`. ``identity`` is True when both models share their
    state space (then nothing is computed).

    Attributes: ``source``, ``target`` (the RelativeModels), ``n_source``, ``n_target``,
    ``identity``, ``needs_ego``, ``order`` (of the Gaussian's moments, 1 or 2).
    """

    def __init__(self, source: RelativeModel, target: RelativeModel, order: int = 2):
        self.source, self.target, self.order = source, target, conversion_order("order", order)
        self.n_source, self.n_target = source.n, target.n
        self.identity = source.state_space == target.state_space
        self._kernel = self._moments = None
        #: Whether the converted state depends on the ego state (not between B and C).
        self.needs_ego = False
        if not self.identity:
            expr = conversion_expression(source.dynamics, target.dynamics)  # cheap: no derivatives
            self.needs_ego = bool(expr.free_symbols & set(source.dynamics.ego_state))
            text = "\n".join([DERIVATION_VERSION, "conversion", f"moments of order {order}",
                              source.dynamics.definition(), target.dynamics.definition()])
            key = "conversion-" + hashlib.sha256(text.encode()).hexdigest()[:20]
            # NumPy semantics in both backends (inf/nan, no exception) where the map is undefined:
            # zero speed into a heading model; such rows are reset to the prior (module docstring).
            fns = cached_functions(key, lambda: _build(source.dynamics, target.dynamics, order), ("convert", "moments"))
            self._kernel, self._moments = fns["convert"], fns["moments"]
        #: A converted component is reset to its unmeasured prior (``_prior``) where it is not
        #: finite or its variance exceeds ``_cap``: the prior of the components that
        #: UNMEASURED_SIGMA names (velocities, ...), never for positions; for angles
        #: ANGLE_STD_LIMIT.
        names = target.state_names
        cap = [UNMEASURED_SIGMA.get(n, np.inf) ** 2 for n in names]
        for i in target.angle_indices:
            cap[i] = min(cap[i], ANGLE_STD_LIMIT**2)
        self._cap = np.array(cap)
        self._prior = np.array([unmeasured_sigma(n) ** 2 for n in names])
        #: The reset, in one compiled call (:mod:`._reset`) where the kernels are numba's.
        self._reset = _reset.reset if not self.identity and default_backend() == "numba" else reset_to_prior

    def __repr__(self) -> str:
        return f"StateConversion({self.source.name!r} -> {self.target.name!r}, order={self.order})"

    def apply(self, x: np.ndarray, x_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x_T, J, J_ego) on validated arrays, angles of x_T wrapped; NaN where undefined."""
        if self.identity:
            n = x.shape[0]
            return x, np.broadcast_to(np.eye(self.n_source), (n, self.n_source, self.n_source)), \
                np.zeros((n, self.n_source, x_ego.shape[1]))
        with np.errstate(divide="ignore", invalid="ignore"):
            out, J, Je = self._kernel(x, x_ego)
        for i in self.target.angle_indices:
            out[:, i] = wrap_angle(out[:, i])
        return out, J, Je

    def convert(self, x, x_ego) -> np.ndarray:
        """The converted states (N, n_target) of relative states *x* (N, n_source) at the ego
        states *x_ego* (N, n_ego); NaN where the conversion is undefined (zero speed into a
        heading model)."""
        xs = check.batch("x", x, self.n_source)
        return self.apply(xs, check.batch("x_ego", x_ego, self.source.n_ego, xs.shape[0]))[0].copy()

    def jacobians(self, x, x_ego) -> tuple[np.ndarray, np.ndarray]:
        """J = dx_T/dx_S (N, n_target, n_source) and J_ego = dx_T/dx_ego (N, n_target, n_ego)."""
        xs = check.batch("x", x, self.n_source)
        _, J, Je = self.apply(xs, check.batch("x_ego", x_ego, self.source.n_ego, xs.shape[0]))
        return np.array(J), np.array(Je)

    def moments(self, x: np.ndarray, P: np.ndarray, x_ego: np.ndarray, P_ego: np.ndarray | None, *,
                cross: bool = False, reference: np.ndarray | None = None):
        """Mean and covariance in the target space (to :attr:`order`), on validated arrays (the
        IMM's hot path), with the reset to the unmeasured prior (module docstring). A reset component
        takes its mean from *reference* (N, n_target) where given (the estimate it is mixed
        with: a component the conversion cannot determine then adds only variance), else keeps
        a finite mean or 0. With ``cross`` also the cross-covariance of the source state with
        the converted one, P J^T (N, n_source, n_target), zero in the columns that were reset."""
        if self.identity:
            return (x, P, P) if cross else (x, P)
        ego = ()
        if self.needs_ego:  # the kernel's P_ego input: one for all tracks is passed as one row
            n_ego = x_ego.shape[1]
            pe = np.zeros((n_ego, n_ego)) if P_ego is None else P_ego
            ego = (pe[None] if pe.ndim == 2 else pe,)
        with np.errstate(divide="ignore", invalid="ignore"):  # the NumPy backend: NaN where undefined
            y, Py, C = self._moments(x, P, x_ego, *ego)
        y, Py, reset = self._reset(y, Py, self._cap, self._prior)
        if reference is not None and np.any(reset):
            y = np.where(reset, reference, y)
        if not cross:
            return y, Py
        return y, Py, np.where(reset[:, None, :], 0.0, C)

    def gaussian(self, state: Gaussian, x_ego, P_ego=None) -> Gaussian:
        """The Gaussian *state* (N tracks in the source space) in the target space.

        Parameters
        ----------
        state : Gaussian
            Mean (N, n_source) and covariance (N, n_source, n_source).
        x_ego : array_like, shape (N, n_ego)
            The ego state the relative states refer to.
        P_ego : array_like, optional
            Its covariance, (n_ego, n_ego) or (N, n_ego, n_ego); adds J_ego P_ego J_ego^T.

        Returns
        -------
        Gaussian
            The moments of the module docstring to :attr:`order` (first order: ``T(x)`` and
            ``J P J^T (+ J_ego P_ego J_ego^T)``), components beyond their unmeasured prior reset
            to it.

        Raises
        ------
        InputError
            On malformed arguments.
        """
        x = check.batch("state.x", state.x, self.n_source)
        n = x.shape[0]
        P = check.covariance("state.P", state.P, self.n_source, n)
        xe = check.batch("x_ego", x_ego, self.source.n_ego, n)
        pe = None if P_ego is None else check.covariance("P_ego", P_ego, self.source.n_ego, n)
        y, Py = self.moments(x, P, xe, pe)
        return Gaussian(np.array(y), np.array(Py), state_space=self.target.state_space)


#: The orders of the Gaussian's moments a conversion can give (module docstring).
CONVERSION_ORDERS = (1, 2)


@cache
def _conversion(source: RelativeModel, target: RelativeModel, order: int) -> StateConversion:
    return StateConversion(source, target, order)


def conversion_order(name: str, order) -> int:
    """*order* checked: 1 or 2 (an InputError naming *name* otherwise)."""
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or int(order) not in CONVERSION_ORDERS:
        raise InputError(f"{name}: the order of a state conversion's moments is 1 or 2, got {order!r}")
    return int(order)


def state_conversion(source: RelativeModel, target: RelativeModel, order: int = 2) -> StateConversion:
    """The conversion from *source*'s state space into *target*'s (built once per pair and order).

    Parameters
    ----------
    source, target : RelativeModel
        Compiled relative models with the same ego model.
    order : int
        Of the converted Gaussian's moments: 2 (default) adds the second-order terms of the
        module docstring to the first-order mean and covariance (1).

    Returns
    -------
    StateConversion
        Identity when both share a state space (e.g. C with two noise levels, or C in its two
        variants); otherwise the compiled map of the module docstring.

    Raises
    ------
    InputError
        If either is not a RelativeModel, or on an order other than 1 or 2.
    ModelError
        If the ego models differ or the target's state is not determined by kinematics.

    Examples
    --------
    >>> import egotrack as et
    >>> from egotrack.filters.conversion import state_conversion
    >>> to_c = state_conversion(et.relative_model("B"), et.relative_model("C"))
    >>> to_c.convert([[20.0, 1.0, 3.0, 4.0, 0.0, 0.0]], [[0, 0, 0, 0, 10.0, 0]]).round(3).tolist()
    [[20.0, 1.0, 0.927, 0.0, 5.0, 0.0]]
    """
    for name, m in (("source", source), ("target", target)):
        if not isinstance(m, RelativeModel):
            raise InputError(f"{name}: expected a RelativeModel, got {type(m).__name__}")
    return _conversion(source, target, conversion_order("order", order))


__all__ = ["ANGLE_STD_LIMIT", "CONVERSION_ORDERS", "HEADING_COMPONENTS", "StateConversion", "conversion_expression",
           "conversion_order", "state_conversion", "state_from_kinematics"]
