"""The paper's numerical study as a configured pipeline (section "Numerical results").

reference trajectories (CTRA, ``egotrack.simulation``) -> proprioceptive and relative position
measurements -> ego EKF -> target EKFs A, B, C for each transition variant -> Delta_jk, NEES,
NIS -> Table I (tab_estimation_errors). Beside them: the RTS smoother of every filter
(:mod:`egotrack.filters.smoother`) and the posterior Cramér-Rao bound along the truth, causal and
smoother (:mod:`egotrack.analysis.bounds`, docs/bounds.md), each computed in the workers' tasks.

Trajectories are processed in fixed chunks of :data:`CHUNK` through any Executor; every
trajectory draws from its own random stream, so results do not depend on the number of
workers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace

import numpy as np

from .._batched_solve import compiled_pass as batched_solve_pass
from .._records import ArrayRecord
from ..analysis._singular_values import compiled_pass as singular_values_pass
from ..analysis.bounds import pcrb
from ..analysis.metrics import anees_interval, canonical_heading, nees, position_error, summarize
from ..analysis.observability import analyze, local_linearization, observability_matrix, observability_report
from ..errors import InputError
from ..filters import run_filter
from ..filters._imm_update import compiled_pass as imm_update_pass
from ..filters._kim_backward import prepare as prepare_imm_smoother
from ..filters._reset import prepare as prepare_reset
from ..filters.imm_smoother import smooth_imm
from ..filters.smoother import iterated_rts_smoother, rts_smoother_many
from ..geometry import global_to_ego
from ..simulation.scenarios import cartesian, generate
from ..symbolic.derive import derive
from .config import StudyConfig, top_variant
from .executors import Progress, map_tasks, task_pool
from .setup import (
    BOUND_MODEL,
    NoiseModel,
    ego_estimator,
    ego_sensor,
    global_baseline_initial,
    imm_filter,
    imm_initial,
    initial_estimate,
    relative_filter,
    scenario_noise,
)
from .setup import global_baseline as setup_global_baseline

#: Trajectories per task. Fixed, so that the tasks are the same for any number of workers (the
#: results do not depend on it either: every step is row-wise, tests/test_study.py). Large
#: enough that the per-call overhead of the IMM's NumPy steps is shared by 25 tracks (the
#: default study: 6.9 s warm with 2 workers against 9.5 s with chunks of 5, docs/study.md).
CHUNK = 25

#: Table I of the paper: av_j(max_k Delta_jk), av_j(av_k Delta_jk) in m.
PAPER_TABLE = {"A": (7.60, 1.52), "B": (4.35, 1.02), "C": (4.17, 0.95)}
#: Table I's determinant of the observability Gramian (local form).
PAPER_GRAMIAN = {"A": (1.6e-11, 1.6e-11), "B": (1.6e-11, 1.6e-11), "C": (0.0, 3.2e-3)}


def _seeds(cfg: StudyConfig) -> list[np.random.SeedSequence]:
    return np.random.SeedSequence(cfg.seed).spawn(cfg.trajectories)


def _child(seed: np.random.SeedSequence, stream: int) -> np.random.SeedSequence:
    """A fixed sub-stream of a trajectory's seed (no spawn counters: the same every call)."""
    return np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, stream))


def _kinds(cfg: StudyConfig) -> list[str]:
    t = cfg.scenario.targets
    return [t[j % len(t)] for j in range(cfg.trajectories)]


def _chunks(cfg: StudyConfig, size: int = CHUNK) -> list[tuple[int, int]]:
    return [(a, min(a + size, cfg.trajectories)) for a in range(0, cfg.trajectories, size)]


