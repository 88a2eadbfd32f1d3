"""Executors for the study, sweeps and evaluations: a local process pool or a Dask cluster.

:func:`make_executor` is a context manager that yields what :func:`egotrack.sim.runner.map_tasks`
takes as ``executor``:

- ``"process"``: ``None``; ``map_tasks`` then creates a process pool of ``workers`` (or runs
  inline for one worker).
- ``"dask"`` without a scheduler: a ``dask.distributed.LocalCluster`` on this machine with
  ``workers`` worker processes of one thread each, shut down on exit.
- ``"dask"`` with ``scheduler="tcp://host:8786"``: a client of that existing cluster (its workers
  decide the parallelism; ``workers`` is ignored); the cluster stays up on exit.

For Dask the executor is ``Client.get_executor(pure=True)``, a ``concurrent.futures.Executor``
whose ``submit`` returns ``concurrent.futures.Future`` objects, so ``map_tasks`` (submit +
``concurrent.futures.as_completed``) works unchanged. ``pure=True`` keys every task by a hash of
its function and arguments: a task that is re-run after a lost worker, or submitted twice, is
still one result. Dask is imported only here, and only when asked for.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
from collections.abc import Iterator
from concurrent.futures import Executor

from ..errors import EgotrackError

EXECUTORS = ("process", "dask")


class ExecutorError(EgotrackError, ValueError):
    """An executor cannot be created: unknown kind, bad worker count, Dask missing or unreachable."""


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--executor {process,dask}`` and ``--scheduler ADDRESS`` to a sub-command's parser."""
    parser.add_argument("--executor", choices=EXECUTORS, default=None,
                        help="where tasks run: 'process' (a local process pool of --workers, the default) or "
                             "'dask' (a local Dask cluster of --workers processes, or the cluster at --scheduler)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="address of a running Dask scheduler, e.g. tcp://host:8786 (implies --executor dask)")


def check_executor_arguments(args_or_kind, workers=None, scheduler=None) -> tuple[str, int, str | None]:
    """(kind, workers, scheduler) after validation; :class:`ExecutorError` for a bad combination.
    Call it before any work to fail early; :func:`make_executor` calls it too."""
    if isinstance(args_or_kind, argparse.Namespace):
        ns = args_or_kind
        kind = getattr(ns, "executor", None)
        workers = getattr(ns, "workers", None) if workers is None else workers
        scheduler = getattr(ns, "scheduler", None) if scheduler is None else scheduler
    else:
        kind = args_or_kind
    if kind is None:
        kind = "dask" if scheduler else "process"
    if kind not in EXECUTORS:
        raise ExecutorError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {kind!r}")
    if scheduler is not None and kind != "dask":
        raise ExecutorError(f"--scheduler {scheduler}: only with --executor dask, got --executor {kind}")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ExecutorError(f"--scheduler: expected an address such as tcp://host:8786, got {scheduler!r}")
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ExecutorError(f"--workers: expected an integer >= 1, got {workers!r}")
    return kind, workers, scheduler


@contextlib.contextmanager
def make_executor(args_or_kind: argparse.Namespace | str | None = "process", workers: int | None = None,
                  scheduler: str | None = None) -> Iterator[Executor | None]:
    """Yield the executor for *args_or_kind* (an argparse namespace with ``executor``,
    ``workers`` and ``scheduler``, or the kind itself); ``None`` means "let ``map_tasks`` use a
    process pool of *workers*". Dask clusters and clients made here are closed on exit."""
    kind, workers, scheduler = check_executor_arguments(args_or_kind, workers, scheduler)
    if kind == "process":
        yield None
        return
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ExecutorError("--executor dask needs dask.distributed: pip install 'egotrack[dask]' "
                            "(or 'dask[distributed]')") from None
    with contextlib.ExitStack() as stack:
        if scheduler is None:
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                silence_logs=logging.ERROR))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout="30s"))
            except (OSError, TimeoutError) as exc:
                raise ExecutorError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        executor = client.get_executor(pure=True)
        try:
            yield executor
        finally:
            executor.shutdown(wait=False)
