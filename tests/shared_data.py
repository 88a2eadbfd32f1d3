"""Where the real recordings are: ``$EGOTRACK_DATA_DIR`` or ``../shared/data`` beside the checkout
(never copied into the repository). Tests that need them skip with a message when absent."""

import importlib.util
import os
from pathlib import Path

DATA = Path(os.environ.get("EGOTRACK_DATA_DIR") or Path(__file__).resolve().parents[2] / "shared" / "data")
AV2_LOGS = DATA / "argoverse2-api-testdata" / "sensor_logs"
NGSIM_DIR = DATA / "commonroad-ngsim"
COMMA = DATA / "comma2k19" / "Example_1" / "b0c9d2329ad1606b_2018-08-02--08-34-47" / "40"
HAS_PYARROW = importlib.util.find_spec("pyarrow") is not None
