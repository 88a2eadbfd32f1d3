"""Reference trajectories of the study: ego and target from the CTRA model (app_CTRA_model).

Every trajectory has its own random stream (``numpy.random.SeedSequence(seed).spawn``), so a
trajectory's content never depends on how trajectories are grouped into batches or workers.

Scenario kinds (:attr:`Scenario.kind`):

* ``paper`` — the paper as written: CTRA with the noise (nu_psi_ddot, nu_a_dot) redrawn every
  40 ms for 20 s, then white noise added to psi. Yaw rate and acceleration random-walk freely:
  after 20 s their standard deviations are sqrt(1 * 0.04^2 * 500) ~ 0.9 rad/s and
  sqrt(25 * 0.04^2 * 500) ~ 4.5 m/s^2, and the speed's ~ 50 m/s, so speeds leave any road
  vehicle's range and turn negative (docs/study.md measures it).
* ``realistic`` — the same noise, but yaw rate and acceleration relax to zero with time
  constant ``relax_time_s`` and are clipped so that |a| <= max_acceleration, |v psi_dot| <=
  max_lateral_acceleration and 0 <= v <= max_speed.

Target kinds (cycled over trajectories): ``followed`` (25-40 m ahead in the ego's lane, similar
speed), ``oncoming`` (60-100 m ahead in the opposite lane), ``crossing`` (30-50 m ahead,
crossing from the right), ``stopping`` (a followed car that brakes to a standstill, waits and
drives off again: the case where model C loses observability).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._records import ArrayRecord
from ..compiled.global_model import GlobalTransition
from ..defaults import PAPER_CTRA_NOISE
from ..settings import Settings, choice, names, pair, positive, setting

TARGET_KINDS = ("followed", "oncoming", "crossing", "stopping")
SCENARIO_KINDS = ("paper", "realistic")


@dataclass(frozen=True)
class Scenario(Settings):
    """How the reference trajectories are generated (the ``[scenario]`` section of the study)."""

    title = "reference trajectories (section Simulation setup); docs/study.md explains every CHOICE"
    kind: str = setting("paper", '"paper": CTRA noise redrawn every step, as written; "realistic": bounded',
                        choice(SCENARIO_KINDS))
    ctra_noise: tuple[float, float] = setting(
        PAPER_CTRA_NOISE, "cov(nu_psi_ddot, nu_a_dot) = diag(1 rad^2/s^4, 25 m^2/s^6), ego and target",
        pair(allow_zero=True))
    heading_perturbation_std_rad: float = setting(
        0.0008, "CHOICE: white noise added to psi after every step; = sigma_psi_ddot dt^2 / 2",
        positive(allow_zero=True))
    targets: tuple[str, ...] = setting(("followed", "oncoming", "crossing"),
                                       "CHOICE: target kinds, cycled over the trajectories", names(TARGET_KINDS))
    ego_speed_mps: tuple[float, float] = setting((10.0, 25.0), "CHOICE: initial ego speed, uniform in this range",
                                                 pair(ordered=True, allow_zero=True))
    relax_time_s: float = setting(2.0, "realistic only: yaw rate and acceleration relax to zero with this time",
                                  positive())
    max_speed_mps: float = setting(40.0, "realistic only", positive())
    max_acceleration_mps2: float = setting(4.0, "realistic only", positive())
    max_lateral_acceleration_mps2: float = setting(4.0, "realistic only", positive())

_CTRA = None


def _ctra() -> GlobalTransition:
    global _CTRA
    if _CTRA is None:
        _CTRA = GlobalTransition("ctra")
    return _CTRA


@dataclass(frozen=True, eq=False)
class Trajectories(ArrayRecord):
    """Global CTRA states (x, y, psi, psi_dot, v, a): ego (K, N, 6), target (K, N, 6)."""

    ego: np.ndarray
    target: np.ndarray
    kinds: tuple[str, ...]


def _initial_target(kind: str, ego0: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x, y, psi, _, v, _ = ego0
    c, s = np.cos(psi), np.sin(psi)
    if kind in ("followed", "stopping"):
        ahead, left, heading, speed = rng.uniform(25, 40), rng.uniform(-1, 1), psi, v + rng.uniform(-2, 2)
    elif kind == "oncoming":
        ahead, left, heading = rng.uniform(60, 100), 3.5 + rng.uniform(-0.5, 0.5), psi + np.pi
        speed = rng.uniform(10, 25)
    else:  # crossing from the right
        ahead, left, heading, speed = rng.uniform(30, 50), -rng.uniform(25, 35), psi + np.pi / 2, rng.uniform(8, 15)
    return np.array([x + c * ahead - s * left, y + s * ahead + c * left, heading, 0.0, max(speed, 0.0), 0.0])


#: The stopping target's profile (s): it brakes from STOP_BRAKE_S to a standstill at STOP_STANDSTILL_S,
#: waits until STOP_PULL_AWAY_S, then pulls away at STOP_PULL_AWAY_MPS2.
STOP_BRAKE_S, STOP_STANDSTILL_S, STOP_PULL_AWAY_S = 3.0, 7.0, 11.0
STOP_PULL_AWAY_MPS2 = 1.5


def _stopping_profile(t: float, v0: float) -> tuple[float, float]:
    """(acceleration, yaw rate) of the stopping target at time *t* (see STOP_*)."""
    if t < STOP_BRAKE_S:
        return 0.0, 0.0
    if t < STOP_STANDSTILL_S:
        return -v0 / (STOP_STANDSTILL_S - STOP_BRAKE_S), 0.0
    if t < STOP_PULL_AWAY_S:
        return 0.0, 0.0
    return STOP_PULL_AWAY_MPS2, 0.0


def generate(cfg: Scenario, steps: int, dt: float, seeds: list[np.random.SeedSequence],
             kinds: list[str]) -> Trajectories:
    """Reference trajectories for the given per-trajectory seeds and target kinds."""
    n = len(seeds)
    rngs = [np.random.default_rng(s) for s in seeds]
    ego = np.zeros((steps, n, 6))
    tgt = np.zeros((steps, n, 6))
    for j, rng in enumerate(rngs):
        ego[0, j] = [0.0, 0.0, rng.uniform(-np.pi, np.pi), 0.0, rng.uniform(*cfg.ego_speed_mps), 0.0]
        tgt[0, j] = _initial_target(kinds[j], ego[0, j], rng)
    sq = np.sqrt(cfg.ctra_noise)
    # All draws of trajectory j come from its own generator, in a fixed order.
    draws = np.stack([r.standard_normal((steps, 6)) for r in rngs], axis=1)  # (K, N, 6)
    nu_e, nu_t = draws[:, :, 0:2] * sq, draws[:, :, 2:4] * sq
    psi_e, psi_t = draws[:, :, 4] * cfg.heading_perturbation_std_rad, draws[:, :, 5] * cfg.heading_perturbation_std_rad
    stopping = np.array([k == "stopping" for k in kinds])
    v0_stop = tgt[0, :, 4].copy()
    ctra = _ctra()
    for k in range(steps - 1):
        e = ctra.transition(ego[k], dt, nu_e[k])
        t = ctra.transition(tgt[k], dt, nu_t[k])
        e[:, 2] += psi_e[k]
        t[:, 2] += psi_t[k]
        if cfg.kind == "realistic":
            e, t = _bounded(e, cfg, dt), _bounded(t, cfg, dt)
        if np.any(stopping):
            for j in np.flatnonzero(stopping):
                a, w = _stopping_profile((k + 1) * dt, v0_stop[j])
                t[j, 3], t[j, 5] = w, a
                t[j, 4] = max(t[j, 4], 0.0)
                if t[j, 4] == 0.0 and a < 0:
                    t[j, 5] = 0.0
        ego[k + 1], tgt[k + 1] = e, t
    return Trajectories(ego, tgt, tuple(kinds))


def _bounded(x: np.ndarray, cfg: Scenario, dt: float) -> np.ndarray:
    out = x.copy()
    relax = np.exp(-dt / cfg.relax_time_s)
    out[:, 3] *= relax
    out[:, 5] *= relax
    out[:, 4] = np.clip(out[:, 4], 0.0, cfg.max_speed_mps)
    out[:, 5] = np.clip(out[:, 5], -cfg.max_acceleration_mps2, cfg.max_acceleration_mps2)
    w_max = cfg.max_lateral_acceleration_mps2 / np.maximum(out[:, 4], 1.0)
    out[:, 3] = np.clip(out[:, 3], -w_max, w_max)
    return out


def cartesian(x: np.ndarray) -> np.ndarray:
    """CTRA states (..., 6) -> (x, y, x_dot, y_dot, x_ddot, y_ddot) over ground."""
    _, _, psi, w, v, a = np.moveaxis(x, -1, 0)
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([x[..., 0], x[..., 1], v * c, v * s, a * c - v * w * s, a * s + v * w * c], axis=-1)
