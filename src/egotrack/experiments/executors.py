"""Where an experiment's independent tasks run: inline, a local process pool, or a Dask cluster.

:func:`map_tasks` runs ``fn(*task)`` for every task through any ``concurrent.futures.Executor``,
in order, with progress; with no executor and ``workers > 1`` it creates and shuts down a
process pool, with ``workers == 1`` it runs inline. An experiment that maps several rounds of
tasks (a warm-up, then the work) holds one pool for all of them with :func:`task_pool`: its
workers start once and keep what they loaded (compiled kernels) from round to round.

:func:`make_executor` is a context manager that yields what :func:`map_tasks` takes as
``executor``:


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

import contextlib
import gc
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor, as_completed
from typing import Any

from ..errors import EgotrackError

Progress = Callable[[int, int], None]


def map_tasks(fn: Callable[..., Any], tasks: Sequence[tuple], *, executor: Executor | None = None, workers: int = 1,
              progress: Progress | None = None) -> list[Any]:
    """``[fn(*t) for t in tasks]``, possibly in parallel; results keep the order of *tasks*."""
    total = len(tasks)
    with task_pool(executor, workers) as pool:
        if pool is None:
            out = []
            for i, t in enumerate(tasks):
                out.append(fn(*t))
                if progress:
                    progress(i + 1, total)
            return out
        futures = {pool.submit(fn, *t): i for i, t in enumerate(tasks)}
        results: list[Any] = [None] * total
        for done, fut in enumerate(as_completed(futures), start=1):
            results[futures[fut]] = fut.result()
            if progress:
                progress(done, total)
        return results


@contextlib.contextmanager
def task_pool(executor: Executor | None = None, workers: int = 1) -> Iterator[Executor | None]:
    """The executor for several rounds of :func:`map_tasks`: *executor* itself if given, else a
    process pool of *workers* (shut down on exit), or None (inline) for one worker.

    Parameters
    ----------
    executor : Executor, optional
        A caller's executor (a Dask client's, ...): yielded as it is and left open.
    workers : int
        The size of the pool made when *executor* is None.

    Yields
    ------
    Executor or None
    """
    if executor is not None or workers <= 1:
        yield executor
        return
    pool = process_pool(workers)
    try:
        yield pool
    except BaseException:  # Ctrl-C, SIGTERM (egotrack.cli), a broken pool, any failure: the running
        _stop_workers(pool)  # tasks are not waited for, and a pool whose worker died is not joined
        pool.shutdown(wait=False, cancel_futures=True)  # (CPython's cleanup of it can block for good)
        raise
    pool.shutdown(cancel_futures=True)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """End the pool's worker processes now (SIGTERM: a worker ends on it), so that its shutdown
    does not wait for the tasks they are running (a SIGTERM to egotrack alone had waited 6-13 s
    for them, review; a container's stop gives 10 s)."""
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(OSError, ValueError, AttributeError):
            process.terminate()


#: How often a pool worker looks at its parent's process id, besides waiting on its sentinel (seconds).
PARENT_POLL_S = 0.5


def _quiet_exit(signum: int, _frame) -> None:
    os._exit(128 + signum)


def _watch_parent(sentinel, parent: int | None) -> None:
    """End this worker once egotrack has ended: its sentinel (multiprocessing's handle on the
    parent, which becomes ready when egotrack ends, under every start method and on Windows) or,
    where *parent* is egotrack's pid (fork, spawn), a change of ``getppid`` (re-parented)."""
    while not multiprocessing.connection.wait([sentinel], timeout=PARENT_POLL_S):
        if parent is not None and os.getppid() != parent:
            break
    os._exit(1)


def _start_worker(parent: int, start_method: str) -> None:
    """A pool worker's start (:func:`process_pool`).

    * ``gc.freeze()``.
    * A Ctrl-C, which a terminal sends to every process of its group, ends the worker without a
      word: the main process reports it, where a worker's KeyboardInterrupt printed its traceback.
      A worker that starts with Ctrl-C ignored (a run started as a background job) keeps it
      ignored, as its parent does.
    * The worker ends with egotrack: a killed ``egotrack`` left its idle workers running,
      re-parented (review). A thread waits on multiprocessing's sentinel of the parent process.
      Two earlier forms failed, both found by review:
      - Linux's parent-death signal fires when the *thread* that forked the worker ends, which
        broke a pool first used from a thread.
      - Watching ``getppid`` alone fails under ``forkserver`` (Python 3.14's default on Linux).
        There the worker's parent is the fork server, which waits for its workers, and they
        waited for it.
    * Under ``fork`` and ``spawn`` the parent is egotrack itself. A worker whose parent has
      already ended at its start ends at once.
    """
    gc.freeze()
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _quiet_exit)
    # a worker forked from the command inherits its SIGTERM handler (egotrack.cli), which would
    # raise an interrupt inside a task and report the run terminated: a worker ends on SIGTERM
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_IGN:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    direct = start_method != "forkserver"  # (under forkserver the parent is the fork server)
    if direct and os.getppid() != parent:  # egotrack ended before this worker started
        os._exit(1)
    process = multiprocessing.parent_process()
    if process is not None and process.sentinel is not None:
        threading.Thread(target=_watch_parent, args=(process.sentinel, parent if direct else None),
                         name="egotrack-parent-watch", daemon=True).start()