def reference_trajectories(cfg: StudyConfig, lo: int = 0, hi: int | None = None):
    """The study's reference trajectories *lo*:*hi* (all by default), the same in every run and
    whichever chunks the workers take.

    Parameters
    ----------
    cfg : StudyConfig
        The study configuration (scenario, seed, steps, target kinds).
    lo, hi : int
        The trajectories' range.

    Returns
    -------
    Trajectories
        ``target`` (K, hi - lo, 6) and ``ego`` (K, hi - lo, 6) global states and the kinds.
    """
    hi = cfg.trajectories if hi is None else hi
    seeds = _seeds(cfg)[lo:hi]
    return generate(cfg.scenario, cfg.steps, cfg.dt_s, [_child(s, 0) for s in seeds], _kinds(cfg)[lo:hi])


def _jerk_task(cfg: StudyConfig, lo: int, hi: int) -> tuple[float, int]:
    """Sum of squared target jerk components over ground and their count (finite differences
    of the CTRA acceleration along the reference trajectories)."""
    acc = cartesian(reference_trajectories(cfg, lo, hi).target)[..., 4:6]
    jerk = np.diff(acc, axis=0) / cfg.dt_s
    return float(np.sum(jerk**2)), int(jerk.size)


def estimate_jerk_noise(cfg: StudyConfig, executor: Executor | None = None, workers: int = 1) -> float:
    """The isotropic white-noise-jerk variance (m^2/s^6) of models A and B, estimated from the
    reference trajectories as the paper does (it reports ~325)."""
    parts = map_tasks(_jerk_task, [(cfg, lo, hi) for lo, hi in _chunks(cfg)], executor=executor, workers=workers)
    return sum(p[0] for p in parts) / sum(p[1] for p in parts)


def _state_dimension(model: str) -> int:
    """The number of states of paper model *model* (the NEES's degrees of freedom), without
    compiling the model or computing its cache key."""
    return len(derive(model).state_names)


def _relative_truth(model, traj) -> np.ndarray:
    target = traj.target if model.dynamics.target.name == "ctra" else cartesian(traj.target)
    k, n, _ = target.shape
    return model.to_relative(target.reshape(k * n, -1), traj.ego.reshape(k * n, -1)).reshape(k, n, -1)


#: A step counts as poorly observable when the condition number of its (W = I) observability
#: matrix exceeds this (eigenvalues of the Gramian spread over more than 1e12).
POOR_CONDITION = 1e6


def noise_model(cfg: StudyConfig, jerk_noise: float) -> NoiseModel:
    """The filters' noise of the study: the configured CTRA noises and the jerk variance (and the
    scenario's heading perturbation when ``filters.matched_perturbation`` is on)."""
    perturbation = cfg.scenario.heading_perturbation_std_rad ** 2 if cfg.filters.matched_perturbation else 0.0
    return NoiseModel(heading=cfg.filters.ctra_target_noise, white=jerk_noise, ego=cfg.filters.ego_noise,
                      heading_perturbation=perturbation)


def _bound(cfg: StudyConfig, traj, z: np.ndarray, R: np.ndarray, P_ego: np.ndarray) -> dict:
    """The position MSE bounds (n, K) along the truth, causal and smoother bound (docs/bounds.md), of the
    :data:`~.setup.BOUND_MODEL` with the scenario's noise and heading perturbation."""
    m, ekf, sensor = relative_filter(BOUND_MODEL, "exact", scenario_noise(cfg.scenario), cfg.sensors.position_std_m)
    b = pcrb(ekf, _relative_truth(m, traj), cfg.dt_s, sensor, initial_estimate(m, z[0], R).P, x_ego=traj.ego,
             P_ego=P_ego)
    return {"pcrb": b.position_mse().T, "smoother": b.position_mse(smoothed=True).T}


