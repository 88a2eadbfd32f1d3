"""egotrack: automotive target tracking in ego-relative coordinates.

Derives relative target dynamics from any global target model, ego model and coordinate map
(Altendorfer, "Observable dynamics and coordinate systems for automotive target tracking"),
compiles their discrete transitions and Jacobians to batched NumPy, and runs them in EKFs.
"""

from .compiled.relative import RelativeModel, relative_model
from .errors import EgotrackError, InputError, ModelError, UnknownNameError
from .symbolic.coordinates import COORDINATE_MAPS, CoordinateMap, FunctionMap, get_coordinate_map
from .symbolic.derive import PAPER_MODELS, VARIANTS, RelativeDynamics, Variant, derive
from .symbolic.models import MODELS, GlobalModel, Kinematics, Layout, get_model

__version__ = "0.1.0"
__all__ = [
    "COORDINATE_MAPS", "MODELS", "PAPER_MODELS", "VARIANTS", "CoordinateMap", "EgotrackError", "FunctionMap",
    "GlobalModel", "InputError", "Kinematics", "Layout", "ModelError", "RelativeDynamics", "RelativeModel",
    "UnknownNameError", "Variant", "__version__", "derive", "get_coordinate_map", "get_model", "relative_model",
]
