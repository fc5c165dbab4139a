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
  capture folders.  Before the first task goes to a remote scheduler, a probe runs on
  every worker (``client.run``): the client writes a probe file into the store and each
  worker must find it there and be able to write next to it, else the run stops with one
  line naming the worker and the store; each task checks again that a local store's folder
  exists on its worker (a worker that joined later), rather than silently starting an
  empty store there.  Log records of ``capture_pipeline`` loggers inside tasks (the
  in-task progress lines of :mod:`capture_pipeline.engine.progress`) are forwarded to the
  client and printed there; Dask's own INFO chatter is quieted (``distributed`` at
  WARNING) while the executor is open.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import os
import signal
import sys
import tempfile
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator, Protocol

from capture_pipeline.errors import ConfigError, StoreError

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


#: Seconds to wait for a remote scheduler to answer, and for its first worker to register.
CONNECT_S = 20.0
WORKERS_S = 60.0
#: What a remote worker needs, said whenever one cannot use the store.
STORE_NEEDED = "workers must see the store: a shared filesystem or an object store (s3://...)"
#: Name prefix of the probe files (a temp-file name: listings skip it, ``gc`` sweeps a leftover).
PROBE_PREFIX = ".tmp-probe-"
#: Logger whose records inside Dask tasks are forwarded to the client.
TASK_LOGGER = "capture_pipeline"


def _local_root(url: str) -> str | None:
    """The folder of a local store URL (a path or file://), None for an object store."""
    if "://" in url and not url.startswith("file://"):
        return None
    return os.path.abspath(url[len("file://"):] if url.startswith("file://") else url)


def _probe_store(url: str, key: str, token: bytes) -> str:
    """On a worker: '' when it sees the client's store at ``url`` (the probe file ``key``
    with ``token`` in it) and can write there, else what is wrong, in a few words."""
    from capture_pipeline.store.backend import open_backend

    root = _local_root(url)
    if root is not None and not os.path.isdir(root):
        return "the folder does not exist there"
    try:
        be = open_backend(url)
        try:
            seen = be.read(key)
        except FileNotFoundError:
            seen = None
        if seen != token:
            return "what it finds there is not the client's store (the client's probe file is not in it)"
        if root is not None:
            fd, tmp = tempfile.mkstemp(dir=root, prefix=PROBE_PREFIX)
            os.close(fd)
            os.unlink(tmp)
        else:
            wkey = f"{key}-{uuid.uuid4().hex[:8]}"
            be.replace(wkey, b"")
            be.delete(wkey)
    except Exception as exc:  # permissions, credentials, network: say which
        first = (str(exc).splitlines() or [""])[0]
        return f"it cannot read or write there ({type(exc).__name__}: {first})"
    return ""


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return "?"


def _dask_task(fn: Callable[[Any], Any], forward: bool, item: Any) -> Any:
    """What a Dask worker runs for one item: ``fn(item)``.  In worker processes
    (``forward``): ``capture_pipeline`` log records at INFO (forwarded to the client), and
    for a local store a look that its folder exists on this worker."""
    if forward and logging.getLogger(TASK_LOGGER).level == logging.NOTSET:
        logging.getLogger(TASK_LOGGER).setLevel(logging.INFO)
    url = getattr(item, "store_url", None)
    root = _local_root(url) if forward and isinstance(url, str) else None
    if root is not None and not os.path.isdir(root):
        raise StoreError(f"store {url}: worker {_worker_address()} cannot use it: the folder does not exist"
                         f" there; {STORE_NEEDED}")
    return fn(item)