def _imm_task(cfg: StudyConfig, traj, z: np.ndarray, R: np.ndarray, ego_hist, noise_cfg: NoiseModel,
              p_true: np.ndarray) -> dict:
    """The IMM of ``cfg.imm`` (docs/imm.md) and its smoother on the chunk: position errors, NEES
    and NIS (n, K), mode probabilities (n, K, M)."""
    k, n = z.shape[:2]
    imm, sensors = imm_filter(cfg.imm, noise_cfg, cfg.sensors.position_std_m,
                              second_order=cfg.filters.second_order_noise)
    dt = np.full(k, cfg.dt_s)
    first = imm_initial(imm, z[0], R, x_ego=ego_hist.x[0], P_ego=ego_hist.P[0])
    if cfg.filters.initialization == "two_point":
        start = imm_initial(imm, z[0], R, "two_point", z_next=z[1], dt=cfg.dt_s, x_ego=ego_hist.x[1],
                            P_ego=ego_hist.P[1])
        hist = imm.run(start, dt[1:], z[1:], sensors, x_ego=ego_hist.x[1:], P_ego=ego_hist.P[1:])
        smooth = smooth_imm(imm, hist, dt[1:], x_ego=ego_hist.x[1:], P_ego=ego_hist.P[1:])

        def cat(a0, a):
            return np.concatenate([a0[None], a])
        x, P, mu = cat(first.x, hist.x), cat(first.P, hist.P), cat(first.mode_probabilities, hist.mode_probabilities)
        nis = cat(np.full(n, np.nan), hist.nis)
        xs, Ps = cat(first.x, smooth.x), cat(first.P, smooth.P)
    else:
        hist = imm.run(first, dt, z, sensors, x_ego=ego_hist.x, P_ego=ego_hist.P)
        smooth = smooth_imm(imm, hist, dt, x_ego=ego_hist.x, P_ego=ego_hist.P)
        x, P, mu, nis, xs, Ps = hist.x, hist.P, hist.mode_probabilities, hist.nis, smooth.x, smooth.P
    m = imm.model
    truth_c, _ = canonical_heading(_relative_truth(m, traj), None, m.state_names)
    out = {"delta": position_error(x, p_true).T, "nees": nees(truth_c, *canonical_heading(x, P, m.state_names),
                                                              m.angle_indices).T,
           "nis": nis.T, "mode_probabilities": np.swapaxes(mu, 0, 1),
           "smooth_delta": position_error(xs, p_true).T,
           "smooth_nees": nees(truth_c, *canonical_heading(xs, Ps, m.state_names), m.angle_indices).T}
    # C order whichever way the chunks travel (a pickled array arrives contiguous, an inline one as a
    # view), so that the summary's reductions, and results.json, do not depend on the executor
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def _smoothed(cfg: StudyConfig, runs: list[tuple], z: np.ndarray, ego_hist):
    """The RTS smoother of every filter of a task, in one backward loop (``rts_smoother_many``),
    iterated when ``filters.smoother_iterations`` asks; yields (key, model, x_s, P_s, truth)."""
    two_point = cfg.filters.initialization == "two_point"
    xe, pe, zz = (ego_hist.x[1:], ego_hist.P[1:], z[1:]) if two_point else (ego_hist.x, ego_hist.P, z)
    smooth = rts_smoother_many([(ekf, hist, cfg.dt_s, xe, pe) for _, _, ekf, _, hist, _, _, _ in runs])
    for (key, m, ekf, sensor, _, start, first, truth_c), sm in zip(runs, smooth, strict=True):
        if cfg.filters.smoother_iterations:
            sm = iterated_rts_smoother(ekf, start, cfg.dt_s, zz, sensor, x_ego=xe, P_ego=pe,
                                       iterations=cfg.filters.smoother_iterations, start=sm)
        xs, Ps = sm.x, sm.P
        if two_point:  # step 0 is the paper's start, before the two-point track exists
            xs, Ps = np.concatenate([first.x[None], xs]), np.concatenate([first.P[None], Ps])
        yield key, m, xs, Ps, truth_c


