"""Every docstring example of the package runs as written, pasted into a fresh session: each
module's examples run with empty globals (not the module's, where ``np`` and the module's own
names are defined), so that a missing import fails here. A walkthrough review had found an
example that raised NameError in a fresh session and one that printed ``np.float64(...)``."""

from __future__ import annotations

import doctest
import importlib
import pkgutil
import re

import pytest

import egotrack

MODULES = ["egotrack", *sorted(m.name for m in pkgutil.walk_packages(egotrack.__path__, "egotrack."))]

#: The extras' libraries (pyproject.toml): a module that imports one is skipped where it is missing.
OPTIONAL = {"stonesoup", "filterpy", "dask", "distributed", "pyarrow", "trackeval"}


def _module(name: str):
    """The module, or None where it needs an optional library that is not installed."""
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        missing = exc.name or (re.findall(r"'([^']+)'", str(exc)) or [""])[0]
        if missing.split(".")[0] in OPTIONAL:
            return None
        raise


def test_the_package_has_examples_to_run():
    found = sum(len([t for t in doctest.DocTestFinder().find(module, name) if t.examples])
                for name in MODULES if (module := _module(name)) is not None)
    assert found >= 15  # (19 on 2026-12-21): a finder that finds nothing would pass every test below


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run_in_a_fresh_session(name):
    module = _module(name)
    if module is None:
        pytest.skip(f"{name} needs an optional library that is not installed")
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    report: list[str] = []
    for test in doctest.DocTestFinder().find(module, name, globs={}):
        runner.run(test, out=report.append)
    assert runner.failures == 0, "".join(report)
