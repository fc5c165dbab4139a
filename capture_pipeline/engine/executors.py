"""Executors: how the runner's tasks are spread over cores or machines.

One small interface, :class:`Executor` ``.map(fn, items)`` yielding ``(index,
result)`` as tasks complete.  Tasks are small picklable records (artifact ids, chunk
ranges, config JSON), never arrays: a worker opens the store itself and writes its
outputs there, so results are byte-identical whichever executor ran them.

- ``serial``: in this process, in order (debugging, tiny runs).
- ``process``: a local process pool (spawned workers, one BLAS/OpenCV thread each).
- ``dask``: Dask distributed; a LocalCluster unless a scheduler address is given.  The
  workers must see the same store (a shared filesystem or an object store) and the raw
  capture folders.
"""

from __future__ import annotations

import multiprocessing
import os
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


def _worker_init() -> None:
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
        self.workers = workers or os.cpu_count() or 1
        self._pool: ProcessPoolExecutor | None = None

    def _get(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.workers,
                                             mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_worker_init)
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
        self.workers = workers or os.cpu_count() or 1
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


def make_executor(name: str, workers: int = 0, scheduler: str | None = None) -> Executor:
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