def process_pool(workers: int) -> ProcessPoolExecutor:
    """A local pool of *workers* processes whose workers never collect what they inherited, end on
    a Ctrl-C without a traceback and end with this process (:func:`_start_worker`).

    Each worker starts with ``gc.freeze()`` (the ``gc`` module's advice for forked children): the
    objects copied from this process (SymPy's and numba's, hundreds of thousands) move to the
    collector's permanent generation, so its full collections in the worker neither walk them nor
    write to them, which would copy their memory pages one by one. This process's own collector is
    left as it is. A warm ``egotrack reproduce`` spends about 0.9 s less CPU (docs/study.md).

    Parameters
    ----------
    workers : int
        The number of worker processes.

    Returns
    -------
    concurrent.futures.ProcessPoolExecutor

    Raises
    ------
    ExecutorError
        For more workers than :func:`max_local_workers`.
    """
    check_local_workers("workers", workers)
    context = multiprocessing.get_context()  # the start method in force (fork, spawn or forkserver)
    return ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_start_worker,
                               initargs=(os.getpid(), context.get_start_method()))


EXECUTORS = ("process", "dask")


class ExecutorError(EgotrackError, ValueError):
    """An executor cannot be created: unknown kind, bad worker count, Dask missing or unreachable."""


def check_executor(kind: str | None = None, workers: int | None = None,
                   scheduler: str | None = None) -> tuple[str, int, str | None]:
    """Validated ``(kind, workers, scheduler)``; kind None means ``"dask"`` with a scheduler, else
    ``"process"``; workers None means up to 2. Raises :class:`ExecutorError` for a bad combination.
    Call it before any work to fail early; :func:`make_executor` calls it too."""
    if kind is None:
        kind = "dask" if scheduler else "process"
    if kind not in EXECUTORS:
        raise ExecutorError(f"--executor: expected one of {', '.join(EXECUTORS)}, got {kind!r}")
    if scheduler is not None and kind != "dask":
        raise ExecutorError(f"--scheduler {scheduler}: only with --executor dask, got --executor {kind}")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise ExecutorError(f"--scheduler: expected an address such as tcp://host:8786, got {scheduler!r}")
    if workers is None:
        workers = default_workers()
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ExecutorError(f"--workers: expected an integer >= 1, got {workers!r}")
    if scheduler is None:  # local processes (a cluster's scheduler decides its own)
        check_local_workers("--workers", workers)
    return kind, workers, scheduler


def default_workers() -> int:
    """The worker count a command takes where none is given: up to 2."""
    return min(2, os.cpu_count() or 1)


def max_local_workers() -> int:
    """The most worker processes egotrack starts on this machine: 4 per CPU (at least 8). Each
    worker loads its own compiled kernels, so far more workers than CPUs only use up memory; a
    mistyped count should not start thousands of processes."""
    return max(8, 4 * cpus())


def cpus() -> int:
    """The CPUs this process may run on (its affinity, which a container's CPU limit sets where
    the platform has one; else the machine's count)."""
    with contextlib.suppress(AttributeError, OSError):
        return len(os.sched_getaffinity(0)) or 1
    return os.cpu_count() or 1


def check_local_workers(name: str, workers: int) -> None:
    """Raise :class:`ExecutorError` naming *name* where *workers* exceeds :func:`max_local_workers`."""
    limit = max_local_workers()
    if workers > limit:
        raise ExecutorError(f"{name}: at most {limit} worker processes on this machine (4 per CPU, at least 8; "
                            f"{cpus()} CPUs), got {workers}")


@contextlib.contextmanager
def make_executor(kind: str | None = "process", workers: int | None = None,
                  scheduler: str | None = None) -> Iterator[Executor | None]:
    """Yield the executor for *kind* (see the module docstring); ``None`` means "let
    :func:`map_tasks` use a process pool of *workers*". Dask clusters and clients made here are
    closed on exit."""
    kind, workers, scheduler = check_executor(kind, workers, scheduler)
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
