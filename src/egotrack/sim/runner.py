"""Run independent tasks through any ``concurrent.futures.Executor``, in order, with progress.

The study hands its chunks of trajectories to :func:`map_tasks`; a user can pass their own
executor (a ``dask.distributed`` client's, for example). With no executor and ``workers > 1``
a process pool is created and shut down here; with ``workers == 1`` tasks run inline.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from typing import Any

Progress = Callable[[int, int], None]


def map_tasks(fn: Callable[..., Any], tasks: Sequence[tuple], *, executor: Executor | None = None, workers: int = 1,
              progress: Progress | None = None) -> list[Any]:
    """``[fn(*t) for t in tasks]``, possibly in parallel; results keep the order of *tasks*."""
    total = len(tasks)
    if executor is None and workers <= 1:
        out = []
        for i, t in enumerate(tasks):
            out.append(fn(*t))
            if progress:
                progress(i + 1, total)
        return out
    own = executor is None
    pool = ProcessPoolExecutor(max_workers=workers) if own else executor
    try:
        futures = {pool.submit(fn, *t): i for i, t in enumerate(tasks)}
        results: list[Any] = [None] * total
        for done, fut in enumerate(as_completed(futures), start=1):
            results[futures[fut]] = fut.result()
            if progress:
                progress(done, total)
        return results
    finally:
        if own:
            pool.shutdown(cancel_futures=True)
