"""Fused EKF kernels: the filter's equations written once as scalar statements (the IR of
:mod:`egotrack.codegen.ir`) and compiled per (process, sensor) pair.

Three kernels exist for a pair: ``predict`` (the time update alone: dropouts), ``update`` (the
measurement update alone) and ``step`` (both in one call). Their statements are the readable
equations of ``filters/core.py`` with every product expanded entry by entry, so that the
structural zeros and ones of A, B, G and H vanish from the code (the position sensor's H = [I 0],
the white-noise-jerk A, the zero B columns of the ego's position):

* predict (section "Solution", eq_discrete_time_solution):
  x⁻ = F(x, x_ego, Δt) [+ ½ Σ_ij ∂²F/∂ν_i∂ν_j V_ij],
  P⁻ = A P Aᵀ + B P_ego Bᵀ + G V Gᵀ [+ ½ tr(H_k V H_l V)] [+ Q_extra], computed for i <= j only,
  so P⁻ is symmetric by construction;
* update: ν = z − h(x⁻) (angles wrapped), R_eff = R + H_ego P_ego H_egoᵀ for sensors that see the
  ego, S = H P⁻ Hᵀ + R_eff, its Cholesky factor L unrolled (stable for any m, and log det S =
  log Π L_ii² for free), K = P⁻ Hᵀ S⁻¹ by forward and back substitution, x⁺ = x⁻ + K ν,
  the Joseph form P⁺ = (I − K H) P⁻ (I − K H)ᵀ + K R_eff Kᵀ (upper triangle), NIS = |L⁻¹ ν|²,
  log-likelihood = −½ (NIS + log det S + m log 2π).

Every kernel also reports a per-track status: 0 (ok), 1 (S not positive definite), 2 (a
non-finite updated estimate), 3 (a non-finite prediction), 4 (a non-finite measurement where the
mask says there is one). The filter refuses the call for 4; a track with 1 or 2 keeps the prior of
its update (in a fused step: the prediction, as predict-then-update gives), a track with 3 the
estimate it came in with, and a FilterWarning says which and why. Masked tracks (no measurement)
get the prediction and NaN innovation, NIS and log-likelihood. The predict, update and step
kernels return the number of tracks whose status is not 0, so that the common call, in which
every track went through, looks at no status at all.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass

import sympy as sp

from ..codegen.generate import cached_kernels
from ..codegen.ir import Finite, Input, Kernel, KernelBuilder, Positive, Select, Wrap
from ..compiled.linearization import Linearization
from ..sensors import Sensor
from ..symbolic.derive import DERIVATION_VERSION

#: Status codes of the kernels.
OK, NOT_POSITIVE_DEFINITE, NON_FINITE_UPDATE, NON_FINITE_PREDICTION, NON_FINITE_MEASUREMENT = 0, 1, 2, 3, 4
STATUS_REASONS = {NOT_POSITIVE_DEFINITE: "innovation covariance S is not positive definite",
                  NON_FINITE_UPDATE: "the updated estimate is not finite",
                  NON_FINITE_PREDICTION: "the predicted estimate is not finite"}
#: NON_FINITE_MEASUREMENT is an input error (the call is refused), not a track's failure: the
#: kernels check the measurements' finiteness themselves, so the caller does not pass over them.


@dataclass(frozen=True)
class ProcessSpec:
    """What the kernels need of a process: its identity, sizes and options, and (only on a cache
    miss) its symbolic linearisation."""

    key: str
    n: int
    n_ego: int  # 0 for a global model
    n_noise: int
    angles: tuple[int, ...]
    linearization: Callable[[], Linearization]
    input_noise: bool = False  # add B P_ego Bᵀ (relative models)
    second_order: bool = False
    extra_noise: bool = False  # a further (N, n, n) Q input

    def definition(self) -> str:
        return repr((self.key, self.n, self.n_ego, self.n_noise, self.angles, self.input_noise,
                     self.second_order, self.extra_noise))


@dataclass(frozen=True)
class SensorSpec:
    """What the kernels need of a sensor."""

    key: str
    m: int
    n_aux: int
    angles: tuple[int, ...]
    sensor: Sensor
    aux_covariance: bool  # add H_aux P_aux H_auxᵀ to R (P_ego given at the update)

    def definition(self) -> str:
        return repr((self.key, self.m, self.n_aux, self.angles, self.aux_covariance))


def _fold(terms) -> sp.Expr:
    return sp.Add(*terms)


def _sym_product(b: KernelBuilder, X: sp.Matrix, M: sp.Matrix, prefix: str) -> sp.Matrix:
    """X M Xᵀ for symmetric M, upper triangle computed (X M bound entry by entry first)."""
    return sym_product_of(b.let_matrix(X * M, prefix), X)


def sym_product_of(XM: sp.Matrix, X: sp.Matrix) -> sp.Matrix:
    """X M Xᵀ from the bound product XM = X M (M symmetric): the upper triangle, mirrored."""
    n = X.shape[0]
    out = sp.zeros(n, n)
    for i in range(n):
        for j in range(i, n):
            out[i, j] = _fold(XM[i, k] * X[j, k] for k in range(X.shape[1]))
            out[j, i] = out[i, j]
    return out


def _predict(b: KernelBuilder, proc: ProcessSpec, lin: Linearization, x: Input, P: sp.Matrix, dt: Input,
             xe: Input | None, Pe: sp.Matrix | None, V: sp.Matrix, Qx: sp.Matrix | None):
    """Statements of the time update; returns (x⁻ symbols, P⁻ matrix of symbols, finite flag)."""
    subs = dict(zip(lin.state, x.symbols, strict=True)) | {lin.dt: dt.symbols[0]}
    if xe is not None:
        subs |= dict(zip(lin.ego, xe.symbols, strict=True))
    n, q = proc.n, proc.n_noise
    exprs = [*lin.mean, *lin.A, *lin.G]
    if xe is not None and proc.input_noise:
        exprs += list(lin.B)
    if proc.second_order:
        exprs += list(lin.hessian)
    reduced = b.cse([sp.sympify(e).xreplace(subs) for e in exprs], "l")
    F = reduced[:n]
    A = b.let_matrix(sp.Matrix(n, n, reduced[n:n + n * n]), "a")
    G = b.let_matrix(sp.Matrix(n, q, reduced[n + n * n:n + n * n + n * q]), "g")
    pos = n + n * n + n * q
    B = None
    if xe is not None and proc.input_noise:
        B = b.let_matrix(sp.Matrix(n, proc.n_ego, reduced[pos:pos + n * proc.n_ego]), "b")
        pos += n * proc.n_ego
    mean = list(F)
    Q = _sym_product(b, G, V, "gv")
    if B is not None:
        Q += _sym_product(b, B, Pe, "bp")
    if proc.second_order:  # ½ Σ_ij H_k,ij V_ij and ½ tr(H_k V H_l V)
        H = [b.let_matrix(sp.Matrix(q, q, reduced[pos + k * q * q:pos + (k + 1) * q * q]), "h") for k in range(n)]
        HV = [b.let_matrix(Hk * V, "hv") for Hk in H]
        mean = [mean[k] + sp.Rational(1, 2) * _fold(H[k][i, j] * V[i, j] for i in range(q) for j in range(q))
                for k in range(n)]
        for i in range(n):
            for j in range(i, n):
                Q[i, j] += sp.Rational(1, 2) * _fold(HV[i][a, c] * HV[j][c, a] for a in range(q) for c in range(q))
                Q[j, i] = Q[i, j]
    APA = _sym_product(b, A, P, "ap")
    Pm = sp.zeros(n, n)
    for i in range(n):
        for j in range(i, n):
            e = APA[i, j] + Q[i, j] + (Qx[i, j] if Qx is not None else 0)
            Pm[i, j] = Pm[j, i] = b.let(e, "pm")
    xm = [b.let(Wrap(e) if k in proc.angles else e, "xm") for k, e in enumerate(mean)]
    # the finiteness flags stay expressions (not statements): the numba form then evaluates only
    # the one its status branch needs
    finite = Finite(_fold(xm) + _fold(Pm[i, j] for i in range(n) for j in range(i, n)))
    return xm, Pm, finite


def _measurement(b: KernelBuilder, sen: SensorSpec, n: int, xm, Pm: sp.Matrix, xu: Input | None,
                 Pu: sp.Matrix | None, R: sp.Matrix):
    """Statements of the predicted measurement on (xm, Pm); returns h(x), H, R_eff, H P and
    S = H P Hᵀ + R_eff (upper triangle computed, mirrored)."""
    sym = sen.sensor.symbolic
    subs = dict(zip(sym.state, xm, strict=True))
    if xu is not None:
        subs |= dict(zip(sym.aux, xu.symbols, strict=True))
    m = sen.m
    h = sym.h
    exprs = [*h, *h.jacobian(list(sym.state))]
    if Pu is not None:
        exprs += list(h.jacobian(list(sym.aux)))
    reduced = b.cse([sp.sympify(e).xreplace(subs) for e in exprs], "s")
    zp = reduced[:m]
    H = b.let_matrix(sp.Matrix(m, n, reduced[m:m + m * n]), "hx")
    Reff = sp.Matrix(R)
    if Pu is not None:
        Ha = b.let_matrix(sp.Matrix(m, sen.n_aux, reduced[m + m * n:]), "ha")
        Reff = Reff + _sym_product(b, Ha, Pu, "hp")
    Reff = b.let_matrix(Reff, "re", symmetric=True)
    HP = b.let_matrix(H * Pm, "hpm")
    S = sp.zeros(m, m)
    for i in range(m):
        for j in range(i, m):
            S[i, j] = S[j, i] = b.let(_fold(HP[i, k] * H[j, k] for k in range(n)) + Reff[i, j], "S")
    return zp, H, Reff, HP, S


def _update(b: KernelBuilder, sen: SensorSpec, n: int, angles_x: tuple[int, ...], xm, Pm: sp.Matrix,
            z: Input, xu: Input | None, Pu: sp.Matrix | None, R: sp.Matrix):
    """Statements of the measurement update on the prior (xm, Pm); returns the updated mean and
    covariance, innovation, S, NIS, log-likelihood and the status flags (spd, finite)."""
    m = sen.m
    zp, H, Reff, HP, S = _measurement(b, sen, n, xm, Pm, xu, Pu, R)
    innov = [b.let(Wrap(z.symbols[i] - zp[i]) if i in sen.angles else z.symbols[i] - zp[i], "nu") for i in range(m)]
    # Cholesky S = L Lᵀ, unrolled; one division per pivot (its reciprocal, then products)
    L = sp.zeros(m, m)
    radicands, inv_diag = [], []
    for i in range(m):
        for j in range(i + 1):
            s = S[i, j] - _fold(L[i, k] * L[j, k] for k in range(j))
            if i == j:
                d = b.let(s, "d")
                radicands.append(d)
                L[i, i] = b.let(sp.sqrt(d), "L")
                inv_diag.append(b.let(1 / L[i, i], "il"))
            else:
                L[i, j] = b.let(s * inv_diag[j], "L")

    def forward(col):  # L⁻¹ col
        y = []
        for i in range(m):
            y.append(b.let((col[i] - _fold(L[i, k] * y[k] for k in range(i))) * inv_diag[i], "y"))
        return y

    def backward(y):  # L⁻ᵀ y
        w = [None] * m
        for i in reversed(range(m)):
            w[i] = b.let((y[i] - _fold(L[k, i] * w[k] for k in range(i + 1, m))) * inv_diag[i], "w")
        return w

    Y = [forward([HP[i, c] for i in range(m)]) for c in range(n)]  # L⁻¹ H P, column by column
    K = sp.zeros(n, m)
    for c in range(n):
        kt = backward(Y[c])
        for i in range(m):
            K[c, i] = kt[i]
    wv = forward(innov)
    nis = b.let(_fold(w * w for w in wv), "nis")
    # log det S = 2 Σ log L_ii, the logarithms taken of pairs' products: a product of two square
    # roots of finite pivots cannot overflow, so ceil(m/2) logarithms (one for a position, two for
    # a radar's m = 3). One logarithm of the pivots' product overflowed at S ~ 1e103 (m = 3), one
    # of the square roots' product at S ~ 1e205, where the reference is finite (found by reviews).
    roots = [L[i, i] for i in range(m)]
    logdet = 2 * sp.Add(*[sp.log(sp.Mul(*roots[i:i + 2])) for i in range(0, m, 2)])
    loglik = b.let(-sp.Rational(1, 2) * (nis + logdet + m * sp.log(2 * sp.pi)), "ll")
    xp = [b.let(xm[c] + _fold(K[c, i] * innov[i] for i in range(m)), "xp") for c in range(n)]
    xp = [b.let(Wrap(e), "xp") if c in angles_x else e for c, e in enumerate(xp)]
    IKH = b.let_matrix(sp.eye(n) - K * H, "ikh")
    joseph = _sym_product(b, IKH, Pm, "mp") + _sym_product(b, K, Reff, "kr")
    Pp = sp.zeros(n, n)
    for i in range(n):
        for j in range(i, n):
            Pp[i, j] = Pp[j, i] = b.let(joseph[i, j], "pp")
    spd = b.let(sp.Mul(*[Positive(d) for d in radicands]), "spd")
    finite = Finite(_fold(xp) + _fold(Pp[i, j] for i in range(n) for j in range(i, n)) + nis + loglik)
    zfin = Finite(_fold(z.symbols))
    return xp, Pp, innov, S, nis, loglik, spd, finite, zfin


def _declare_predict_inputs(b: KernelBuilder, proc: ProcessSpec):
    x = b.input("x", "rows", proc.n)
    P = b.input("P", "matrix", proc.n, symmetric=True)
    dt = b.input("dt", "vector")
    xe = b.input("x_ego", "rows", proc.n_ego) if proc.n_ego else None
    Pe = b.input_matrix(b.input("P_ego", "matrix", proc.n_ego, symmetric=True)) if proc.n_ego and proc.input_noise \
        else None
    V = b.input_matrix(b.input("V", "shared_matrix", proc.n_noise, symmetric=True))
    Qx = b.input_matrix(b.input("Q_extra", "matrix", proc.n, symmetric=True)) if proc.extra_noise else None
    return x, b.input_matrix(P), dt, xe, Pe, V, Qx


def _declare_update_inputs(b: KernelBuilder, sen: SensorSpec):
    z = b.input("z", "rows", sen.m)
    mask = b.input("mask", "vector")
    xu = b.input("x_ego_z", "rows", sen.n_aux) if sen.n_aux else None
    Pu = b.input_matrix(b.input("P_ego_z", "matrix", sen.n_aux, symmetric=True)) if sen.n_aux and sen.aux_covariance \
        else None
    R = b.input_matrix(b.input("R", "shared_matrix", sen.m, symmetric=True))
    return z, mask, xu, Pu, R


def _update_outputs(b, n, m, xm, Pm, xp, Pp, innov, S, nis, loglik, spd, finite, zfin, mask, prior_finite=None):
    """Outputs of an update: the posterior where a measured track's update went through, else the
    prior of the update (the prediction, in a step), so a track that cannot be updated keeps its
    prediction, as predict-then-update would; the status says why."""
    on = mask.symbols[0]
    # a measured track: its measurement, then S, then the update; a track without one: nothing
    status = Select(on, Select(zfin, Select(spd, Select(finite, OK, NON_FINITE_UPDATE), NOT_POSITIVE_DEFINITE),
                               NON_FINITE_MEASUREMENT), OK)
    if prior_finite is not None:  # a prediction that is not finite comes first
        status = Select(prior_finite, status, NON_FINITE_PREDICTION)
    status = b.let(status, "st")
    b.count(status)  # the kernel returns how many tracks failed (0: the caller skips the status)
    updated = b.let(Select(on, Select(status, 0, 1), 0), "up")  # 1: the track's update is used
    b.output("x_out", xp, (n,), when=updated, otherwise=xm)
    b.output_matrix("P_out", Pp, symmetric=True, when=updated, otherwise=Pm)
    b.output("innovation", innov, (m,), when=updated, otherwise=[sp.nan] * m)
    b.output_matrix("S", S, symmetric=True)
    b.output("nis", [nis], (), when=updated, otherwise=[sp.nan])
    b.output("log_likelihood", [loglik], (), when=updated, otherwise=[sp.nan])
    b.output("status", [status], ())


def predict_kernel(proc: ProcessSpec) -> Kernel:
    b = KernelBuilder("predict")
    x, P, dt, xe, Pe, V, Qx = _declare_predict_inputs(b, proc)
    xm, Pm, finite = _predict(b, proc, proc.linearization(), x, P, dt, xe, Pe, V, Qx)
    b.output("x_out", xm, (proc.n,))
    b.output_matrix("P_out", Pm, symmetric=True)
    status = b.let(Select(finite, OK, NON_FINITE_PREDICTION), "st")
    b.output("status", [status], ())
    b.count(status)
    return b.build()


def update_kernel(n: int, angles_x: tuple[int, ...], sen: SensorSpec) -> Kernel:
    b = KernelBuilder("update")
    x = b.input("x", "rows", n)
    P = b.input_matrix(b.input("P", "matrix", n, symmetric=True))
    z, mask, xu, Pu, R = _declare_update_inputs(b, sen)
    out = _update(b, sen, n, angles_x, list(x.symbols), P, z, xu, Pu, R)
    _update_outputs(b, n, sen.m, list(x.symbols), P, *out, mask)
    return b.build()


def measurement_kernel(n: int, sen: SensorSpec) -> Kernel:
    """h(x), S = H P Hᵀ + R_eff and H of every track: what gating needs, the S the update uses."""
    b = KernelBuilder("measurement")
    x = b.input("x", "rows", n)
    P = b.input_matrix(b.input("P", "matrix", n, symmetric=True))
    xu = b.input("x_ego_z", "rows", sen.n_aux) if sen.n_aux else None
    Pu = b.input_matrix(b.input("P_ego_z", "matrix", sen.n_aux, symmetric=True)) if sen.n_aux and sen.aux_covariance \
        else None
    R = b.input_matrix(b.input("R", "shared_matrix", sen.m, symmetric=True))
    zp, H, _, _, S = _measurement(b, sen, n, list(x.symbols), P, xu, Pu, R)
    b.output("z", zp, (sen.m,))
    b.output_matrix("S", S, symmetric=True)
    b.output_matrix("H", H)
    return b.build()


def step_kernel(proc: ProcessSpec, sen: SensorSpec) -> Kernel:
    b = KernelBuilder("step")
    x, P, dt, xe, Pe, V, Qx = _declare_predict_inputs(b, proc)
    z, mask, xu, Pu, R = _declare_update_inputs(b, sen)
    xm, Pm, prior_finite = _predict(b, proc, proc.linearization(), x, P, dt, xe, Pe, V, Qx)
    out = _update(b, sen, proc.n, proc.angles, xm, Pm, z, xu, Pu, R)
    _update_outputs(b, proc.n, sen.m, xm, Pm, *out, mask, prior_finite=prior_finite)
    return b.build()


def _key(*parts: str) -> str:
    text = "\n".join([DERIVATION_VERSION, *parts])
    return "ekf-" + hashlib.sha256(text.encode()).hexdigest()[:20]


def predict_kernels(proc: ProcessSpec, backend: str) -> dict:
    """The compiled predict kernel of *proc*."""
    return cached_kernels(_key("predict", proc.definition()), lambda: [predict_kernel(proc)], backend)


def pair_kernels(proc: ProcessSpec, sen: SensorSpec, backend: str) -> dict:
    """The compiled update and step kernels of a (process, sensor) pair."""
    return cached_kernels(_key("pair", proc.definition(), sen.definition()),
                          lambda: [update_kernel(proc.n, proc.angles, sen), step_kernel(proc, sen)], backend)


def measurement_kernels(n: int, sen: SensorSpec, backend: str) -> dict:
    """The compiled measurement-prediction kernel of a sensor on an n-component state (the
    tracker's gating; a kernel set of its own, so that filters that never gate never compile it)."""
    return cached_kernels(_key("measurement", str(n), sen.definition()), lambda: [measurement_kernel(n, sen)], backend)


__all__ = ["NON_FINITE_PREDICTION", "NON_FINITE_UPDATE", "NOT_POSITIVE_DEFINITE", "OK", "STATUS_REASONS",
           "ProcessSpec", "SensorSpec", "measurement_kernel", "measurement_kernels", "pair_kernels", "predict_kernel",
           "predict_kernels", "step_kernel", "update_kernel"]
