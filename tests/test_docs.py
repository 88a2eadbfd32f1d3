"""The documentation's examples run as written."""

import runpy
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).parent.parent / "docs" / "examples").glob("*.py"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.name for p in EXAMPLES])
def test_example_runs(path, capsys):
    runpy.run_path(str(path), run_name="__main__")
    assert capsys.readouterr().out.strip()


#: The public API the reference documents (issue 11): each needs Parameters, Returns and Raises
#: sections, and the ones marked True an Examples section that runs.
PUBLIC_API = {
    "egotrack.compiled.relative.relative_model": True,
    "egotrack.compiled.relative.RelativeModel.transition": True,
    "egotrack.compiled.relative.RelativeModel.linearize": False,
    "egotrack.compiled.relative.RelativeModel.noise_covariances": False,
    "egotrack.compiled.relative.RelativeModel.to_relative": False,
    "egotrack.compiled.relative.RelativeModel.to_global": False,
    "egotrack.filters.ekf.relative_ekf": False,
    "egotrack.filters.ekf.global_ekf": False,
    "egotrack.filters.ekf.ExtendedKalmanFilter.predict": False,
    "egotrack.filters.ekf.ExtendedKalmanFilter.update": False,
    "egotrack.filters.ekf.ExtendedKalmanFilter.step": False,
    "egotrack.filters.ekf.ExtendedKalmanFilter.predict_measurement": False,
    "egotrack.filters.run.run_filter": False,
    "egotrack.filters.init.initialize_paper": True,
    "egotrack.filters.init.initialize_two_point": False,
    "egotrack.sensors.relative_position": True,
    "egotrack.sensors.radar": True,
    "egotrack.sensors.proprioceptive": False,
    "egotrack.recordings.load": True,
    "egotrack.analysis.observability.analyze": True,
}


def _resolve(dotted: str):
    import importlib

    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


@pytest.mark.parametrize("name", sorted(PUBLIC_API))
def test_public_api_docstrings_have_the_reference_sections_and_their_examples_run(name):
    import doctest
    import inspect

    obj = _resolve(name)
    doc = inspect.getdoc(obj) or ""
    for section in ("Parameters", "Returns", "Raises"):
        if section == "Parameters" and not inspect.signature(obj).parameters.keys() - {"self"}:
            continue
        assert f"{section}\n---" in doc, f"{name}: no {section} section"
    if PUBLIC_API[name]:
        assert "Examples\n---" in doc, f"{name}: no Examples section"
        finder = doctest.DocTestFinder(recurse=False)
        runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
        tests = finder.find(obj, name, globs={"np": __import__("numpy")})
        assert tests and tests[0].examples, f"{name}: no runnable example"
        for t in tests:
            runner.run(t)
        assert runner.failures == 0, f"{name}: {runner.failures} example(s) failed"
