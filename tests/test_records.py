"""Value equality of the dataclasses that hold arrays (egotrack._records.ArrayRecord)."""

import dataclasses
import importlib
import pickle
import pkgutil

import numpy as np
import pytest

import egotrack
import egotrack as et
from egotrack._records import ArrayRecord, same
from egotrack.filters import Gaussian, GlobalProcess, global_ekf, relative_ekf
from egotrack.sensors import relative_position


def _dataclasses_with_arrays():
    out = []
    for info in pkgutil.walk_packages(egotrack.__path__, "egotrack."):
        module = importlib.import_module(info.name)
        for obj in vars(module).values():
            if isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__module__ == module.__name__ \
                    and any("ndarray" in str(f.type) for f in dataclasses.fields(obj)):
                out.append(obj)
    return out


def test_every_dataclass_with_arrays_compares_without_raising():
    classes = _dataclasses_with_arrays()
    assert len(classes) >= 20  # the walk found the package's records
    generated = [c.__qualname__ for c in classes if c.__eq__ not in (object.__eq__, ArrayRecord.__eq__)]
    assert generated == [], f"a dataclass's generated == raises on arrays: {generated}"  # (subclasses too: review)


def test_gaussians_equal_by_value_with_nan_equal():
    x = np.array([[1.0, np.nan]])
    a = Gaussian(x, np.eye(2)[None])
    assert a == Gaussian(x.copy(), np.eye(2)[None].copy())
    assert a != Gaussian(np.array([[1.0, 2.0]]), np.eye(2)[None])
    assert a != Gaussian(np.array([1.0, np.nan]), np.eye(2))  # other shapes
    assert (a == "a string") is False
    assert a == pickle.loads(pickle.dumps(a))


def test_records_are_not_hashable():
    with pytest.raises(TypeError, match="unhashable"):
        hash(Gaussian(np.zeros((1, 2)), np.eye(2)[None]))


def test_two_runs_of_one_step_give_equal_updates_and_processes():
    m = et.relative_model("A")
    ekf = relative_ekf(m, np.eye(m.n_noise))
    sensor = relative_position(m, 0.5)
    start = Gaussian(np.array([[10.0, 2.0, 1.0, 0.0, 0.0, 0.0]]), np.eye(6)[None])
    x_ego, P_ego = np.array([0.0, 0.0, 0.1, 0.05, 10.0, 0.0]), 0.01 * np.eye(6)
    z = np.array([[10.5, 2.0]])
    one = ekf.step(start, 0.1, z, sensor, x_ego, P_ego)
    two = ekf.step(start, 0.1, z, sensor, x_ego, P_ego)
    assert one == two
    assert one != ekf.step(start, 0.1, z + 1.0, sensor, x_ego, P_ego)
    assert ekf.process == relative_ekf(m, np.eye(m.n_noise)).process
    assert ekf.process != relative_ekf(m, 2.0 * np.eye(m.n_noise)).process
    process = global_ekf("wnj", np.eye(2)).process  # (a GlobalTransition compares by identity)
    assert process == GlobalProcess(process.transition, np.eye(2))
    assert process != GlobalProcess(process.transition, 3.0 * np.eye(2))


def test_same_compares_containers_item_by_item():
    assert same((np.ones(2), {"a": [1.0, float("nan")]}), (np.ones(2), {"a": [1.0, float("nan")]}))
    assert not same((np.ones(2),), [np.ones(2)])  # a tuple is not a list
    assert not same({"a": 1}, {"b": 1})
    assert not same(np.ones(2), np.ones(3))
    assert same(np.array(["a", "b"]), np.array(["a", "b"]))  # no NaN test on strings


def test_a_subclass_declared_with_the_generated_eq_is_flagged():
    """The walk's rule holds subclasses to it too: a Gaussian subclass declared with a plain
    @dataclass gets a generated == again (review)."""
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class Tagged(Gaussian):
        tag: str = ""

    assert Tagged.__eq__ not in (object.__eq__, ArrayRecord.__eq__)
    with pytest.raises(ValueError, match="ambiguous"):
        Tagged(np.zeros((1, 2)), np.eye(2)[None]) == Tagged(np.zeros((1, 2)), np.eye(2)[None])  # noqa: B015
