"""``egotrack evaluate``: the relative models A, B, C on real traffic (docs/real-data.md).

Two kinds of run, chosen by the recording's format:

* **ground truth** (``av2``, ``commonroad``): the ego's real motion (its pose track's speed, yaw
  rate and accelerations) plus synthetic proprioceptive noise feeds the ego EKF; the labelled
  target positions in the ego frame plus synthetic Cartesian noise are the exteroceptive
  measurements; errors are taken against the labels (the study's Δ, av_max, av_mean, RMSE) with
  position NEES and NIS. The joint global-frame baseline runs on the same measurements.
  CommonRoad (NGSIM) has no ego: the longest few vehicles take the ego's part in turn.
* **real sensors** (``comma2k19``): the car's CAN speed, gyro yaw rate and the CAN-derived
  longitudinal acceleration feed the ego EKF; its radar objects (forward / left distance, the
  Cartesian position) are the measurements. No ground truth: NIS consistency, innovation
  statistics and the noise level the data supports.

Filters run on a fixed grid: the recording's own label stamps (10 Hz; AV2's are irregular, so
every step uses its own Δt) or, for comma2k19, a uniform 10 Hz grid onto which every radar
track is linearly interpolated. Every target track runs on its own time span: the batch is
aligned so that step 0 of each track is its first in-range sample; gaps and samples out of
range are masked (predict only).

>>> from egotrack.recordings import load
>>> result = evaluate_recording(load("../shared/data/commonroad-ngsim/USA_US101-4_1_T-1.xml"))  # doctest: +SKIP
>>> result.summary()["models"]["C"]["av_mean_error_m"]                                           # doctest: +SKIP

Modules: :mod:`.alignment` (targets on the filter's grid), :mod:`.run` (the filters),
:mod:`.result` (metrics and the table), :mod:`.report` (figures and files); the configuration is
:class:`egotrack.experiments.config.EvaluationConfig`.
"""

from .report import write_evaluation
from .result import EvaluationResult
from .run import EvaluationError, evaluate_recording

__all__ = ["EvaluationError", "EvaluationResult", "evaluate_recording", "write_evaluation"]