class DaskExecutor:
    name = "dask"

    def __init__(self, workers: int = 0, scheduler: str | None = None, processes: bool = True):
        self.workers = _check_workers(workers) or os.cpu_count() or 1
        self.scheduler = scheduler
        self.processes = processes
        self._client = None
        self._cluster = None
        self._forward = False
        self._checked: set[str] = set()       # store URLs every worker was seen to use
        self._dask_level: int | None = None   # the ``distributed`` logger's level before

    def _get(self):
        if self._client is None:
            from dask.distributed import Client, LocalCluster

            dlog = logging.getLogger("distributed")
            if self._dask_level is None:
                self._dask_level = dlog.level
            dlog.setLevel(logging.WARNING)  # the pipeline's lines, not the scheduler's chatter
            if self.scheduler:
                try:
                    self._client = Client(self.scheduler, timeout=CONNECT_S)
                except (OSError, TimeoutError) as exc:
                    first = (str(exc).splitlines() or [""])[0]
                    raise ConfigError(f"--scheduler {self.scheduler}: no Dask scheduler answered ({first});"
                                      f" expected the tcp://HOST:PORT that `dask scheduler` prints") from None
            else:
                # no dashboard; its HTTP server (health checks) on a free port, not a warning
                # that 8787 is taken
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                             processes=self.processes, dashboard_address=":0",
                                             scheduler_kwargs={"dashboard": False})
                self._client = Client(self._cluster)
            # in-process workers share this process's loggers: nothing to forward
            self._forward = bool(self.scheduler) or self.processes
            if self._forward:
                self._client.forward_logging(TASK_LOGGER, level=logging.INFO)
        return self._client

    def check_store(self, url: str) -> None:
        """Stop unless every worker of the remote scheduler sees the store at ``url``
        (the client's probe file there) and can write to it."""
        if not self.scheduler or url in self._checked:
            return
        from capture_pipeline.store.backend import open_backend

        client = self._get()
        try:
            client.wait_for_workers(1, timeout=WORKERS_S)
        except TimeoutError:
            raise ConfigError(f"--scheduler {self.scheduler}: no worker registered within {WORKERS_S:g} s;"
                              f" expected workers started with `dask worker {self.scheduler}`") from None
        be = open_backend(url)
        key = f"{PROBE_PREFIX}{uuid.uuid4().hex}"
        token = f"capture-pipeline store probe {key}".encode()
        try:
            be.replace(key, token)
        except OSError as exc:
            raise StoreError(f"store {url}: cannot write a probe file in it ({exc})") from None
        try:
            seen = client.run(_probe_store, url, key, token, on_error="return")
        finally:
            be.delete(key)
        for addr, why in seen.items():
            if isinstance(why, BaseException):  # e.g. capture_pipeline not importable there
                first = (str(why).splitlines() or [""])[0]
                seen[addr] = (f"it could not run the store probe ({type(why).__name__}: {first}); workers need"
                              f" the client's environment (capture-pipeline installed)")
        bad = sorted((addr, why) for addr, why in seen.items() if why)
        if bad:
            addr, why = bad[0]
            more = f" (and {len(bad) - 1} more worker(s))" if len(bad) > 1 else ""
            raise StoreError(f"store {url}: worker {addr}{more} cannot use it: {why}; {STORE_NEEDED}")
        self._checked.add(url)

    def map(self, fn, items):
        from dask.distributed import as_completed

        client = self._get()
        for url in sorted({u for u in (getattr(it, "store_url", None) for it in items) if isinstance(u, str)}):
            self.check_store(url)
        futs = client.map(functools.partial(_dask_task, fn, self._forward), items, pure=False)
        index = {f.key: i for i, f in enumerate(futs)}
        try:
            for f in as_completed(futs):
                yield index[f.key], f.result()
        except BaseException:
            try:
                client.cancel([f for f in futs if not f.done()])
            except Exception:  # the scheduler may be gone: the error that stopped the run matters
                pass
            raise

    def close(self) -> None:
        if self._client is not None:
            if self._forward:
                try:
                    self._client.unforward_logging(TASK_LOGGER)
                except Exception:  # the scheduler may be gone already
                    pass
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None
        if self._dask_level is not None:
            logging.getLogger("distributed").setLevel(self._dask_level)
            self._dask_level = None
        self._checked.clear()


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