def _study_task(cfg: StudyConfig, lo: int, hi: int, jerk_noise: float, keep_examples: bool,
                global_baseline: bool = False) -> dict:
    traj = reference_trajectories(cfg, lo, hi)
    k, n = cfg.steps, hi - lo
    rngs = [np.random.default_rng(_child(s, 1)) for s in _seeds(cfg)[lo:hi]]
    s = cfg.sensors
    noise_cfg = noise_model(cfg, jerk_noise)
    sensor_e = ego_sensor(s.proprioceptive_sigmas())
    noise = np.stack([r.standard_normal((k, 2 + sensor_e.dim)) for r in rngs], axis=1)  # (K, n, 2 + m_ego)
    e = traj.ego
    p_true = np.stack(global_to_ego(traj.target[..., 0], traj.target[..., 1], e[..., 0], e[..., 1], e[..., 2]),
                      axis=-1)
    z = p_true + noise[..., :2] * np.asarray(s.position_std_m)
    h_ego = sensor_e.h(e.reshape(k * n, 6)).reshape(k, n, -1)
    z_ego = h_ego + noise[..., 2:] * np.sqrt(np.diag(sensor_e.R))
    ego_est = ego_estimator(sensor_e, noise_cfg)
    ego_hist = run_filter(ego_est.ekf, ego_est.initial_state(z_ego[0]), np.full(k, cfg.dt_s), z_ego, sensor_e)
    out: dict = {"delta": {}, "nees": {}, "nis": {}, "estimates": {}, "gramian_det": {}, "condition": {},
                 "position_var": {}, "min_singular": {}, "gramian_det_true": {}, "smooth_delta": {},
                 "smooth_nees": {},
                 "realism": {"ego": e[..., 3:6].astype(np.float32), "target": traj.target[..., 3:6].astype(np.float32)}}
    R = np.diag(np.asarray(s.position_std_m) ** 2)
    runs: list[tuple] = []  # what the smoothers need, smoothed together after the loop
    at_truth: dict[str, tuple] = {}  # per model: (A, H, report) at the true states, see below
    for variant in cfg.variants:
        for name in cfg.models:
            m, ekf, sensor = relative_filter(name, variant, noise_cfg, s.position_std_m,
                                             second_order=cfg.filters.second_order_noise)
            first = initial_estimate(m, z[0], R)
            if cfg.filters.initialization == "two_point":
                start = initial_estimate(m, z[0], R, "two_point", z_next=z[1], dt=cfg.dt_s, x_ego=ego_hist.x[1])
                hist = run_filter(ekf, start, np.full(k - 1, cfg.dt_s), z[1:], sensor, x_ego=ego_hist.x[1:],
                                  P_ego=ego_hist.P[1:])
                x = np.concatenate([first.x[None], hist.x])
                P = np.concatenate([first.P[None], hist.P])
                nis = np.concatenate([np.full((1, n), np.nan), hist.nis])
            else:
                start = first
                hist = run_filter(ekf, first, np.full(k, cfg.dt_s), z, sensor, x_ego=ego_hist.x, P_ego=ego_hist.P)
                x, P, nis = hist.x, hist.P, hist.nis
            truth = _relative_truth(m, traj)
            key = f"{variant}/{name}"
            out["delta"][key] = position_error(x, p_true).T  # (n, K)
            truth_c, _ = canonical_heading(truth, None, m.state_names)
            x_c, P_c = canonical_heading(x, P, m.state_names)
            out["nees"][key] = nees(truth_c, x_c, P_c, m.angle_indices).T
            runs.append((key, m, ekf, sensor, hist, start, first, truth_c))
            out["nis"][key] = nis.T
            # Local observability (sec_numerical_observability_analysis) at the filter's estimates,
            # W = I as in the paper's Table I.
            rep = analyze(m, x.reshape(k * n, -1), ego_hist.x.reshape(k * n, -1), cfg.dt_s, sensor, directions=False)
            out["gramian_det"][key] = rep.determinant.reshape(k, n).T
            out["condition"][key] = rep.condition.reshape(k, n).T
            out["min_singular"][key] = rep.singular_values[:, -1].reshape(k, n).T
            # ... and at the true states (what an oracle would see), for comparison. The variants of
            # one model differ in their noise terms only, so at the truth their Jacobians are as a
            # rule the same: where A and H are equal bit for bit the report is too (its SVDs once)
            A_t, H_t = local_linearization(m, truth.reshape(k * n, -1), e.reshape(k * n, -1), cfg.dt_s, sensor)
            seen = at_truth.get(name)
            if seen is not None and np.array_equal(seen[0], A_t) and np.array_equal(seen[1], H_t):
                true_rep = seen[2]
            else:
                true_rep = observability_report(observability_matrix(A_t, H_t), None, m.state_names,
                                                directions=False, compiled=m.backend == "numba")
                at_truth[name] = (A_t, H_t, true_rep)
            out["gramian_det_true"][key] = true_rep.determinant.reshape(k, n).T
            out["position_var"][key] = (P[:, :, 0, 0] + P[:, :, 1, 1]).T
            if keep_examples:
                out["estimates"][key] = x[..., :2]
    for key, m, xs, Ps, truth_c in _smoothed(cfg, runs, z, ego_hist):
        out["smooth_delta"][key] = position_error(xs, p_true).T
        out["smooth_nees"][key] = nees(truth_c, *canonical_heading(xs, Ps, m.state_names), m.angle_indices).T
    if global_baseline:
        ekf_g, sensor_g = setup_global_baseline(s.position_std_m, sensor_e, noise_cfg)
        start = global_baseline_initial(z[0], R, ego_hist.x[0], ego_hist.P[0])
        glob = run_filter(ekf_g, start, np.full(k, cfg.dt_s), np.concatenate([z, z_ego], axis=2), sensor_g)
        out["position_var"]["global"] = (glob.P[:, :, 0, 0] + glob.P[:, :, 1, 1]).T
        g = glob.x
        rel = np.stack(global_to_ego(g[..., 0], g[..., 1], g[..., 6], g[..., 7], g[..., 8]), axis=-1)
        out["global_delta"] = position_error(rel, p_true).T
    out["bound"] = _bound(cfg, traj, z, R, ego_hist.P)
    if cfg.imm.enabled:
        out["imm"] = _imm_task(cfg, traj, z, R, ego_hist, noise_cfg, p_true)
    if keep_examples:
        out["examples"] = {"ego": e[..., :3], "target": traj.target[..., :3], "relative": p_true,
                           "kinds": list(traj.kinds)}
    return out


