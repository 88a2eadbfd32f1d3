"""The result of one recording's evaluation: per-model errors, consistency, segments, the table."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..._records import ArrayRecord
from ...analysis.metrics import anees_interval, error_metrics, nis_metrics
from ...symbolic.derive import PAPER_MODELS
from ..config import EvaluationConfig, top_variant
from ..setup import BOUND_MODEL

#: Targets slower than this over ground (m/s) count as "slow" in the segment split (CommonRoad).
SLOW_TARGET_MPS = 2.0


@dataclass(eq=False)
class EvaluationResult(ArrayRecord):
    """Everything one recording's evaluation measured; :meth:`summary` is results.json."""

    format: str
    name: str
    path: str
    config: EvaluationConfig
    ground_truth: bool
    position_std_m: tuple[float, float]
    ids: list[str]
    t: np.ndarray
    z: np.ndarray
    truth: np.ndarray | None
    mask: np.ndarray
    turning: np.ndarray
    yaw_rate: np.ndarray
    delta: dict
    nees: dict
    nis: dict
    innovation: dict
    estimate: dict
    egos: list[str]
    noise_estimate: dict
    seconds: float = 0.0
    meta: dict = field(default_factory=dict)
    target_speed: np.ndarray | None = None
    smooth_delta: dict = field(default_factory=dict)  # RTS smoother position errors, like delta
    smooth_nees: dict = field(default_factory=dict)   # RTS smoother position NEES
    bound: dict = field(default_factory=dict)  # "pcrb", "smoother": (K, N) position MSE bounds, NaN unmeasured
    mode_probabilities: dict = field(default_factory=dict)  # "imm": (K, N, M) mode probabilities, NaN unmeasured

    @property
    def keys(self) -> list[str]:
        return [f"{v}/{m}" for v in self.config.variants for m in self.config.models]

    def model_metrics(self, key: str) -> dict:
        out: dict = {}
        if key in self.delta:
            out.update(error_metrics(self.delta[key]))
        if key in self.nees:
            v = self.nees[key][np.isfinite(self.nees[key])]
            out["anees_position"] = float(v.mean()) if v.size else None
            out["nees_dim"] = 2
        if key in self.nis:
            dim = self.innovation[key].shape[-1]
            out.update(nis_metrics(self.nis[key], self.innovation[key], dim))
        out.update(self._bound_metrics(key))
        return out

    def bound_rmse(self, which: str) -> float | None:
        """sqrt of the mean position MSE bound *which* ("pcrb", "smoother") over the measured steps."""
        b = self.bound.get(which)
        return None if b is None or not np.any(np.isfinite(b)) else float(np.sqrt(np.nanmean(b)))

    def _efficiency(self, delta: np.ndarray, which: str) -> float | None:
        """RMSE over the bound's RMSE, both over the steps that have a bound."""
        b = self.bound.get(which)
        if b is None or not np.any(np.isfinite(b)):
            return None
        ok = np.isfinite(b) & np.isfinite(delta)
        return float(np.sqrt(np.mean(delta[ok] ** 2)) / np.sqrt(np.mean(b[ok])))

    def smoother_metrics(self, key: str) -> dict:
        """The RTS smoother's errors, position NEES and RMSE over the smoother bound."""
        out = error_metrics(self.smooth_delta[key])
        v = self.smooth_nees[key][np.isfinite(self.smooth_nees[key])]
        out["anees_position"] = float(v.mean()) if v.size else None
        out["efficiency"] = self._efficiency(self.smooth_delta[key], "smoother")
        return out

    def _bound_metrics(self, key: str) -> dict:
        """Position ANEES's 95 % interval (:func:`anees_interval` over the tracks, each weighted by
        the steps it was evaluated at), the bound, the efficiency RMSE / bound and the smoother's
        figures (``smoother_*``)."""
        out: dict = {}
        if key in self.nees:
            lo, hi = anees_interval(np.isfinite(self.nees[key]).sum(axis=0), 2)
            out["anees_95_interval"] = [lo, hi] if np.isfinite(lo) else None
        if key in self.delta and self.bound:
            out["pcrb_rmse_m"] = self.bound_rmse("pcrb")
            out["efficiency"] = self._efficiency(self.delta[key], "pcrb")
        if key in self.smooth_delta:
            out.update({f"smoother_{k}": v for k, v in self.smoother_metrics(key).items()})
        return out

    def imm_metrics(self) -> dict:
        """The IMM's figures (key ``"imm"``, docs/imm.md): those of every model, its modes and mean
        mode probabilities over the measured steps, and its smoother's where there are labels."""
        imm = self.config.imm
        out = self.model_metrics("imm")
        out["modes"] = [f"{m} x{s:g}" for m, s in zip(imm.models, imm.noise_scales, strict=True)]
        out["output_mode"] = imm.output
        mu = self.mode_probabilities.get("imm")
        if mu is not None:
            ok = np.all(np.isfinite(mu), axis=-1)
            out["mode_probability_mean"] = [float(v) for v in mu[ok].mean(axis=0)] if np.any(ok) else None
        if "imm" in self.smooth_delta:
            out["smoother"] = self.smoother_metrics("imm")
        return out

    def segment_metrics(self) -> dict:
        """Mean error and RMSE per model over the straight and the turning steps."""
        if not self.ground_truth:
            return {}
        out = {}
        segs = [("straight", ~self.turning & self.mask), ("turning", self.turning & self.mask)]
        if self.target_speed is not None and np.any(np.isfinite(self.target_speed)):
            slow = np.where(np.isfinite(self.target_speed), np.abs(self.target_speed), np.inf) < SLOW_TARGET_MPS
            fast = np.where(np.isfinite(self.target_speed), np.abs(self.target_speed), -np.inf) >= SLOW_TARGET_MPS
            segs += [("target_slow", slow & self.mask), ("target_moving", fast & self.mask)]
        for seg, sel in segs:
            row = {"steps": int(sel.sum())}
            for key in ["raw", *self.keys, *(["global"] if "global" in self.delta else [])]:
                d = self.delta[key][sel]
                row[key] = ({"mean_error_m": float(d.mean()), "rmse_m": float(np.sqrt(np.mean(d**2)))}
                            if d.size else None)
            out[seg] = row
        return out

    def summary(self) -> dict:
        variants = {v: {m: self.model_metrics(f"{v}/{m}") for m in self.config.models} for v in self.config.variants}
        top = variants[top_variant(self.config.variants)]
        out = {
            "recording": {"format": self.format, "name": self.name, "path": self.path},
            "ground_truth": self.ground_truth,
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.config).items()},
            "position_std_m": list(self.position_std_m),
            "tracks": len(self.ids), "measured_steps": int(self.mask.sum()),
            "egos": self.egos,
            "models": top, "variants": variants,
            "baselines": {},
            "noise_estimate": self.noise_estimate,
            **self.meta,
        }
        if self.ground_truth:
            out["baselines"]["measurement"] = error_metrics(self.delta["raw"])
            if "global" in self.delta:
                out["baselines"]["global"] = self.model_metrics("global")
            out["segments"] = self.segment_metrics()
            out["ordering"] = self.ordering()
        if self.smooth_delta:
            top_name = top_variant(self.config.variants)
            out["smoother"] = {m: self.smoother_metrics(f"{top_name}/{m}") for m in self.config.models}
        if "imm" in self.nis:
            out["imm"] = self.imm_metrics()
        if self.bound:
            out["pcrb_rmse_m"] = self.bound_rmse("pcrb")
            out["smoother_bound_rmse_m"] = self.bound_rmse("smoother")
            out["bound_model"] = (f"{BOUND_MODEL} (exact) with the filters' own noise model along the labelled "
                                  "trajectories (docs/bounds.md)")
        return out

    def ordering(self) -> dict:
        """Whether C < B < A holds, per variant and figure, overall and per segment."""
        res = {}
        seg = self.segment_metrics()
        for v in self.config.variants:
            if not all(m in self.config.models for m in PAPER_MODELS):
                break
            met = {m: error_metrics(self.delta[f"{v}/{m}"]) for m in PAPER_MODELS}
            row = {f: bool(met["C"][f] < met["B"][f] < met["A"][f]) for f in ("av_max_error_m", "av_mean_error_m",
                                                                                 "rmse_m")}
            for s in seg:
                r = seg[s]
                if r.get(f"{v}/A") is not None:
                    row[f"{s}_mean_error_m"] = bool(r[f"{v}/C"]["mean_error_m"] < r[f"{v}/B"]["mean_error_m"]
                                                    < r[f"{v}/A"]["mean_error_m"])
            res[v] = row
        return res

    def table(self) -> str:
        """The per-model table, printed by ``egotrack evaluate``."""
        s = self.summary()
        head = f"{'model':<12}{'av max Δ [m]':>14}{'av mean Δ [m]':>15}{'RMSE [m]':>10}{'ANEES(p)':>10}" \
               f"{'mean NIS':>10}{'NIS in 95%':>12}{'RMSE/bound':>12}"
        lines = [f"{self.format} {self.name}: {len(self.ids)} target tracks, {int(self.mask.sum())} measured steps, "
                 f"σ_pos = {self.position_std_m[0]:.3g}/{self.position_std_m[1]:.3g} m "
                 f"({'synthetic, vs labels' if self.ground_truth else 'estimated from the radar data'})",
                 head, "-" * len(head)]

        def f(x, spec=".3f"):
            return "—" if x is None else format(x, spec)

        rows = []
        if self.ground_truth:
            rows.append(("measurement", s["baselines"]["measurement"]))
        for v in self.config.variants:
            for m in self.config.models:
                rows.append((f"{v}/{m}", s["variants"][v][m]))
        for v in self.config.variants:
            for m in self.config.models:
                if f"{v}/{m}" in self.smooth_delta:
                    rows.append((f"{v}/{m} RTS", self.smoother_metrics(f"{v}/{m}")))
        if "imm" in s:
            rows.append(("imm", s["imm"]))
            if "smoother" in s["imm"]:
                rows.append(("imm smoother", s["imm"]["smoother"]))
        if "global" in s["baselines"]:
            rows.append(("global", s["baselines"]["global"]))
        for label, r in rows:
            lines.append(f"{label:<12}{f(r.get('av_max_error_m')):>14}{f(r.get('av_mean_error_m')):>15}"
                         f"{f(r.get('rmse_m')):>10}{f(r.get('anees_position'), '.2f'):>10}"
                         f"{f(r.get('nis_mean'), '.2f'):>10}{f(r.get('nis_in_95_fraction'), '.2f'):>12}"
                         f"{f(r.get('efficiency'), '.2f'):>12}")
        if self.bound:
            iv = s["models"][self.config.models[0]].get("anees_95_interval") or [float("nan")] * 2
            lines.append(f"  bound of {BOUND_MODEL}'s noise model linearised along the labels: RMSE "
                         f"{f(s['pcrb_rmse_m'])} m, smoother bound {f(s['smoother_bound_rmse_m'])} m (rows 'RTS': "
                         f"RMSE / smoother bound); ANEES(p) 95% interval "
                         f"[{iv[0]:.2f}, {iv[1]:.2f}] ({len(self.ids)} tracks of unequal length, 2 dof each)")
        if self.ground_truth:
            for seg, r in s["segments"].items():
                short = len(self.config.variants) == 1
                parts = [f"{'meas' if k == 'raw' else (k.split('/')[-1] if short else k)} {r[k]['mean_error_m']:.3f}"
                         for k in r if k != "steps" and r[k] is not None]
                lines.append(f"  {seg} ({r['steps']} steps): mean Δ " + ", ".join(parts))
        ne = self.noise_estimate
        if ne.get("sigma_x_m") is not None:
            lines.append(f"  position noise from second differences of the {'labels' if self.ground_truth else 'radar'}"
                         f": σx {ne['sigma_x_m']:.3f} m, σy {ne['sigma_y_m']:.3f} m")
        lines.append(f"  ({self.seconds:.1f} s)")
        return "\n".join(lines)


