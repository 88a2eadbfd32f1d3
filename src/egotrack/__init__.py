"""egotrack: automotive target tracking in ego-relative coordinates.

Derives relative target dynamics from any global target model, ego model and coordinate map
(Altendorfer, "Observable dynamics and coordinate systems for automotive target tracking"),
compiles their discrete transitions, Jacobians and EKF steps to batched code (numba or NumPy),
and runs them in filters and a multi-target tracker.

The entry points: :func:`relative_model`, :mod:`egotrack.sensors`, :mod:`egotrack.filters`,
:mod:`egotrack.recordings`, :mod:`egotrack.analysis`, :mod:`egotrack.tracking`.
"""

from . import filters, sensors
from .compiled.relative import RelativeModel, relative_model
from .errors import ConfigError, EgotrackError, InputError, ModelError, UnknownNameError
from .symbolic.coordinates import COORDINATE_MAPS, CoordinateMap, FunctionMap, get_coordinate_map
from .symbolic.derive import PAPER_MODELS, VARIANTS, RelativeDynamics, Variant, derive
from .symbolic.models import MODELS, GlobalModel, Kinematics, Layout, get_model

__version__ = "0.1.0"
__all__ = [
    "COORDINATE_MAPS", "MODELS", "PAPER_MODELS", "VARIANTS", "ConfigError", "CoordinateMap", "EgotrackError",
    "FunctionMap", "GlobalModel", "InputError", "Kinematics", "Layout", "ModelError", "RelativeDynamics",
    "RelativeModel", "UnknownNameError", "Variant", "__version__", "derive", "filters", "get_coordinate_map",
    "get_model", "relative_model", "sensors",
]
