"""Multi-target tracking: scans of unlabelled detections from a moving ego → tracks (docs/tracking.md).

:class:`Tracker` runs any filter with the interface of :class:`egotrack.filters.ExtendedKalmanFilter`
(:mod:`.protocol`) on all its tracks at once: χ² gating (:mod:`.gating`), GNN or JPDA
(:mod:`.association`), tentative → confirmed → deleted management by
log-likelihood-ratio score or M-of-N counts (:mod:`.config`), births (:mod:`.birth`), and the
tidy table of its output (:mod:`.output`).
"""

from .association import gnn, jpda, pair_log_ratio
from .birth import Initiator, detection_positions, pair_detections
from .config import TrackerConfig
from .gating import Gating, gate, gate_threshold
from .output import global_positions, tracks_table
from .protocol import TrackFilter, TrackState
from .tracker import CONFIRMED, TENTATIVE, ScanResult, Tracker

__all__ = [
    "CONFIRMED", "TENTATIVE", "Gating", "Initiator", "ScanResult", "TrackFilter", "TrackState", "Tracker",
    "TrackerConfig", "detection_positions", "gate", "gate_threshold", "global_positions", "gnn", "jpda",
    "pair_detections", "pair_log_ratio", "tracks_table",
]
