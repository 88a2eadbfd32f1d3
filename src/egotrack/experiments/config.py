"""The experiments' configuration, in the one style of :mod:`egotrack.settings`.

* :class:`StudyConfig` — the paper's study (``egotrack reproduce``, sweeps, the observability
  study), read from TOML: ``load_config(path=None, overrides=...)``; ``egotrack reproduce
  --print-config`` prints :func:`default_config_text`, the defaults with their documentation.
* :class:`EvaluationConfig` — ``egotrack evaluate`` on real recordings.

Every value is checked when a configuration is built, including by ``dataclasses.replace``;
a bad one raises :class:`~egotrack.errors.ConfigError` naming the field, the value and what is
allowed, and unknown fields are errors too (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..defaults import PAPER_CTRA_NOISE, PAPER_DT_S, PAPER_DURATION_S, PAPER_JERK_NOISE, PAPER_TRAJECTORIES
from ..errors import ConfigError
from ..filters.imm import markov_matrix, mode_probabilities
from ..settings import (
    Settings,
    boolean,
    choice,
    either,
    integer,
    names,
    optional,
    pair,
    positive,
    setting,
)
from ..simulation.detections import DetectionSettings
from ..simulation.scenarios import Scenario
from ..symbolic.derive import PAPER_MODELS, VARIANTS
from ..tracking.config import TrackerConfig

#: The most steps one trajectory (or recording grid) may have: 10^6 steps of 1 ms are 17 minutes;
#: a smaller step with the same duration is refused rather than run for hours.
MAX_STEPS = 1_000_000
#: The most trajectory-steps one study may run (50 trajectories x 501 steps is 2.5e4).
MAX_TRAJECTORY_STEPS = 50_000_000

_MODEL_NAMES = tuple(PAPER_MODELS)
_VARIANT_NAMES = tuple(VARIANTS)
_PROPRIOCEPTIVE = ("yaw_rate_std_radps", "speed_std_mps", "longitudinal_acceleration_std_mps2",
                   "lateral_acceleration_std_mps2")


@dataclass(frozen=True)
class SensorConfig(Settings):
    """Measurement noise of the study's sensors."""

    title = "measurement noise; 0 switches a proprioceptive channel off"
    position_std_m: tuple[float, float] = setting((1.0, 1.0), "CHOICE: relative position noise (x, y)", pair())
    yaw_rate_std_radps: float = setting(0.01, "CHOICE: proprioceptive noise", positive(allow_zero=True))
    speed_std_mps: float = setting(0.1, "", positive(allow_zero=True))
    longitudinal_acceleration_std_mps2: float = setting(0.1, "", positive(allow_zero=True))
    lateral_acceleration_std_mps2: float = setting(0.1, "", positive(allow_zero=True))

    def validate(self) -> None:
        if all(getattr(self, k) == 0 for k in _PROPRIOCEPTIVE):
            raise ConfigError("[sensors]: at least one proprioceptive channel must be on (std > 0)")

    def proprioceptive_sigmas(self) -> dict[str, float | None]:
        """The ego sensor's channels and their noise (None: off), as :func:`egotrack.sensors.proprioceptive`
        takes them."""
        return {"yaw_rate": self.yaw_rate_std_radps or None, "speed": self.speed_std_mps or None,
                "longitudinal_acceleration": self.longitudinal_acceleration_std_mps2 or None,
                "lateral_acceleration": self.lateral_acceleration_std_mps2 or None}


@dataclass(frozen=True)
class FilterConfig(Settings):
    """The filters' noise models and initialisation."""

    title = "the filters (the paper: the reference values)"
    ego_noise: tuple[float, float] = setting(PAPER_CTRA_NOISE, "ego CTRA process noise", pair(allow_zero=True))
    ctra_target_noise: tuple[float, float] = setting(PAPER_CTRA_NOISE, "model C target noise", pair())
    jerk_noise: float | str = setting(
        "estimate", 'models A, B: "estimate" from the reference trajectories (paper: ~325), or m^2/s^6',
        either("estimate", positive(below=1e12)))
    second_order_noise: bool = setting(False, "add second-order noise terms (docs/transitions.md); paper: first "
                                              "order", boolean())
    initialization: str = setting("paper", '"paper": measured entries from z_0, the rest zero; or "two_point"',
                                  choice(("paper", "two_point")))
    matched_perturbation: bool = setting(
        False, "add the scenario's heading perturbation (target and ego) to the filters' process noise, mapped "
               "into each model's coordinates (docs/bounds.md); paper: not modelled", boolean())
    smoother_iterations: int = setting(
        0, "RTS smoother: Gauss-Newton iterations after the EKF-RTS pass (the iterated smoother, docs/bounds.md); "
           "0: the plain EKF-RTS smoother", integer(0, 20))


