"""Multi-target tracking: scans of unlabelled detections from a moving ego → tracks (docs/tracking.md).

:class:`Tracker` runs any filter with the interface of :class:`egotrack.filters.ExtendedKalmanFilter`
(:mod:`.protocol`) on all its tracks at once: χ² gating (:mod:`.gating`), GNN or JPDA
(:mod:`.association`), tentative → confirmed → deleted management by
log-likelihood-ratio score or M-of-N counts (:mod:`.config`), births (:mod:`.birth`), and the
tidy table of its output (:mod:`.output`).
"""

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # what type checkers and editors see; at run time __getattr__ imports on first use
    from .association import gnn, jpda, pair_log_ratio
    from .birth import Initiator, detection_positions, pair_detections
    from .config import TrackerConfig
    from .gating import Gating, gate, gate_threshold
    from .output import global_positions, tracks_table
    from .protocol import TrackFilter, TrackState
    from .tracker import CONFIRMED, TENTATIVE, ScanResult, Tracker

#: Each public name and the module that defines it: imported on first use (PEP 562), so that what
#: needs only the configuration (:mod:`.config`, read by every study's configuration) does not
#: load the tracker and its compiled loops.
_EXPORTS = {
    "gnn": "association", "jpda": "association", "pair_log_ratio": "association",
    "Initiator": "birth", "detection_positions": "birth", "pair_detections": "birth",
    "TrackerConfig": "config",
    "Gating": "gating", "gate": "gating", "gate_threshold": "gating",
    "global_positions": "output", "tracks_table": "output",
    "TrackFilter": "protocol", "TrackState": "protocol",
    "CONFIRMED": "tracker", "TENTATIVE": "tracker", "ScanResult": "tracker", "Tracker": "tracker",
}

__all__ = [  # (the names of _EXPORTS, written out for the type checkers' sake)
    "CONFIRMED", "TENTATIVE", "Gating", "Initiator", "ScanResult", "TrackFilter", "TrackState", "Tracker",
    "TrackerConfig", "detection_positions", "gate", "gate_threshold", "global_positions", "gnn", "jpda",
    "pair_detections", "pair_log_ratio", "tracks_table",
]


#: The package's modules, which ``egotrack.tracking.<module>`` reaches as before.
_SUBMODULES = frozenset({"association", "birth", "compiled", "config", "gating", "output", "protocol", "tracker"})


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # found directly from now on
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