@dataclass(eq=False)
class StudyResult(ArrayRecord):
    """Everything the study measured; :meth:`summary` is the content of results.json."""

    config: StudyConfig
    jerk_noise: float
    delta: dict[str, np.ndarray]  # "variant/model" -> (J, K) position errors, m
    nees: dict[str, np.ndarray]
    nis: dict[str, np.ndarray]
    kinds: list[str]
    examples: dict = field(default_factory=dict)
    realism: dict = field(default_factory=dict)
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)  # other columns keyed by "variant/model"
    gramian_det: dict[str, np.ndarray] = field(default_factory=dict)  # (J, K), local form, at the estimates
    condition: dict[str, np.ndarray] = field(default_factory=dict)  # (J, K) condition number of O
    position_var: dict[str, np.ndarray] = field(default_factory=dict)  # (J, K) P_xx + P_yy; "global" baseline
    min_singular: dict[str, np.ndarray] = field(default_factory=dict)  # (J, K) smallest singular value of O
    gramian_det_true: dict[str, np.ndarray] = field(default_factory=dict)  # (J, K) det at the true states
    smooth_delta: dict[str, np.ndarray] = field(default_factory=dict)  # (J, K) RTS smoother position errors
    smooth_nees: dict[str, np.ndarray] = field(default_factory=dict)  # (J, K) RTS smoother NEES
    bound: dict[str, np.ndarray] = field(default_factory=dict)  # "pcrb", "smoother": (J, K) position MSE bounds
    global_delta: np.ndarray | None = None  # (J, K) the joint global baseline's errors (global_baseline=True)
    imm: dict[str, np.ndarray] = field(default_factory=dict)  # the IMM's delta, nees, nis, smooth_*: (J, K);
    #                                                             mode_probabilities (J, K, M)

    def bound_rmse(self, which: str) -> float | None:
        """sqrt(av_jk) of the position MSE bound *which* ("pcrb" or "smoother"), m."""
        return float(np.sqrt(np.mean(self.bound[which]))) if which in self.bound else None

    def anees_interval(self, variant: str, model: str) -> tuple[float, float]:
        """The two-sided 95 % interval of ANEES for a consistent filter (:func:`anees_interval`:
        J trajectories of K steps give chi2(J n) / J; errors are correlated in time, so the
        J K n interval would be too narrow; tests/test_filters.py)."""
        J, K = self.delta[f"{variant}/{model}"].shape
        return anees_interval([K] * J, _state_dimension(model))

    def _bound_metrics(self, variant: str, model: str) -> dict:
        """ANEES's 95 % interval, the bound and efficiency = RMSE / bound RMSE, and the smoother's
        RMSE, ANEES and RMSE over the smoother bound (``smoother_*``)."""
        key = f"{variant}/{model}"
        lo, hi = self.anees_interval(variant, model)
        out: dict = {"anees_95_interval": [lo, hi]}
        pcrb_rmse = self.bound_rmse("pcrb")
        if pcrb_rmse is not None:
            rmse = float(np.sqrt(np.mean(self.delta[key] ** 2)))
            out.update({"pcrb_rmse_m": pcrb_rmse, "efficiency": rmse / pcrb_rmse})
        if key in self.smooth_delta:
            out.update({f"smoother_{k}": v for k, v in self.smoother_metrics(variant, model).items()})
        return out

    def smoother_metrics(self, variant: str, model: str) -> dict:
        """The RTS smoother's errors and NEES (the study's figures) and its RMSE over the smoother bound."""
        key = f"{variant}/{model}"
        out = summarize(self.smooth_delta[key], self.smooth_nees[key])
        bound = self.bound_rmse("smoother")
        if bound is not None:
            out["efficiency"] = out["rmse_m"] / bound
        return out

    def imm_metrics(self) -> dict:
        """The IMM's figures (docs/imm.md): the study's metrics and ANEES interval, the mean mode
        probabilities, the IMM smoother's, and per target kind its RMSE beside the best single
        model's (the configured models, top variant)."""
        cfg, d = self.config, self.imm
        out = summarize(d["delta"], d["nees"], d["nis"])
        out["modes"] = [f"{m} x{s:g}" for m, s in zip(cfg.imm.models, cfg.imm.noise_scales, strict=True)]
        out["output_mode"] = cfg.imm.output
        J, K = d["delta"].shape
        out["anees_95_interval"] = list(anees_interval(
            [K] * J, _state_dimension(cfg.imm.models[cfg.imm.output])))
        out["mode_probability_mean"] = [float(v) for v in d["mode_probabilities"].mean(axis=(0, 1))]
        out["smoother"] = summarize(d["smooth_delta"], d["smooth_nees"])
        top = top_variant(cfg.variants)
        kinds = np.asarray(self.kinds)
        by_kind = {}
        for kind in dict.fromkeys(self.kinds):
            sel = kinds == kind
            single = {mm: float(np.sqrt(np.mean(self.delta[f"{top}/{mm}"][sel] ** 2))) for mm in cfg.models}
            best = min(single, key=single.get)
            rmse = float(np.sqrt(np.mean(d["delta"][sel] ** 2)))
            by_kind[kind] = {"trajectories": int(sel.sum()), "rmse_m": rmse, "best_single_model": f"{top}/{best}",
                             "best_single_rmse_m": single[best], "single_rmse_m": single}
        out["by_kind"] = by_kind
        return out

    def metrics(self, variant: str, model: str) -> dict:
        key = f"{variant}/{model}"
        out = summarize(self.delta[key], self.nees[key], self.nis[key])
        out.update(self._bound_metrics(variant, model))
        if key in self.gramian_det:
            det, cond = self.gramian_det[key], self.condition[key]
            out.update({"gramian_det_min": float(det.min()), "gramian_det_max": float(det.max()),
                        "poorly_observable_fraction": float(np.mean(cond > POOR_CONDITION)),
                        "gramian_det_true_min": float(self.gramian_det_true[key].min()),
                        "gramian_det_true_max": float(self.gramian_det_true[key].max())})
        out.update(self.extra.get(key, {}))
        return out

    def summary(self) -> dict:
        cfg = self.config
        variants = {v: {m: self.metrics(v, m) for m in cfg.models} for v in cfg.variants}
        top_name = top_variant(cfg.variants)
        top = variants[top_name]
        extra = {}
        if self.smooth_delta:
            extra["smoother"] = {m: self.smoother_metrics(top_name, m) for m in cfg.models}
        if self.global_delta is not None:
            extra["global_baseline"] = summarize(self.global_delta)
        if self.bound:
            extra["pcrb_rmse_m"] = self.bound_rmse("pcrb")
            extra["smoother_bound_rmse_m"] = self.bound_rmse("smoother")
            extra["bound_model"] = (f"{BOUND_MODEL} (exact) with the scenario's CTRA noise and heading perturbation, "
                                    "Jacobians at the true states (docs/bounds.md)")
        if self.imm:
            extra["imm"] = self.imm_metrics()
        return {"seed": cfg.seed, "trajectories": cfg.trajectories, "config": cfg.to_dict(),
                "jerk_noise_m2ps6": self.jerk_noise, "models": top, "variants": variants, **extra,
                "paper": {m: {"av_max_error_m": PAPER_TABLE[m][0], "av_mean_error_m": PAPER_TABLE[m][1],
                              "gramian_det_min": PAPER_GRAMIAN[m][0], "gramian_det_max": PAPER_GRAMIAN[m][1]}
                          for m in cfg.models}}


