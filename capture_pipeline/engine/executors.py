"""Executors: how the runner's tasks are spread over cores or machines.

One small interface, :class:`Executor` ``.map(fn, items)`` yielding ``(index,
result)`` as tasks complete.  Tasks are small picklable records (artifact ids, chunk
ranges, config JSON), never arrays: a worker opens the store itself and writes its
outputs there, so results are byte-identical whichever executor ran them.

- ``serial``: in this process, in order (debugging, tiny runs).
- ``process``: a local process pool (spawned workers, one BLAS/OpenCV thread each).  The
  workers die with the run: on Linux a parent-death signal (``PR_SET_PDEATHSIG``), and
  everywhere a watchdog thread that exits the worker once its parent is gone, so a
  SIGKILLed run leaves no worker behind.
- ``dask``: Dask distributed; a LocalCluster unless a scheduler address is given.  The
  workers must see the same store (a shared filesystem or an object store) and the raw
  capture folders.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator, Protocol

from capture_pipeline.errors import ConfigError

NAMES = ("serial", "process", "dask")

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class Executor(Protocol):
    name: str
    workers: int

    def map(self, fn: Callable[[Any], Any], items: list) -> Iterator[tuple[int, Any]]: ...
    def close(self) -> None: ...


class SerialExecutor:
    name = "serial"
    workers = 1

    def map(self, fn, items):
        for i, it in enumerate(items):
            yield i, fn(it)

    def close(self) -> None:
        pass


#: Seconds between two looks of a worker's watchdog at its parent.
WATCHDOG_S = 0.5
_PR_SET_PDEATHSIG = 1


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(WATCHDOG_S)
        if os.getppid() != parent:  # re-parented: the run is gone
            os._exit(1)


def _die_with_parent(parent: int, pdeathsig: bool) -> None:
    """Make this worker end when the process that started it ends, even by SIGKILL.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``, then a look at the parent's pid (it may
    have died before the prctl).  The signal follows the *thread* that started the worker,
    so it is asked for only when that was the main thread.  Everywhere: a daemon thread
    that polls ``os.getppid()``.
    """
    if pdeathsig and sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watchdog still covers it
    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="parent-watchdog", daemon=True).start()


def _worker_init(parent: int | None = None, pdeathsig: bool = False) -> None:
    if parent is not None:
        _die_with_parent(parent, pdeathsig)
    # One thread per worker process: the pool already uses every core.
    for v in _THREAD_VARS:
        os.environ[v] = "1"
    import logging

    # progress lines from inside tasks (capture_pipeline.engine.progress) reach the terminal
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:
        pass


class ProcessExecutor:
    name = "process"

    def __init__(self, workers: int = 0):
        self.workers = _check_workers(workers) or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None
        self._pdeathsig = False

    def _get(self) -> ProcessPoolExecutor:
        # workers are started by the thread that submits; the parent-death signal follows
        # that thread, so only a pool used from the main thread asks for it
        main = threading.current_thread() is threading.main_thread()
        main = main and not os.environ.get("CAPTURE_PIPELINE_NO_PDEATHSIG")  # (tests: the watchdog alone)
        if self._pool is not None and self._pdeathsig and not main:
            self.close()
        if self._pool is None:
            self._pdeathsig = main
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_init, initargs=(os.getpid(), main))
        return self._pool

    def map(self, fn, items):
        if len(items) == 1 or self.workers == 1:  # no pool start-up for a single task
            for i, it in enumerate(items):
                yield i, fn(it)
            return
        pool = self._get()
        futs = {pool.submit(fn, it): i for i, it in enumerate(items)}
        pending = set(futs)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield futs[f], f.result()
        except BaseException:
            for f in pending:
                f.cancel()
            raise

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor:
    name = "dask"

    def __init__(self, workers: int = 0, scheduler: str | None = None, processes: bool = True):
        self.workers = _check_workers(workers) or os.cpu_count() or 1
        self.scheduler = scheduler
        self.processes = processes
        self._client = None
        self._cluster = None

    def _get(self):
        if self._client is None:
            from dask.distributed import Client, LocalCluster

            if self.scheduler:
                self._client = Client(self.scheduler)
            else:
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                             processes=self.processes, dashboard_address=None)
                self._client = Client(self._cluster)
        return self._client

    def map(self, fn, items):
        from dask.distributed import as_completed

        client = self._get()
        futs = client.map(fn, items, pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        for f in as_completed(futs):
            yield index[f.key], f.result()

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


def _check_workers(workers) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ConfigError(f"--workers: expected an integer >= 0 (0 = every core), found {workers!r}")
    return workers


def make_executor(name: str, workers: int = 0, scheduler: str | None = None) -> Executor:
    _check_workers(workers)
    if name == "serial":
        return SerialExecutor()
    if name == "process":
        return ProcessExecutor(workers)
    if name == "dask":
        return DaskExecutor(workers, scheduler)
    raise ConfigError(f"--executor: expected one of {', '.join(NAMES)}, found '{name}'")


def iter_chunks(n: int, size: int) -> Iterable[range]:
    for a in range(0, n, size):
        yield range(a, min(n, a + size))
