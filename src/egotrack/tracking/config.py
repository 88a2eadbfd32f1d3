"""The tracker's settings (:class:`TrackerConfig`), in the one style of :mod:`egotrack.settings`.

Score thresholds follow the sequential probability ratio test (Blackman & Popoli 1999, §6.2):
with α the probability of confirming a false track and β that of deleting a true one, a track is
confirmed when its log-likelihood ratio reaches ``ln((1 - β) / α)`` and a tentative track is
deleted when it falls to ``ln(β / (1 - α))``; with ``deletion = "score"`` a confirmed track is
deleted when its score has dropped by ``ln((1 - α) / β)`` below its peak. By default a confirmed
track is deleted after ``delete_misses`` misses within ``delete_window`` scans instead: a score
also falls on detections that fit the model poorly, and on real traffic that deletes true tracks
(docs/tracking.md measures both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ConfigError
from ..settings import Settings, boolean, choice, integer, positive, setting

ASSOCIATIONS = ("gnn", "jpda")
CONFIRMATIONS = ("score", "m_of_n")
DELETIONS = ("misses", "score")
INITIATIONS = ("two_point", "paper")


#: A probability strictly between 0 and 1.
_probability = positive(below=1.0)


@dataclass(frozen=True)
class TrackerConfig(Settings):
    """Gating, association, track management and birth of :class:`egotrack.tracking.Tracker`."""

    title = "the multi-target tracker (docs/tracking.md)"
    association: str = setting("gnn", '"gnn": optimal 2-D assignment; "jpda": joint probabilistic data association',
                               choice(ASSOCIATIONS))
    gate_probability: float = setting(0.999, "chi-square gate: P(true detection inside the gate)", _probability)
    detection_probability: float = setting(0.9, "Pd the tracker assumes", _probability)
    clutter_density: float = setting(1e-3, "false detections per unit measurement volume (1/m^2 for positions)",
                                     positive())
    new_target_density: float = setting(1e-3, "new targets per unit measurement volume (the score's start)",
                                        positive())
    confirmation: str = setting("score", '"score": log-likelihood-ratio thresholds; "m_of_n": hit counts',
                                choice(CONFIRMATIONS))
    deletion: str = setting("misses", '"misses": a confirmed track dies after delete_misses of delete_window scans '
                                      'without a detection; "score": when its score drops ln((1-alpha)/beta) below '
                                      'its peak', choice(DELETIONS))
    false_confirmation_probability: float = setting(1e-5, "alpha: P(a false track is confirmed), score logic",
                                                    _probability)
    true_deletion_probability: float = setting(1e-3, "beta: P(a true track is deleted), score logic", _probability)
    confirm_hits: int = setting(3, "m_of_n: confirm after this many hits ...", integer(1, 64))
    confirm_window: int = setting(4, "... within this many scans", integer(1, 64))
    delete_misses: int = setting(3, "misses: delete a confirmed track after this many misses ...", integer(1, 64))
    delete_window: int = setting(3, "... within this many scans", integer(1, 64))
    max_position_std_m: float = setting(10.0, "delete a track whose position standard deviation (largest axis) "
                                              "exceeds this", positive())
    delete_outside_coverage: bool = setting(True, "delete a track whose predicted position leaves the sensor's "
                                                  "field of view", boolean())
    initiation: str = setting("two_point", '"two_point": velocity from two scans; "paper": one detection, the rest '
                                           "zero", choice(INITIATIONS))
    max_birth_speed_mps: float = setting(60.0, "two_point: largest speed relative to the ego between the two "
                                               "detections", positive())
    jpda_max_events: int = setting(5000, "JPDA: clusters with more joint events use cheap JPDA (Fitzgerald 1990)",
                                   integer(1, 10**7))
    max_tracks: int = setting(1000, "births beyond this many tracks are dropped (and counted)", integer(1, 10**6))
    max_births_per_scan: int = setting(100, "births beyond this many per scan are dropped (and counted)",
                                       integer(1, 10**6))

    def validate(self) -> None:
        if self.confirm_hits > self.confirm_window:
            raise ConfigError(f"confirm_hits: {self.confirm_hits} hits cannot fit in a window of "
                              f"{self.confirm_window} scans")
        if self.delete_misses > self.delete_window:
            raise ConfigError(f"delete_misses: {self.delete_misses} misses cannot fit in a window of "
                              f"{self.delete_window} scans")

    @property
    def confirm_score(self) -> float:
        """ln((1 - β) / α): a track whose score reaches this is confirmed."""
        return math.log((1 - self.true_deletion_probability) / self.false_confirmation_probability)

    @property
    def delete_score(self) -> float:
        """ln(β / (1 - α)): a tentative track whose score falls to this is deleted."""
        return math.log(self.true_deletion_probability / (1 - self.false_confirmation_probability))

    @property
    def score_drop(self) -> float:
        """ln((1 - α) / β): a confirmed track whose score falls this far below its peak is deleted."""
        return -self.delete_score


__all__ = ["ASSOCIATIONS", "CONFIRMATIONS", "DELETIONS", "INITIATIONS", "TrackerConfig"]
