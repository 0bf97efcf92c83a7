"""One executor interface for the prep pipeline: inline, a local process pool, or a Dask cluster.

An executor runs a picklable function over picklable tasks and yields results as they finish.
Tasks are independent (each writes its own chunks), so order does not matter for correctness;
the first failure is raised in the driver after the other running tasks are cancelled.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Protocol


class Executor(Protocol):
    name: str
    workers: int

    def map_unordered(self, fn: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]: ...
    def close(self) -> None: ...


class InlineExecutor:
    """Runs every task in the calling process, in order (tests, debugging, ``workers=1``)."""

    name = "inline"
    workers = 1

    def map_unordered(self, fn, tasks):
        for task in tasks:
            yield fn(task)

    def close(self) -> None:
        pass


#: Seconds between a worker's checks that its driver is still alive.
PARENT_POLL_S = 0.25


def _exit_with_parent(parent: int, poll_s: float = PARENT_POLL_S) -> None:
    """Exit this process as soon as ``parent`` is no longer its parent.

    A pool worker otherwise outlives a driver killed by SIGKILL or SIGTERM (neither runs the
    pool's shutdown), holding its memory and the resource tracker's pipe (which keeps the
    tracker alive too). When the driver dies the kernel reparents the worker, so its parent pid
    changes; a daemon thread polls for that. PR_SET_PDEATHSIG is not used: it fires when the
    *thread* that started the worker ends, and the pool may start workers from a helper thread.
    The store is safe against the abrupt exit for the same reason as against kill -9 of a
    worker: a block's done-mask element is written after its chunks.
    """
    import threading
    import time

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(70)  # EX_SOFTWARE: no cleanup, the driver that owned the work is gone

    threading.Thread(target=watch, name="exit-with-driver", daemon=True).start()


def _worker_init(parent: int | None = None) -> None:
    if parent is not None:
        _exit_with_parent(parent)
    # Each worker already is one of N processes: nested threading in Numba or Blosc would only
    # oversubscribe the cores. The workqueue layer also keeps Numba safe in any start method.
    os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")
    os.environ["NUMBA_NUM_THREADS"] = os.environ.get("NUMBA_NUM_THREADS", "1")
    try:
        import numcodecs.blosc

        numcodecs.blosc.set_nthreads(1)
    except Exception:  # numcodecs without blosc: nothing to limit
        pass


#: Warning filter for the resource tracker's "There appear to be N leaked semaphore objects to
#: clean up at shutdown" (`_quiet_resource_tracker`).
_TRACKER_FILTER = "ignore:resource_tracker:UserWarning"


def _quiet_resource_tracker() -> None:
    """Keep the resource tracker from adding its own line after a driver killed by a signal.

    The pool's queues hold named semaphores. A driver that dies without unlinking them (SIGTERM,
    SIGKILL) leaves that to the resource tracker, a process of its own, which then unlinks them
    and warns that they had leaked: a line on stderr after ours that asks nothing of the user.
    The tracker takes its warning filters from ``sys.warnoptions`` when it starts, so a filter
    there silences that warning in the tracker alone (the cleanup still happens).
    """
    if _TRACKER_FILTER not in sys.warnoptions:
        sys.warnoptions.append(_TRACKER_FILTER)


class ProcessPoolExecutorAdapter:
    """A local pool of ``workers`` processes, started with *spawn*.

    Spawn, not fork: a driver that already ran a Numba ``parallel=True`` kernel (or holds zarr's
    event-loop thread) cannot safely fork. Workers exit by themselves when the driver dies
    (`_exit_with_parent`).
    """

    name = "processes"

    def __init__(self, workers: int):
        self.workers = int(workers)
        _quiet_resource_tracker()
        self._pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init,
            initargs=(os.getpid(),),
        )

    def map_unordered(self, fn, tasks):
        pending = {self._pool.submit(fn, t) for t in tasks}
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield fut.result()
        finally:
            for fut in pending:
                fut.cancel()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class DaskExecutor:
    """Tasks on a Dask ``distributed`` cluster, given by address or as a ready client.

    Every worker must see the input files and the store at the same paths (a shared filesystem),
    since tasks pass paths, not data.
    """

    name = "dask"

    def __init__(self, address: str | None = None, client: Any = None):
        from ..optional import require

        Client = require("dask", "running on a Dask cluster (--dask)").Client

        self._own = client is None
        self.client = client if client is not None else Client(address)
        try:
            self.workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        except Exception:
            self.workers = 1

    def map_unordered(self, fn, tasks):
        from distributed import as_completed

        tasks = list(tasks)
        # pure=False: a rerun after a failure must execute again rather than reuse a cached result.
        futures = self.client.map(fn, tasks, pure=False)
        try:
            for fut in as_completed(futures):
                yield fut.result()
        finally:
            for fut in futures:
                if not fut.done():
                    fut.cancel()

    def close(self) -> None:
        if self._own:
            self.client.close()


def make_executor(workers: int = 1, dask_address: str | None = None, dask_client: Any = None) -> Executor:
    if dask_address is not None or dask_client is not None:
        return DaskExecutor(dask_address, dask_client)
    if int(workers) < 1:
        from ..errors import ConfigError

        raise ConfigError(f"workers must be at least 1, got {workers}")
    if int(workers) == 1:
        return InlineExecutor()
    return ProcessPoolExecutorAdapter(workers)
