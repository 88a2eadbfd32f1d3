"""Timing harness shared by the benchmark scripts in ``bench/``.

Each sample runs a case enough times to last a minimum time; the cases are interleaved within each
repeat, with the garbage collector off while timing. The scripts import this module by name: run as
``python bench/<script>.py``, Python puts ``bench/`` on ``sys.path``.
"""

from __future__ import annotations

import gc
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass
class Case:
    label: str
    fn: Callable[[], object]
    units: int  # units of work (targets, track-steps) handled by one call of fn
    number: int = 1  # calls per sample, set by run_cases
    samples: list[float] | None = None  # seconds per call, one per repeat

    def best(self) -> float:
        return min(self.samples)

    def median(self) -> float:
        return statistics.median(self.samples)


def _calls_per_sample(fn: Callable[[], object], min_time: float) -> int:
    """How many calls of *fn* last *min_time*: after one untimed call (first-call compilation or
    loading, cold caches: calibrating on it gave model C at N = 1 in bench/filter_step.py one
    call per sample, 41 µs per step against 15 µs timed warm), calls are timed in runs that
    double until one lasts a quarter of *min_time*."""
    fn()
    number = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        elapsed = time.perf_counter() - t0
        if elapsed >= min_time / 4 or number >= 1 << 20:
            return max(1, int(np.ceil(number * min_time / max(elapsed, 1e-9))))
        number *= 2


def run_cases(cases: dict[object, Case], repeats: int, min_time: float, *, collect: bool = False) -> None:
    """Warm up and calibrate every case, then time them interleaved, ``repeats`` times each.

    ``min_time``: seconds per sample; ``collect``: run ``gc.collect()`` between repeats (untimed)."""
    for case in cases.values():
        case.number = _calls_per_sample(case.fn, min_time)
        case.samples = []
    enabled = gc.isenabled()
    gc.disable()
    try:
        for _ in range(repeats):
            for case in cases.values():
                fn, number = case.fn, case.number
                t0 = time.perf_counter()
                for _ in range(number):
                    fn()
                case.samples.append((time.perf_counter() - t0) / number)
            if collect:
                gc.collect()
    finally:
        if enabled:
            gc.enable()


def fmt_rate(per_s: float) -> str:
    """A rate, fixed width: ``   2.42 k/s``."""
    for div, unit in ((1e6, "M"), (1e3, "k")):
        if per_s >= div:
            return f"{per_s / div:7.2f} {unit}/s"
    return f"{per_s:7.2f}  /s"


def fmt_time(s: float) -> str:
    """A duration, fixed width: ``  413.0 µs``."""
    for mult, unit in ((1e6, "µs"), (1e3, "ms")):
        if s * mult < 1000:
            return f"{s * mult:7.1f} {unit}"
    return f"{s:7.2f} s "