#: Steps of the miniature study task that :func:`warm_up` runs.
WARM_UP_STEPS = 4


def _warm_up_task(cfg: StudyConfig, global_baseline: bool, helpers: tuple[Callable[[], object], ...] = ()) -> None:
    """One study task on a miniature of *cfg* (one trajectory of a few steps): it builds, or loads,
    every compiled model and kernel the real tasks use, and nothing else. *helpers* are called
    first: the hand-written compiled loops (:func:`_helpers`) that both halves would compile at the
    same time, or the IMM's half on top of its heavier work; the other half then finds them in
    numba's cache."""
    for prepare in helpers:
        prepare()
    mini = replace(cfg, trajectories=1, duration_s=WARM_UP_STEPS * cfg.dt_s)
    _study_task(mini, 0, 1, 1.0, False, global_baseline)


def _helpers(cfg: StudyConfig) -> tuple[Callable[[], object], ...]:
    """The hand-written compiled loops *cfg*'s tasks use, each compiled (or loaded) by a call:
    singular values and batched solves (1–1.6 s each to compile), and with the IMM the
    conversions' reset (as long), its update's mixture step and its smoother's backward pass (2.7 s)."""
    imm = (prepare_reset, imm_update_pass, prepare_imm_smoother) if cfg.imm.enabled else ()
    return (singular_values_pass, batched_solve_pass, *imm)