def top_variant(variants: Sequence[str]) -> str:
    """The variant the headline figures come from: "exact" when it is run, else the first."""
    return "exact" if "exact" in variants else variants[0]


def _model_list(v: Any) -> tuple[str, ...]:
    """A non-empty list of paper model names (repeats allowed: one model with two noise levels)."""
    if isinstance(v, str) or not isinstance(v, list | tuple) or not v or len(v) > 8:
        raise ValueError(f"expected a list of 1 to 8 entries from {', '.join(_MODEL_NAMES)}, got {v!r}")
    for i, x in enumerate(v):
        if x not in _MODEL_NAMES:
            raise ValueError(f"[{i}]: expected one of {', '.join(_MODEL_NAMES)}, got {x!r}")
    return tuple(v)


def _numbers(v: Any, what: str = "numbers") -> tuple[float, ...]:
    if isinstance(v, str) or not isinstance(v, list | tuple) or not v:
        raise ValueError(f"expected a non-empty list of {what}, got {v!r}")
    out = []
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise ValueError(f"[{i}]: expected a number, got {x!r}")
        out.append(float(x))
    return tuple(out)


def _scales(v: Any) -> tuple[float, ...]:
    out = _numbers(v, "noise scales")
    for i, x in enumerate(out):
        if not 0 < x < 1e6:
            raise ValueError(f"[{i}]: expected a finite number > 0 and < 1e6, got {x!r}")
    return out


def _matrix(v: Any) -> tuple[tuple[float, ...], ...]:
    if isinstance(v, str) or not isinstance(v, list | tuple) or not v:
        raise ValueError(f"expected a list of rows (lists of numbers), got {v!r}")
    rows = []
    for i, row in enumerate(v):
        try:
            rows.append(_numbers(row, "numbers"))
        except ValueError as exc:
            raise ValueError(f"[{i}]: {exc}") from None
    return tuple(rows)


@dataclass(frozen=True)
class IMMConfig(Settings):
    """The interacting multiple model filter the study and ``egotrack evaluate`` add (docs/imm.md)."""

    title = "the IMM (docs/imm.md): modes, their Markov matrix and initial mode probabilities"
    enabled: bool = setting(True, "run the IMM beside the single models", boolean())
    models: tuple[str, ...] = setting(("B", "C"), "its modes: relative models (repeats allowed)", _model_list)
    noise_scales: tuple[float, ...] = setting(
        (0.1, 1.0), "CHOICE: each mode's target noise = scale x the single model's (B: 0.1 x jerk variance)", _scales)
    markov: tuple[tuple[float, ...], ...] = setting(
        ((0.99, 0.01), (0.01, 0.99)), "CHOICE: P(mode j next | mode i), per step (rows sum to 1; 0.99: 4 s "
                                      "mean sojourn at 40 ms)", _matrix)
    initial_probabilities: tuple[float, ...] = setting((0.5, 0.5), "mode probabilities of a new track", _numbers)
    output: int = setting(1, "the mode whose state space the IMM's estimate is given in (0-based)", integer(0, 7))
    variant: str = setting("exact", "the modes' transition variant", choice(_VARIANT_NAMES))
    conversion_order: int = setting(2, "order of the moments of an estimate converted between the modes' state "
                                       "spaces (docs/imm.md; 1: first order)", integer(1, 2))

    def validate(self) -> None:
        m = len(self.models)
        if len(self.noise_scales) != m:
            raise ConfigError(f"noise_scales: expected one per mode ({m}), got {len(self.noise_scales)}")
        if any(len(row) != m for row in self.markov) or len(self.markov) != m:
            raise ConfigError(f"markov: expected {m} rows of {m} numbers (one per mode), got "
                              f"{[len(r) for r in self.markov]}")
        if self.output >= m:
            raise ConfigError(f"output: expected a mode index 0 .. {m - 1}, got {self.output}")
        try:
            markov_matrix("markov", self.markov, m)
            mode_probabilities("initial_probabilities", self.initial_probabilities, m)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None


