"""Per-key lock files under a local store's ``locks/``: concurrent runs cooperate, not race.

A lock is ``locks/<key[:32]>.lock``, held by an exclusive ``flock`` on the open file (the
kernel drops it when the holder dies, however it dies) and carrying, as JSON, who holds
it: ``{"pid", "host", "run_pid", "run", "what", "since"}``, so that a run that has to wait
can say for whom (``waiting for run <pid> on <host>``).

Protocol (what keeps ``locks/`` from filling up without ever letting two holders in):

- acquire: open (create) the path, ``flock`` it, then check that the path still names the
  file that was locked (a holder may have removed it meanwhile; if so, start again), and
  write the owner JSON;
- release: remove the path *while still holding* the flock, then unlock.  A waiter that
  had opened the removed file gets its flock on a file that no longer has a name, sees
  that, and starts again on the new one.
- a lock file whose flock is free but that still has an owner (the holder was killed) is
  simply taken over; :func:`sweep` removes such leftovers.
- a flock held although its owner on this host is dead (a leftover child process
  inherited the file descriptor) is broken: the path is removed, after the same dead
  owner has been seen for :data:`STALE_GRACE_S`, so a holder that has locked the file but
  not yet written its JSON is never mistaken for it.  An owner on another host cannot be
  checked: the run waits for it, and says so.

Object stores (``s3://``) have no lock files; their create-only writes keep them consistent.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import time
from pathlib import Path
from typing import Any, Callable, Iterator

from capture_pipeline.errors import StoreError

log = logging.getLogger("capture_pipeline")

HOST = socket.gethostname()
#: Seconds between two tries of a held lock (the first tries are quicker).
POLL_S = 0.25
#: Seconds a held flock must show the same dead owner (this host) before it is broken.
STALE_GRACE_S = 2.0

#: Seconds before a process says again that it waits for the same run (one line per
#: owner, not one per chunk).
SAY_AGAIN_S = 60.0
_said: dict[tuple, float] = {}

#: Who this process works for (set by the runner, and by each task in a worker), written
#: into every lock it takes: {"run_pid", "run"}.
_RUN: dict = {}


def set_run(run_pid: int | None = None, run: str = "") -> None:
    """Record the run this process works for (its main process's pid and the run id)."""
    _RUN.clear()
    if run_pid is not None:
        _RUN.update(run_pid=int(run_pid), run=str(run))


def current_run() -> dict:
    return {"run_pid": _RUN.get("run_pid", os.getpid()), "run": _RUN.get("run", "")}


def pid_alive(pid: Any) -> bool:
    """Whether ``pid`` is a live process on this host (a zombie counts as dead)."""
    if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except (OSError, IndexError):
        return True


def _read_fd(fd: int) -> dict | None:
    try:
        data = os.pread(fd, 4096, 0)
        owner = json.loads(data) if data else None
    except (OSError, ValueError):
        return None
    return owner if isinstance(owner, dict) else None


def _same_file(fd: int, path: Path) -> bool:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return False
    fst = os.fstat(fd)
    return (st.st_ino, st.st_dev) == (fst.st_ino, fst.st_dev)


def describe(owner: dict | None) -> str:
    """``run <pid> on <host>`` for a lock's owner JSON (``another run`` when unreadable)."""
    if not owner:
        return "another run"
    pid = owner.get("run_pid", owner.get("pid", "?"))
    return f"run {pid} on {owner.get('host', '?')}"


class LockFile:
    """One exclusive lock file; :meth:`acquire` waits (saying for whom), :meth:`release`
    removes the file."""

    def __init__(self, directory: str | os.PathLike, key: str, what: str = ""):
        self.directory = Path(directory)
        self.path = self.directory / f"{key[:32]}.lock"
        self.what = what
        self.fd: int | None = None

    def _try(self) -> tuple[bool, int]:
        """Open and try to flock the path; (locked, fd)."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                os.close(fd)
                raise
            return False, fd
        return True, fd

    def acquire(self, timeout: float | None = None,
                on_wait: Callable[[dict | None], None] | None = None) -> None:
        """Take the lock; StoreError after ``timeout`` seconds (None: wait for ever)."""
        if self.fd is not None:
            raise RuntimeError(f"{self.path}: already held by this LockFile")
        self.directory.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        announced: tuple | None = None
        dead_seen: tuple[tuple, float] | None = None
        delay = 0.02
        while True:
            locked, fd = self._try()
            if locked:
                if not _same_file(fd, self.path):  # released (removed) meanwhile: again
                    os.close(fd)
                    continue
                left = _read_fd(fd)
                if left:
                    log.debug("%s: took over the lock left by %s (pid %s, gone)", self.path, describe(left),
                              left.get("pid"))
                owner = {"pid": os.getpid(), "host": HOST, **current_run(), "what": self.what,
                         "since": round(time.time(), 3)}
                data = json.dumps(owner, sort_keys=True).encode()
                os.ftruncate(fd, 0)
                os.pwrite(fd, data, 0)
                self.fd = fd
                return
            owner = _read_fd(fd)
            ino = os.fstat(fd).st_ino
            os.close(fd)
            if owner and owner.get("host") == HOST and not pid_alive(owner.get("pid")):
                sig = (ino, json.dumps(owner, sort_keys=True))
                now = time.monotonic()
                if dead_seen is None or dead_seen[0] != sig:
                    dead_seen = (sig, now)
                elif now - dead_seen[1] >= STALE_GRACE_S and self._break(ino, owner):
                    log.warning("%s: broke the stale lock of %s (pid %s is not running)",
                                self.what or self.path.name, describe(owner), owner.get("pid"))
                    dead_seen = None
                    continue
            else:
                dead_seen = None
            who = (owner or {}).get("run_pid"), (owner or {}).get("host"), (owner or {}).get("pid")
            now = time.monotonic()
            if not owner and now - t0 < 1.0:
                pass  # the holder has just locked and not yet written its name
            elif who != announced:
                announced = who
                if now - _said.get(who, -SAY_AGAIN_S) >= SAY_AGAIN_S or not owner:
                    _said[who] = now
                    log.warning("%s: waiting for %s (lock %s)", self.what or "a task", describe(owner),
                                self.path)
                if on_wait is not None:
                    on_wait(owner)
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise StoreError(f"{self.path}: still held by {describe(owner)} after {timeout:g} s")
            time.sleep(delay)
            delay = min(POLL_S, delay * 2)

    def _break(self, ino: int, owner: dict) -> bool:
        """Remove the path if it still is the file (inode) and owner that were judged stale."""
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            return False
        try:
            if os.fstat(fd).st_ino != ino or _read_fd(fd) != owner:
                return False
            os.unlink(self.path)
            return True
        except FileNotFoundError:
            return False
        finally:
            os.close(fd)

    def release(self) -> None:
        fd, self.fd = self.fd, None
        if fd is None:
            return
        try:
            if _same_file(fd, self.path):  # (it is, unless someone broke the lock)
                os.unlink(self.path)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)

    def __enter__(self) -> "LockFile":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def lock_dir(store) -> Path | None:
    """``<store>/locks`` for a local store, None for an object store."""
    if not getattr(store, "is_local", False):
        return None
    return Path(store.backend.root) / "locks"


@contextlib.contextmanager
def hold(store, key: str, what: str = "", timeout: float | None = None) -> Iterator[None]:
    """Exclusive per-key lock on a store (a no-op on object stores)."""
    d = lock_dir(store)
    if d is None:
        yield
        return
    lk = LockFile(d, key, what)
    lk.acquire(timeout=timeout)
    try:
        yield
    finally:
        lk.release()


def sweep(store) -> int:
    """Remove lock files nobody holds (left by killed runs); returns how many."""
    d = lock_dir(store)
    if d is None or not d.is_dir():
        return 0
    n = 0
    for p in sorted(d.glob("*.lock")):
        try:
            fd = os.open(p, os.O_RDWR)
        except FileNotFoundError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # held: in use
            if _same_file(fd, p):
                os.unlink(p)
                n += 1
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
    return n