def warm_up(cfg: StudyConfig, *, executor: Executor | None = None, global_baseline: bool = False) -> None:
    """Build (or load) every compiled model and filter kernel the study's tasks use, before the
    tasks run (so that the workers load them from the cache instead of compiling them side by
    side), by running one study task on a miniature of *cfg*.

    With an *executor* (the study's process pool, :func:`~.executors.task_pool`, or a Dask
    client's) the miniature runs there, split into two halves of the variants that run at the
    same time (the IMM with the half that holds its variant, the shared compiled helpers with the
    other): a cold cache derives and compiles in about half the wall time, and each worker keeps
    what it built or loaded for the study's tasks. Without one it runs in this process.

    Parameters
    ----------
    cfg : StudyConfig
        The study whose kernels to build.
    executor : Executor, optional
        Where the miniature runs (None: here).
    global_baseline : bool
        Also build the global joint baseline's kernels (the observability study runs it).
    """
    if executor is None:
        _warm_up_task(cfg, global_baseline)
        return
    halves = [cfg.variants[0::2], cfg.variants[1::2]] if len(cfg.variants) > 1 else [cfg.variants]
    # the IMM goes with the half that builds its variant's models (the other would derive them too)
    imm_half = 1 if len(halves) > 1 and cfg.imm.variant in halves[1] else 0
    parts = [replace(cfg, variants=v, imm=replace(cfg.imm, enabled=cfg.imm.enabled and k == imm_half))
             for k, v in enumerate(halves)]
    # the half without the IMM (the lighter) compiles the shared helpers first, for both
    helpers = _helpers(cfg) if len(parts) > 1 else ()
    map_tasks(_warm_up_task, [(c, global_baseline, () if k == imm_half else helpers) for k, c in enumerate(parts)],
              executor=executor)


