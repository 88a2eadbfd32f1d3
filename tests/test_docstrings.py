"""Every docstring example of the package runs as written, pasted into a fresh session: each
module's examples run with empty globals (not the module's, where ``np`` and the module's own
names are defined), so that a missing import fails here. A walkthrough review had found an
example that raised NameError in a fresh session and one that printed ``np.float64(...)``."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import egotrack

MODULES = sorted(m.name for m in pkgutil.walk_packages(egotrack.__path__, "egotrack."))


def test_the_package_has_examples_to_run():
    found = sum(len([t for t in doctest.DocTestFinder().find(importlib.import_module(name), name) if t.examples])
                for name in MODULES)
    assert found >= 15  # (19 on 2026-12-21): a finder that finds nothing would pass every test below


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run_in_a_fresh_session(name):
    module = importlib.import_module(name)
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    report: list[str] = []
    for test in doctest.DocTestFinder().find(module, name, globs={}):
        runner.run(test, out=report.append)
    assert runner.failures == 0, "".join(report)
