"""Multi-target tracking: scans of unlabelled detections from a moving ego → tracks (docs/tracking.md).

:class:`Tracker` runs any filter with the interface of :class:`egotrack.filters.ExtendedKalmanFilter`
(:mod:`.protocol`) on all its tracks at once: χ² gating (:mod:`.gating`), GNN or JPDA
(:mod:`.association`), tentative → confirmed → deleted management by
log-likelihood-ratio score or M-of-N counts (:mod:`.config`), births (:mod:`.birth`), and the
tidy table of its output (:mod:`.output`).
"""

import importlib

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

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # found directly from now on
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
