import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
# Tests build into their own cache unless one is given (CI sets a fresh one).
os.environ.setdefault("EGOTRACK_CACHE_DIR", os.path.join(tempfile.gettempdir(), "egotrack-test-cache"))