@dataclass(frozen=True)
class StudyConfig(Settings):
    """The paper's numerical study (section "Numerical results")."""

    seed: int = setting(0, "random seed", integer(0))
    trajectories: int = setting(PAPER_TRAJECTORIES, "the paper's 50 reference trajectories", integer(1, 1_000_000))
    duration_s: float = setting(PAPER_DURATION_S, "20 s each", positive())
    dt_s: float = setting(PAPER_DT_S, "measurements every 40 ms", positive())
    models: tuple[str, ...] = setting(_MODEL_NAMES, "the paper's models", names(_MODEL_NAMES))
    variants: tuple[str, ...] = setting(("paper", "exact"), "transition variants (docs/transitions.md)",
                                        names(_VARIANT_NAMES))
    scenario: Scenario = setting(Scenario, "")
    sensors: SensorConfig = setting(SensorConfig, "")
    filters: FilterConfig = setting(FilterConfig, "")
    imm: IMMConfig = setting(IMMConfig, "")

    def validate(self) -> None:
        dt, duration = self.dt_s, self.duration_s
        if duration < 2 * dt:
            raise ConfigError(f"duration_s: must cover at least two steps of dt_s = {dt}, got {duration}")
        if duration / dt > MAX_STEPS:
            raise ConfigError(f"duration_s, dt_s: {duration:g} s in steps of {dt:g} s are {duration / dt:.3g} steps; "
                              f"at most {MAX_STEPS} are allowed")
        if abs(duration / dt - round(duration / dt)) > 1e-9 * duration / dt:
            raise ConfigError(f"duration_s: must be a whole number of steps of dt_s = {dt}, got {duration}")
        if self.steps * self.trajectories > MAX_TRAJECTORY_STEPS:
            raise ConfigError(f"trajectories: {self.trajectories} x {self.steps} steps exceed the "
                              f"{MAX_TRAJECTORY_STEPS:.0e} trajectory-steps one study may run")

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.dt_s) + 1


_HEADER = (
    "egotrack reproduce: the paper's numerical study (section \"Numerical results\", Table I).",
    "Dump with `egotrack reproduce --print-config`, edit, pass back with --config FILE.",
    "Values the paper does not give are marked CHOICE; docs/study.md explains each and measures",
    "how much it matters.",
)


def default_config_text() -> str:
    """The default configuration (the paper's setup) as TOML text, with every field documented."""
    return StudyConfig().to_toml(_HEADER)


def parse_config(data: dict) -> StudyConfig:
    """Validate a configuration mapping (as read from TOML) into a StudyConfig."""
    return StudyConfig.from_dict(data)


def load_config(path: str | Path | None = None, **overrides: Any) -> StudyConfig:
    """Read a TOML configuration (default: the paper's setup) and apply top-level ``overrides``
    (e.g. ``seed=3``, ``trajectories=10``; None values are ignored), then validate everything."""
    if path is None:
        data: dict = {}
    else:
        try:
            raw = Path(path).read_bytes()
        except OSError as exc:
            raise ConfigError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"--config {path}: not UTF-8 text (byte {exc.start}); TOML files are UTF-8") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    data.update({k: v for k, v in overrides.items() if v is not None})
    return parse_config(data)


