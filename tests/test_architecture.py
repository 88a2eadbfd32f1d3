"""The layers of docs/architecture.md, checked: imports run one way, and importing or using the
library changes nothing in the caller's process (its plotting backend)."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "egotrack"

#: Rank of every top-level part of the package: a module may import only parts of its own rank
#: or lower. The library is everything below "experiments".
RANKS = {
    "errors": 0, "defaults": 0,
    "validation": 1, "_covariance_screen": 1, "_batched_solve": 1, "_jit": 1, "_files": 1, "_records": 1, "_wrap": 1,
    "geometry": 1, "settings": 1,
    "codegen.cache": 2,
    "symbolic": 3,
    "codegen": 4,
    "compiled": 5, "sensors": 5,
    "filters": 6, "analysis": 6, "simulation": 6, "recordings": 6,
    "tracking": 7, "interop": 7,
    "__init__": 8,
    "experiments": 9,
    "cli": 10, "__main__": 10,
}
LIBRARY_MAX_RANK = RANKS["__init__"]


def _part(module: str) -> str:
    """The RANKS key of a dotted module name below egotrack (longest match)."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        key = ".".join(parts[:n])
        if key in RANKS:
            return key
    raise AssertionError(f"module egotrack.{module} is in no layer of RANKS: add it (and to docs/architecture.md)")


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts) or "__init__"


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module below egotrack) of every egotrack import in *path*, relative ones resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    rel = path.relative_to(PACKAGE).with_suffix("")
    package = list(rel.parts[:-1])  # the package the file is in
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name.removeprefix("egotrack."))
                    for a in node.names if a.name.startswith("egotrack.")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                target = ".".join([*base, *([node.module] if node.module else [])])
                names = [target] if node.module else [".".join([*base, a.name]) for a in node.names]
                out += [(node.lineno, n) for n in names if n]
            elif node.module and (node.module == "egotrack" or node.module.startswith("egotrack.")):
                mod = node.module.removeprefix("egotrack").lstrip(".")
                out += [(node.lineno, ".".join(filter(None, [mod, a.name]))) for a in node.names]
    return out


def _edges():
    for path in sorted(PACKAGE.rglob("*.py")):
        name = _module_name(path)
        for line, target in _imports(path):
            yield path, line, name, target


def test_every_module_has_a_layer():
    for path in PACKAGE.rglob("*.py"):
        _part(_module_name(path))


def test_imports_run_one_way():
    bad = []
    for path, line, name, target in _edges():
        try:
            src, dst = _part(name), _part(target)
        except AssertionError:  # "from .x import y" where y is a name, not a module: rank of x
            src, dst = _part(name), _part(target.rpartition(".")[0])
        if RANKS[dst] > RANKS[src]:
            bad.append(f"{path.relative_to(PACKAGE)}:{line}: {name} ({src}, rank {RANKS[src]}) imports "
                       f"{target} ({dst}, rank {RANKS[dst]})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_the_library_never_imports_the_experiments_or_the_cli():
    bad = [f"{p.relative_to(PACKAGE)}:{ln} imports {t}" for p, ln, name, t in _edges()
           if RANKS[_part(name)] <= LIBRARY_MAX_RANK and t.split(".")[0] in ("experiments", "cli")]
    assert not bad, bad


def test_the_checker_sees_a_violation(tmp_path):
    """The rule can fail: an upward import written into a library module is found."""
    fake = PACKAGE / "filters" / "_architecture_probe.py"
    fake.write_text("from ..experiments import study\n", encoding="utf-8")
    try:
        with pytest.raises(AssertionError, match="_architecture_probe"):
            test_imports_run_one_way()
    finally:
        fake.unlink()


_BACKEND_PROBE = """
import matplotlib
matplotlib.use("{backend}")
import numpy as np
import egotrack as et
from egotrack.experiments.config import load_config
from egotrack.experiments.study import run_study
from egotrack.experiments.study_report import write_outputs
before = matplotlib.get_backend()
cfg = load_config(trajectories=2).replace(duration_s=1.0)
result = run_study(cfg)
write_outputs(result, {out!r})
import sys
print(before, matplotlib.get_backend(), "matplotlib.pyplot" in sys.modules)
"""


def test_importing_and_running_a_study_leaves_the_plotting_backend_alone(tmp_path):
    """The figures are drawn on Figure objects: the caller's backend (here one a notebook might
    choose, 'svg') is the same after importing egotrack and running a study with figures, and
    pyplot (which would register a global figure manager) is never imported."""
    code = _BACKEND_PROBE.format(backend="svg", out=str(tmp_path / "out"))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    before, after, pyplot = res.stdout.split()
    assert before == after == "svg"
    assert pyplot == "False"
    assert (tmp_path / "out" / "error_over_time.png").is_file()


def test_a_study_configuration_does_not_load_the_tracker():
    """egotrack.tracking's names are imported on first use: reading the configuration (which
    holds the tracker's) loads tracking.config only, not the tracker and its compiled loops (about
    0.08 s of every command's start, measured); the names are all there on use."""
    code = ("import sys, egotrack.experiments.config, egotrack.tracking as T\n"
            "assert 'egotrack.tracking.config' in sys.modules\n"
            "assert not {'egotrack.tracking.tracker', 'egotrack.tracking.compiled'} & set(sys.modules)\n"
            "assert 'egotrack.tracking.protocol' not in sys.modules\n"
            "assert T.protocol is sys.modules['egotrack.tracking.protocol']\n"  # a module, reached as before
            "assert all(getattr(T, n) is not None for n in T.__all__) and set(T.__all__) <= set(dir(T))\n"
            "assert 'egotrack.tracking.tracker' in sys.modules and set(T.__all__) == set(T._EXPORTS)\n")
    subprocess.run([sys.executable, "-c", code], check=True)