def run_study(cfg: StudyConfig, *, executor: Executor | None = None, workers: int = 1,
              progress: Progress | None = None, global_baseline: bool = False, chunk: int = CHUNK) -> StudyResult:
    """Run the study of *cfg*; trajectories go through *executor* (or a process pool of
    *workers*) in tasks of *chunk* trajectories (default :data:`CHUNK`)."""
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise InputError(f"chunk: expected a number of trajectories per task >= 1, got {chunk!r}")
    t0 = time.perf_counter()
    with task_pool(executor, workers) as pool:  # one pool: its workers keep the kernels they load
        warm_up(cfg, executor=pool, global_baseline=global_baseline)
        jerk = (estimate_jerk_noise(cfg, pool) if cfg.filters.jerk_noise == "estimate"
                else float(cfg.filters.jerk_noise))
        tasks = [(cfg, lo, hi, jerk, lo == 0, global_baseline) for lo, hi in _chunks(cfg, chunk)]
        parts = map_tasks(_study_task, tasks, executor=pool, progress=progress)
    fields_ = ("delta", "nees", "nis", "gramian_det", "condition", "position_var", "min_singular",
               "gramian_det_true", "smooth_delta", "smooth_nees", "bound")
    cat = {f: {key: np.concatenate([p[f][key] for p in parts]) for key in parts[0][f]} for f in fields_}
    imm = {key: np.concatenate([p["imm"][key] for p in parts]) for key in parts[0]["imm"]} if "imm" in parts[0] \
        else {}
    realism = {who: np.concatenate([p["realism"][who] for p in parts], axis=1) for who in ("ego", "target")}
    examples = dict(parts[0].get("examples", {}), estimates=parts[0]["estimates"])
    return StudyResult(cfg, jerk, cat["delta"], cat["nees"], cat["nis"], _kinds(cfg), examples, realism,
                       time.perf_counter() - t0, gramian_det=cat["gramian_det"], condition=cat["condition"],
                       position_var=cat["position_var"], min_singular=cat["min_singular"],
                       gramian_det_true=cat["gramian_det_true"], smooth_delta=cat["smooth_delta"],
                       smooth_nees=cat["smooth_nees"], bound=cat["bound"], imm=imm,
                       global_delta=np.concatenate([p["global_delta"] for p in parts]) if global_baseline else None)