@dataclass(frozen=True)
class EvaluationConfig(Settings):
    """Every choice of ``egotrack evaluate`` (docs/real-data.md explains each)."""

    dt_s: float = setting(0.1, "filter rate: 10 Hz (grid of the labels; comma2k19: uniform)", positive())
    position_std_m: float | None = setting(
        None, "None: 0.3 m synthetic (ground truth), estimated from the data (comma2k19)", optional(positive()))
    yaw_rate_std_radps: float = setting(0.01, "synthetic proprioceptive noise and the ego EKF's R", positive())
    speed_std_mps: float = setting(0.1, "", positive())
    accel_lon_std_mps2: float = setting(0.1, "", positive())
    accel_lat_std_mps2: float = setting(0.1, "", positive())
    min_track_s: float = setting(3.0, "a target needs in-range samples spanning at least this", positive())
    max_range_m: float = setting(60.0, "samples farther from the ego are not measured", positive())
    models: tuple[str, ...] = setting(_MODEL_NAMES, "relative models", names(_MODEL_NAMES))
    variants: tuple[str, ...] = setting(("exact",), "transition variants", names(_VARIANT_NAMES))
    jerk_noise_m2ps6: float = setting(PAPER_JERK_NOISE, "models A, B: the paper's value (~325)",
                                      positive(below=1e12))
    ctra_target_noise: tuple[float, float] = setting(PAPER_CTRA_NOISE, "model C and the global baseline target",
                                                     pair())
    ego_noise: tuple[float, float] = setting(PAPER_CTRA_NOISE, "ego CTRA process noise", pair())
    egos: int = setting(3, "CommonRoad: this many longest vehicles act as ego in turn", integer(1, 1000))
    turning_yaw_rate_radps: float = setting(0.05, "|ego yaw rate| above this: the step counts as turning",
                                            positive())
    global_baseline: bool = setting(True, "the joint global-frame EKF (ground-truth runs only)", boolean())
    seed: int = setting(0, "seed of the synthetic noise", integer(0, 2**63 - 1))
    imm: IMMConfig = setting(IMMConfig, "")


@dataclass(frozen=True)
class TrackingConfig(Settings):
    """Every choice of ``egotrack track`` (docs/tracking.md explains each)."""

    seed: int = setting(0, "seed of the simulated detections and proprioceptive noise", integer(0, 2**63 - 1))
    duration_s: float = setting(20.0, "synthetic scene: duration", positive(below=3600.0))
    targets: int = setting(12, "synthetic scene: number of targets (kinds cycled)", integer(1, 10_000))
    model: str = setting("C", "the relative model every egotrack track runs", choice(_MODEL_NAMES))
    variant: str = setting("exact", "its transition variant", choice(_VARIANT_NAMES))
    associations: tuple[str, ...] = setting(("gnn", "jpda"), "egotrack trackers: gnn, jpda", names(("gnn", "jpda")))
    compare_stonesoup: bool = setting(False, "also run Stone Soup's GNN tracker: naive CV and egotrack's model",
                                      boolean())
    egos: int = setting(3, "CommonRoad: this many longest vehicles act as ego in turn", integer(1, 1000))
    dt_s: float = setting(0.1, "comma2k19: scan interval of the radar object list", positive())
    gospa_cutoff_m: float = setting(5.0, "GOSPA / OSPA cut-off c (p = 2, alpha = 2)", positive())
    turning_yaw_rate_radps: float = setting(0.05, "|ego yaw rate| above this: the scan counts as turning",
                                            positive())
    naive_cv_noise_m2ps3: float = setting(2.0, "Stone Soup naive CV: noise diffusion coefficient per axis",
                                          positive())
    stonesoup_min_points: int = setting(4, "Stone Soup: detections before its initiator confirms a track",
                                        integer(1, 100))
    yaw_rate_std_radps: float = setting(0.01, "synthetic proprioceptive noise and the ego EKF's R", positive())
    speed_std_mps: float = setting(0.1, "", positive())
    accel_lon_std_mps2: float = setting(0.1, "", positive())
    accel_lat_std_mps2: float = setting(0.1, "", positive())
    ego_pose_std_m: float = setting(0.2, "global-frame table: the recording's ego position uncertainty",
                                    positive(allow_zero=True))
    ego_heading_std_rad: float = setting(0.005, "global-frame table: the recording's ego heading uncertainty",
                                         positive(allow_zero=True))
    real_position_std_m: float | None = setting(
        None, "real detections (comma2k19): the noise every tracker assumes; None: estimated from the recording "
        "(detections.position_std_m where too few samples)", optional(positive()))
    detections: DetectionSettings = setting(DetectionSettings, "")
    tracker: TrackerConfig = setting(TrackerConfig, "")


__all__ = ["MAX_STEPS", "EvaluationConfig", "FilterConfig", "IMMConfig", "SensorConfig", "StudyConfig",
           "TrackingConfig", "default_config_text", "load_config", "parse_config"]
