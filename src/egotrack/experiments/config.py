"""Study configuration: the paper's setup as an embedded TOML file, validated field by field.

``load_config(path=None, overrides=...)`` returns a :class:`StudyConfig`; every value is
checked and a bad one raises :class:`ConfigError` naming the field, the value and what is
allowed. Unknown fields are errors too (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from ..errors import EgotrackError
from ..symbolic.derive import PAPER_MODELS, VARIANTS

TARGET_KINDS = ("followed", "oncoming", "crossing", "stopping")
SCENARIO_KINDS = ("paper", "realistic")


class ConfigError(EgotrackError, ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


def default_config_text() -> str:
    """The embedded default configuration (the paper's setup), as TOML text."""
    return resources.files("egotrack.experiments.data").joinpath("paper.toml").read_text(encoding="utf-8")


@dataclass(frozen=True)
class ScenarioConfig:
    kind: str = "paper"
    ctra_noise: tuple[float, float] = (1.0, 25.0)
    heading_perturbation_std_rad: float = 0.0008
    targets: tuple[str, ...] = ("followed", "oncoming", "crossing")
    ego_speed_mps: tuple[float, float] = (10.0, 25.0)
    relax_time_s: float = 2.0
    max_speed_mps: float = 40.0
    max_acceleration_mps2: float = 4.0
    max_lateral_acceleration_mps2: float = 4.0


@dataclass(frozen=True)
class SensorConfig:
    position_std_m: tuple[float, float] = (1.0, 1.0)
    yaw_rate_std_radps: float = 0.01
    speed_std_mps: float = 0.1
    longitudinal_acceleration_std_mps2: float = 0.1
    lateral_acceleration_std_mps2: float = 0.1


@dataclass(frozen=True)
class FilterConfig:
    ego_noise: tuple[float, float] = (1.0, 25.0)
    ctra_target_noise: tuple[float, float] = (1.0, 25.0)
    jerk_noise: float | str = "estimate"
    second_order_noise: bool = False
    initialization: str = "paper"


@dataclass(frozen=True)
class StudyConfig:
    seed: int = 0
    trajectories: int = 50
    duration_s: float = 20.0
    dt_s: float = 0.04
    models: tuple[str, ...] = ("A", "B", "C")
    variants: tuple[str, ...] = ("paper", "exact")
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    filters: FilterConfig = field(default_factory=FilterConfig)

    @property
    def steps(self) -> int:
        return round(self.duration_s / self.dt_s) + 1

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _positive(path: str, v: Any, *, allow_zero: bool = False) -> float:
    bad_type = isinstance(v, bool) or not isinstance(v, int | float)
    if bad_type or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{path}: expected a finite number {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    return float(v)


def _pair(path: str, v: Any, *, ordered: bool = False, allow_zero: bool = False) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ConfigError(f"{path}: expected a list of two numbers, got {v!r}")
    a, b = (_positive(f"{path}[{i}]", x, allow_zero=allow_zero) for i, x in enumerate(v))
    if ordered and a > b:
        raise ConfigError(f"{path}: expected [low, high] with low <= high, got {v!r}")
    return a, b


def _choice(path: str, v: Any, allowed: tuple[str, ...]) -> str:
    if v not in allowed:
        raise ConfigError(f"{path}: expected one of {', '.join(allowed)}, got {v!r}")
    return v


def _names(path: str, v: Any, allowed: tuple[str, ...]) -> tuple[str, ...]:
    if not isinstance(v, list | tuple) or not v:
        raise ConfigError(f"{path}: expected a non-empty list from {', '.join(allowed)}, got {v!r}")
    for i, x in enumerate(v):
        _choice(f"{path}[{i}]", x, allowed)
    if len(set(v)) != len(v):
        raise ConfigError(f"{path}: repeated entries in {v!r}")
    return tuple(v)


def _check_keys(path: str, data: dict, cls) -> None:
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        where = f"[{path}]" if path else "top level"
        raise ConfigError(f"{where}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")


def _section(data: dict, name: str) -> dict:
    sec = data.get(name, {})
    if not isinstance(sec, dict):
        raise ConfigError(f"[{name}]: expected a table, got {sec!r}")
    return sec


def _integer(path: str, v: Any, low: int, high: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < low or (high is not None and v > high):
        bound = f">= {low}" + (f" and <= {high}" if high is not None else "")
        raise ConfigError(f"{path}: expected an integer {bound}, got {v!r}")
    return v


def parse_config(data: dict) -> StudyConfig:
    """Validate a configuration mapping (as read from TOML) into a StudyConfig."""
    _check_keys("", data, StudyConfig)
    sc, se, fi = _section(data, "scenario"), _section(data, "sensors"), _section(data, "filters")
    _check_keys("scenario", sc, ScenarioConfig)
    _check_keys("sensors", se, SensorConfig)
    _check_keys("filters", fi, FilterConfig)
    d_s, d_se, d_f = ScenarioConfig(), SensorConfig(), FilterConfig()
    scenario = ScenarioConfig(
        kind=_choice("scenario.kind", sc.get("kind", d_s.kind), SCENARIO_KINDS),
        ctra_noise=_pair("scenario.ctra_noise", sc.get("ctra_noise", d_s.ctra_noise), allow_zero=True),
        heading_perturbation_std_rad=_positive("scenario.heading_perturbation_std_rad",
                                               sc.get("heading_perturbation_std_rad",
                                                      d_s.heading_perturbation_std_rad), allow_zero=True),
        targets=_names("scenario.targets", sc.get("targets", d_s.targets), TARGET_KINDS),
        ego_speed_mps=_pair("scenario.ego_speed_mps", sc.get("ego_speed_mps", d_s.ego_speed_mps), ordered=True,
                            allow_zero=True),
        relax_time_s=_positive("scenario.relax_time_s", sc.get("relax_time_s", d_s.relax_time_s)),
        max_speed_mps=_positive("scenario.max_speed_mps", sc.get("max_speed_mps", d_s.max_speed_mps)),
        max_acceleration_mps2=_positive("scenario.max_acceleration_mps2",
                                        sc.get("max_acceleration_mps2", d_s.max_acceleration_mps2)),
        max_lateral_acceleration_mps2=_positive("scenario.max_lateral_acceleration_mps2",
                                                sc.get("max_lateral_acceleration_mps2",
                                                       d_s.max_lateral_acceleration_mps2)),
    )
    sensors = SensorConfig(
        position_std_m=_pair("sensors.position_std_m", se.get("position_std_m", d_se.position_std_m)),
        **{k: _positive(f"sensors.{k}", se.get(k, getattr(d_se, k)), allow_zero=True)
           for k in ("yaw_rate_std_radps", "speed_std_mps", "longitudinal_acceleration_std_mps2",
                     "lateral_acceleration_std_mps2")})
    if all(getattr(sensors, k) == 0 for k in ("yaw_rate_std_radps", "speed_std_mps",
                                              "longitudinal_acceleration_std_mps2", "lateral_acceleration_std_mps2")):
        raise ConfigError("sensors: at least one proprioceptive channel must be on (std > 0)")
    jerk = fi.get("jerk_noise", d_f.jerk_noise)
    if jerk != "estimate":
        if isinstance(jerk, str):
            raise ConfigError(f"filters.jerk_noise: expected \"estimate\" or a number > 0, got {jerk!r}")
        jerk = _positive("filters.jerk_noise", jerk)
    second = fi.get("second_order_noise", d_f.second_order_noise)
    if not isinstance(second, bool):
        raise ConfigError(f"filters.second_order_noise: expected true or false, got {second!r}")
    filters = FilterConfig(
        ego_noise=_pair("filters.ego_noise", fi.get("ego_noise", d_f.ego_noise), allow_zero=True),
        ctra_target_noise=_pair("filters.ctra_target_noise", fi.get("ctra_target_noise", d_f.ctra_target_noise)),
        jerk_noise=jerk, second_order_noise=second,
        initialization=_choice("filters.initialization", fi.get("initialization", d_f.initialization),
                               ("paper", "two_point")),
    )
    d = StudyConfig()
    dt = _positive("dt_s", data.get("dt_s", d.dt_s))
    duration = _positive("duration_s", data.get("duration_s", d.duration_s))
    if duration < 2 * dt:
        raise ConfigError(f"duration_s: must cover at least two steps of dt_s = {dt}, got {duration}")
    if abs(duration / dt - round(duration / dt)) > 1e-9 * duration / dt:
        raise ConfigError(f"duration_s: must be a whole number of steps of dt_s = {dt}, got {duration}")
    return StudyConfig(
        seed=_integer("seed", data.get("seed", d.seed), 0),
        trajectories=_integer("trajectories", data.get("trajectories", d.trajectories), 1, 1_000_000),
        duration_s=duration, dt_s=dt,
        models=_names("models", data.get("models", d.models), tuple(PAPER_MODELS)),
        variants=_names("variants", data.get("variants", d.variants), tuple(VARIANTS)),
        scenario=scenario, sensors=sensors, filters=filters,
    )


def load_config(path: str | Path | None = None, **overrides: Any) -> StudyConfig:
    """Read a TOML configuration (default: the embedded paper setup) and apply top-level
    ``overrides`` (e.g. ``seed=3``, ``trajectories=10``), then validate everything."""
    if path is None:
        text = default_config_text()
        where = "the default configuration"
    else:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"--config {path}: cannot read it ({exc.strerror})") from None
        where = str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    data.update({k: v for k, v in overrides.items() if v is not None})
    return parse_config(data)
