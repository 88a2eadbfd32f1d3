"""Symbolic derivation of relative target dynamics from (f_t, f_ego, m).

Given a global target model f_t, a global ego model f_ego and a coordinate map m:

* :attr:`RelativeDynamics.field_general` is the continuous relative vector field of
  eq_cont_dynamics / eq_combined_cont_dynamics, obtained by the chain rule

      d/dt xi_rel = dm/dxi_t f_t(xi_t, nu_t) + dm/dego d(ego)/dt,   xi_t = m^-1(xi_rel, ego),

  where ``ego`` are the ego kinematics (position, heading, yaw rate, velocity, acceleration)
  and ``d(ego)/dt = d(kinematics)/dxi_ego f_ego(xi_ego, nu_ego)``. For linear maps
  m = M (xi_t - xi_ego) this is exactly dM/dt M^-1 xi_rel + M (f_t - f_ego).
* :meth:`RelativeDynamics.field_along_ego` inserts the ego's discrete-time-counterpart
  trajectory xi_ego(t) = F_ego(xi_ego,0, t, nu_ego) (eq_cont_dynamics_general).
* :meth:`RelativeDynamics.transition` is the discrete solution F_rel of
  eq_discrete_time_solution, built by the conjugation identity (DESIGN.md)

      F_rel(xi_rel, xi_ego, dt, nu) = m(F_t(m^-1(xi_rel; ego_0), dt, nu_t); ego(F_ego(xi_ego, dt, nu_ego))),

  with the ego placed at the origin (every model here is translation invariant; this is
  checked). The tests verify it against fine-step integration of the global dynamics.

Two :class:`Variant` s exist. ``exact``: the axes follow the ego's actual heading and yaw
rate over the step. ``paper``: the axes turn at the constant initial yaw rate over the step
(what the paper's printed fields eq_pure_relative_highest_derivative,
eq_mixed_white_noise_jerk_vector_field and eq_CTRA_mixed_vector_field do) and the solution is
expanded to first order in the angular (psi_ddot) noises, as the paper does.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import sympy as sp

from ..codegen.cache import cached_text, generator_fingerprint
from ..errors import ModelError, unknown
from .coordinates import CoordinateMap, get_coordinate_map
from .models import KINEMATIC_NAMES, GlobalModel, Kinematics, get_model

#: The generator fingerprint (egotrack's version and the source of the derivation and code
#: generation, :func:`egotrack.codegen.cache.generator_fingerprint`): every cache key includes it,
#: so a change to that code rebuilds the disk cache without a hand-bumped number.
DERIVATION_VERSION = generator_fingerprint()


@dataclass(frozen=True)
class Variant:
    """How the discrete transition treats the rotation of the axes and the angular noise.

    ``axes_rotation``: ``"actual"`` (the axes' heading and rate are the ego's, noise
    included) or ``"nominal"`` (they follow the ego's noise-free motion over the step).
    ``angular_noise_order``: ``None`` (exact) or ``1`` (first-order expansion in psi_ddot).
    """

    name: str
    axes_rotation: str
    angular_noise_order: int | None


VARIANTS: dict[str, Variant] = {
    "exact": Variant("exact", "actual", None),
    "paper": Variant("paper", "nominal", 1),
}


def get_variant(variant: str | Variant) -> Variant:
    if isinstance(variant, Variant):
        return variant
    try:
        return VARIANTS[variant]
    except (KeyError, TypeError):
        raise unknown("variant", variant, list(VARIANTS)) from None


#: The paper's worked models (section sec_examples): (target, ego, coordinate map).
PAPER_MODELS: dict[str, tuple[str, str, str]] = {
    "A": ("wnj", "ctra", "pure_relative"),
    "B": ("wnj", "ctra", "mixed"),
    "C": ("ctra", "ctra", "mixed_ctra"),
}

_KAPPA = sp.Matrix([sp.Symbol(f"kappa_{n}", real=True) for n in KINEMATIC_NAMES])
_KAPPA_DOT = sp.Matrix([sp.Symbol(f"kappa_dot_{n}", real=True) for n in KINEMATIC_NAMES])
_AXES = (KINEMATIC_NAMES.index("axes_heading"), KINEMATIC_NAMES.index("axes_rate"))


def canonical(expr: sp.Expr) -> sp.Expr:
    """Canonical form of an expression: expanded, angle sums split, sin^2 = 1 - cos^2.

    Sines and cosines of sums are expanded into those of the summands; each angle's sine and
    cosine are then replaced by symbols s, c and the numerator, a polynomial in them, reduced
    so that s appears at most linearly (exact, as s^2 + c^2 = 1). Two expressions are equal
    iff their canonical forms are (for the trigonometric polynomials of this package), which
    is how the tests compare derived fields with the paper's.
    """
    e = sp.expand(sp.expand_trig(sp.expand(expr)))
    trig = e.atoms(sp.sin, sp.cos)
    if not trig:
        return e
    mapping, back, pairs = {}, {}, []
    for arg in sorted({f.args[0] for f in trig}, key=sp.default_sort_key):
        s, c = sp.Dummy("s"), sp.Dummy("c")
        mapping[sp.sin(arg)], mapping[sp.cos(arg)] = s, c
        back[s], back[c] = sp.sin(arg), sp.cos(arg)
        pairs.append((s, c))
    num, den = sp.fraction(sp.together(e.xreplace(mapping)))
    num = sp.expand(num)
    for s, c in pairs:
        num = sp.expand(num.replace(lambda q, s=s: q.is_Pow and q.base == s and q.exp.is_Integer and q.exp >= 2,
                                    lambda q, s=s, c=c: s ** (q.exp % 2) * (1 - c**2) ** (q.exp // 2)))
    return sp.expand(num.xreplace(back)) / den.xreplace(back) if den != 1 else sp.expand(num.xreplace(back))


def tidy(expr: sp.Expr) -> sp.Expr:
    """Readable form of a derived expression: canonical, then angle sums recombined."""
    e = canonical(expr)
    return sp.trigsimp(sp.factor_terms(e)) if e.has(sp.sin, sp.cos) else e


def first_order(expr: sp.Matrix, symbols: list[sp.Symbol]) -> sp.Matrix:
    """Taylor expansion of *expr* to first order jointly in *symbols* (about 0)."""
    if not symbols:
        return expr
    zero = dict.fromkeys(symbols, 0)
    out = expr.xreplace(zero)
    for s in symbols:
        out += s * sp.diff(expr, s).xreplace(zero)
    return out


class RelativeDynamics:
    """Relative target dynamics derived from a target model, an ego model and a map.

    Symbols: :attr:`state` (relative state), :attr:`ego_state` (global ego state, read as
    the values at the start of the step where a trajectory is inserted), :attr:`noise`
    (target noises, then ego noises), :attr:`t` (time since the start of the step) and
    :attr:`dt` (the step).
    """

    def __init__(self, target: GlobalModel | str, ego: GlobalModel | str, coordinates: CoordinateMap | str,
                 name: str | None = None):
        self.target, self.ego, self.coordinates = get_model(target), get_model(ego), get_coordinate_map(coordinates)
        self.coordinates.check(self.target)
        if self.ego.kinematics_fn is None:
            raise ModelError(f"ego model {self.ego.name!r} defines no kinematics")
        self.name = name or f"{self.target.name}/{self.ego.name}/{self.coordinates.name}"
        self.state_names = self.coordinates.state_names(self.target)
        self.state = sp.Matrix([sp.Symbol(n, real=True) for n in self.state_names])
        self.ego_state, ego_noise = self.ego.symbols("_ego")
        self.target_state, target_noise = self.target.symbols("_tg")
        target_noise = sp.Matrix([sp.Symbol("nu_" + n, real=True) for n in self.target.noise_names])
        self.target_noise, self.ego_noise = target_noise, ego_noise
        self.noise = sp.Matrix.vstack(target_noise, ego_noise)
        self.ego_state_names = tuple(str(s) for s in self.ego_state)
        self.noise_names = tuple(str(s) for s in self.noise)
        self.t = sp.Symbol("t", nonnegative=True)
        self.dt = sp.Symbol("dt", positive=True)
        if set(self.state_names) & set(self.ego_state_names):
            raise ModelError(f"{self.name}: relative and ego state names overlap")

    # -- continuous fields -------------------------------------------------------------

    @cached_property
    def _field_in_kinematics(self) -> sp.Matrix:
        """d/dt xi_rel as a function of xi_rel, ego kinematics kappa and their rates."""
        xt = self.target_state
        kin = Kinematics.from_vector(_KAPPA)
        m = self.coordinates.forward(self.target, xt, kin)
        f = m.jacobian(xt) * self.target.field(xt, self.target_noise) + m.jacobian(_KAPPA) * _KAPPA_DOT
        xt_of_rel = self.coordinates.inverse(self.target, self.state, kin)
        f = f.xreplace(dict(zip(xt, xt_of_rel, strict=True)))
        f = f.applyfunc(tidy)
        if f.has(_KAPPA[0]) or f.has(_KAPPA[1]):
            raise ModelError(f"{self.name}: the relative field depends on the ego's global position "
                             "(the target model or the map is not translation invariant)")
        return f

    def _ego_kinematics_and_rates(self, xe: sp.Matrix, nu: sp.Matrix) -> tuple[sp.Matrix, sp.Matrix]:
        kin = self.ego.kinematics(xe).vector()
        return kin, kin.jacobian(xe) * self.ego.field(xe, nu)

    @cached_property
    def field_general(self) -> sp.Matrix:
        """eq_cont_dynamics: d/dt xi_rel in terms of xi_rel, xi_ego, nu_t and nu_ego."""
        kin, rate = self._ego_kinematics_and_rates(self.ego_state, self.ego_noise)
        mapping = dict(zip(_KAPPA, kin, strict=True)) | dict(zip(_KAPPA_DOT, rate, strict=True))
        return self._field_in_kinematics.xreplace(mapping).applyfunc(tidy)

    def _ego_at_origin(self) -> sp.Matrix:
        return sp.Matrix([0, 0, *self.ego_state[2:]])

    def _angular_noises(self) -> list[sp.Symbol]:
        t_ang = [s for s, n in zip(self.target_noise, self.target.noise_names, strict=True)
                 if n in self.target.angular_noise_names]
        e_ang = [s for s, n in zip(self.ego_noise, self.ego.noise_names, strict=True)
                 if n in self.ego.angular_noise_names]
        return t_ang + e_ang

    def _ego_angular_zero(self) -> dict[sp.Symbol, int]:
        return {s: 0 for s, n in zip(self.ego_noise, self.ego.noise_names, strict=True)
                if n in self.ego.angular_noise_names}

    def field_along_ego(self, variant: str | Variant = "exact", *, expand: bool = False) -> sp.Matrix:
        """eq_cont_dynamics_general: the field with the ego trajectory F_ego(xi_ego, t, nu_ego)
        inserted; the ego symbols stand for the ego state at the start of the step.

        With the ``paper`` variant the axes turn at the constant initial yaw rate; the
        first-order expansion in the angular noise (which the paper applies when it solves
        the field) is applied here only if ``expand`` is true."""
        v = get_variant(variant)
        xe_t = self.ego.solution(self._ego_at_origin(), self.t, self.ego_noise)
        kin, rate = self._ego_kinematics_and_rates(self.ego_state, self.ego_noise)
        along = dict(zip(self.ego_state, xe_t, strict=True))
        kin_t, rate_t = kin.xreplace(along), rate.xreplace(along)
        if v.axes_rotation == "nominal":
            xe_nom = self.ego.solution(self._ego_at_origin(), self.t, self.ego_noise.xreplace(self._ego_angular_zero()))
            kin_nom = self.ego.kinematics(xe_nom).vector()
            for i, source in zip(_AXES, (2, 3), strict=True):  # the axes turn with the noise-free ego
                kin_t[i] = kin_nom[source]
                rate_t[i] = sp.diff(kin_nom[source], self.t)
        mapping = dict(zip(_KAPPA, kin_t, strict=True)) | dict(zip(_KAPPA_DOT, rate_t, strict=True))
        f = self._field_in_kinematics.xreplace(mapping)
        if expand and v.angular_noise_order == 1:
            f = first_order(f, self._angular_noises())
        return f.applyfunc(tidy)

    # -- discrete transition -----------------------------------------------------------

    def transition(self, variant: str | Variant = "exact") -> sp.Matrix:
        """eq_discrete_time_solution: F_rel(xi_rel, xi_ego, dt, nu) by the conjugation identity."""
        v = get_variant(variant)
        xe0 = self._ego_at_origin()
        xt0 = self.coordinates.inverse(self.target, self.state, self.ego.kinematics(xe0))
        xt1 = self.target.solution(xt0, self.dt, self.target_noise)
        kin1 = self.ego.kinematics(self.ego.solution(xe0, self.dt, self.ego_noise))
        if v.axes_rotation == "nominal":
            calm = self.ego_noise.xreplace(self._ego_angular_zero())
            nominal = self.ego.kinematics(self.ego.solution(xe0, self.dt, calm))
            kin1 = kin1.with_axes(nominal.heading, nominal.yaw_rate)
        f = self.coordinates.forward(self.target, xt1, kin1)
        if v.angular_noise_order == 1:
            f = first_order(f, self._angular_noises())
        return f

    # -- starting a track from a measured position and velocity ------------------------------

    def state_from_motion(self) -> tuple[sp.Matrix, sp.Matrix, sp.Matrix, sp.Matrix, tuple[int, ...]]:
        """The relative state of a target seen at ego-frame position ``p`` moving with the
        ego-frame velocity ``v_rel = dp/dt`` (what differencing two positions measures), with
        every other component of its global state zero (the target model's ``from_motion``).

        ``p = r(theta) (p_t - p_ego)`` gives ``v_t = v_ego + r^T (v_rel - omega r' r^T p)``
        (r' = dr/dtheta, theta and omega the heading and rate of the axes): the velocity over
        ground, from which the target model builds its state s, which the map takes to x_rel.

        Returns ``(p, v_rel, x_rel, M, measured)``: the symbols of p and v_rel (each 2 x 1), the
        relative state as an expression in them and the ego state, the map's Jacobian
        ``d x_rel / d s`` at that state (n x n_target), and the indices of s that the motion
        determines (the others are the zeros a prior must cover)."""
        p = sp.Matrix(sp.symbols("p_x p_y", real=True))
        vr = sp.Matrix(sp.symbols("v_rel_x v_rel_y", real=True))
        kin = self.ego.kinematics(self._ego_at_origin())
        th = sp.Dummy("theta", real=True)
        r = sp.Matrix([[sp.cos(th), sp.sin(th)], [-sp.sin(th), sp.cos(th)]])
        dr = sp.diff(r, th).xreplace({th: kin.axes_heading})
        r = r.xreplace({th: kin.axes_heading})
        v_t = sp.Matrix(kin.velocity) + r.T * (vr - kin.axes_rate * dr * r.T * p)
        s_t = self.target.from_motion(r.T * p + sp.Matrix(kin.position), v_t)
        xt = self.target_state
        m = self.coordinates.forward(self.target, xt, kin)
        at = dict(zip(xt, s_t, strict=True))
        measured = tuple(i for i, e in enumerate(s_t) if e.free_symbols & (set(p) | set(vr)))
        return p, vr, m.xreplace(at), m.jacobian(xt).xreplace(at), measured

    def definition(self, variant: str | Variant = "exact") -> str:
        """A canonical text of everything the compiled model depends on (the cache key)."""
        v = get_variant(variant)
        return "\n".join([DERIVATION_VERSION, self.name, repr(v), repr(self.state_names),
                          repr(self.ego_state_names), repr(self.noise_names),
                          self.target.definition(), self.ego.definition(), self.coordinates.definition(self.target)])

    @property
    def state_space(self) -> str:
        """Identity of the relative state space (the same for every variant): sensors built for
        it carry it, and filters refuse a sensor of another state space."""
        return self.key("exact")

    def key(self, variant: str | Variant = "exact") -> str:
        v = get_variant(variant)
        keys = self.__dict__.setdefault("_keys", {})
        if v not in keys:
            keys[v] = hashlib.sha256(self.definition(v).encode()).hexdigest()[:20]
        return keys[v]


def derive(model: str | None = None, *, target: GlobalModel | str | None = None, ego: GlobalModel | str | None = None,
           coordinates: CoordinateMap | str | None = None) -> RelativeDynamics:
    """Derive relative dynamics: a paper model ``"A"``, ``"B"``, ``"C"`` or target/ego/coordinates."""
    if model is not None:
        if target is not None or coordinates is not None:
            raise ModelError("give either a paper model name or target/ego/coordinates, not both")
        try:
            t, e, f = PAPER_MODELS[model]
        except (KeyError, TypeError):
            raise unknown("paper model", model, list(PAPER_MODELS)) from None
        return RelativeDynamics(t, e if ego is None else ego, f, name=model)
    if target is None or coordinates is None:
        raise ModelError("derive needs a paper model name, or target= and coordinates= (ego defaults to 'ctra')")
    return RelativeDynamics(target, ego or "ctra", coordinates)


def cached_matrices(key: str, build: Callable[[], dict[str, sp.Matrix]], rows: dict[str, int]) -> dict[str, sp.Matrix]:
    """Column matrices of SymPy expressions cached on disk as ``<key>.json`` (each expression's
    ``srepr``), built on a miss.

    The entry is verified by its hash and read back by :func:`egotrack.symbolic.serialize.loads`,
    which parses it without evaluating anything, so an edited entry is rebuilt (with a warning)
    and never executed; one whose names or lengths differ from *rows* (name -> number of
    expressions) is rebuilt too.
    """
    import json

    from .serialize import dumps, loads

    def parse(text: str) -> dict[str, sp.Matrix]:
        data = json.loads(text)
        if not isinstance(data, dict) or set(data) != set(rows) or any(
                not isinstance(v, list) or len(v) != rows[k] or not all(isinstance(e, str) for e in v)
                for k, v in data.items()):
            raise ModelError(f"expected {', '.join(f'{n} of {r} expressions' for n, r in rows.items())}")
        return {k: sp.Matrix([loads(e) for e in v]) for k, v in data.items()}

    parsed: list[dict[str, sp.Matrix]] = []
    text = cached_text(key, ".json", lambda: json.dumps({k: [dumps(e) for e in m] for k, m in build().items()}),
                       check=lambda t: parsed.append(parse(t)))
    return parsed[-1] if parsed else parse(text)


def derived_fields(dyn: RelativeDynamics) -> dict[str, sp.Matrix]:
    """The continuous fields of *dyn*, cached on disk by model definition (:func:`cached_matrices`).

    Keys: ``general`` (eq_cont_dynamics), ``exact`` and ``paper`` (eq_cont_dynamics_general
    with the ego trajectory inserted, axes following the actual / the nominal ego rotation), in
    the entry ``<key>-fields.json``.
    """
    def build() -> dict[str, sp.Matrix]:
        return {"general": dyn.field_general, "exact": dyn.field_along_ego("exact"),
                "paper": dyn.field_along_ego("paper")}

    n = dyn.state.rows
    return cached_matrices(dyn.key("exact") + "-fields", build, {"general": n, "exact": n, "paper": n})
