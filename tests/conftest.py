import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
# Tests build into their own cache unless one is given (CI sets a fresh one).
os.environ.setdefault("EGOTRACK_CACHE_DIR", os.path.join(tempfile.gettempdir(), "egotrack-test-cache"))

# Hypothesis draws the same examples on every run (per test, from its name), so that a run on a
# fresh clone (CI) tries what the last local run tried: a tolerance that one new random example
# breaks would otherwise fail a landing at random. EGOTRACK_HYPOTHESIS=explore draws new ones
# (and keeps the failures in .hypothesis/ to replay); run it when changing a compiled form.
from hypothesis import settings

settings.register_profile("deterministic", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("EGOTRACK_HYPOTHESIS", "deterministic"))
