"""Storage backends: where the store's keys (``objects/ab/cdef...``, ``actions/...``,
``refs/...``) live.  One small interface, two implementations.

- :class:`LocalBackend` (default): a folder on disk.  Writes go to a temp file in the
  target folder, are fsynced and ``os.replace`` d into place; objects are then made
  read-only.  Readers therefore never see a partial file, whenever a process dies.
- :class:`FsspecBackend`: any fsspec filesystem (``s3://``, ``gs://``, ``memory://``).
  Objects are create-only; mutable keys (refs) are single PUTs, which object stores make
  atomic.

``create`` never rewrites a key; the store rewrites a damaged object (wrong size, or bytes
that do not hash to its name) with ``replace(key, data, readonly=True)``, atomically too.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Iterator, Protocol


class Backend(Protocol):
    url: str

    def exists(self, key: str) -> bool: ...
    def size(self, key: str) -> int | None: ...
    def read(self, key: str) -> bytes: ...
    def open(self, key: str) -> BinaryIO:
        """The key's bytes as a file to stream from (FileNotFoundError when absent)."""
    def create(self, key: str, data: bytes, readonly: bool = True) -> bool:
        """Write ``key`` unless it exists; True when this call wrote it."""
    def replace(self, key: str, data: bytes, readonly: bool = False) -> None:
        """Atomically (re)write a key: a mutable one, or a damaged object."""
    def delete(self, key: str) -> None: ...
    def list(self, prefix: str) -> Iterator[str]: ...
    def local_path(self, key: str) -> str | None:
        """A path readers may open directly (local disk only), else None."""


class LocalBackend:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).absolute()
        self.url = str(self.root)

    def _p(self, key: str) -> Path:
        return self.root / key

    def exists(self, key: str) -> bool:
        return self._p(key).exists()

    def size(self, key: str) -> int | None:
        try:
            return self._p(key).stat().st_size
        except FileNotFoundError:
            return None

    def read(self, key: str) -> bytes:
        return self._p(key).read_bytes()

    def open(self, key: str) -> BinaryIO:
        return open(self._p(key), "rb")

    def _write_atomic(self, key: str, data: bytes, readonly: bool) -> None:
        p = self._p(key)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".tmp-", suffix=".part")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            if readonly:
                os.chmod(tmp, 0o444)
            os.replace(tmp, p)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        # fsync the directory so the rename itself survives a power cut
        try:
            dfd = os.open(p.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass

    def create(self, key: str, data: bytes, readonly: bool = True) -> bool:
        if self._p(key).exists():
            return False
        self._write_atomic(key, bytes(data), readonly)
        return True

    def replace(self, key: str, data: bytes, readonly: bool = False) -> None:
        self._write_atomic(key, bytes(data), readonly)  # os.replace also replaces a read-only file

    def delete(self, key: str) -> None:
        p = self._p(key)
        try:
            os.chmod(p, 0o644)
            p.unlink()
        except FileNotFoundError:
            pass

    def list(self, prefix: str) -> Iterator[str]:
        base = self._p(prefix)
        if not base.exists():
            return
        for dirpath, _dirs, files in os.walk(base):
            for name in files:
                if name.startswith(".tmp-"):
                    continue
                full = Path(dirpath) / name
                yield full.relative_to(self.root).as_posix()

    def list_temp(self) -> Iterator[Path]:
        """Leftover temp files of writers that were killed (for gc)."""
        for dirpath, _dirs, files in os.walk(self.root):
            for name in files:
                if name.startswith(".tmp-"):
                    yield Path(dirpath) / name

    def local_path(self, key: str) -> str | None:
        return str(self._p(key))


class FsspecBackend:
    """A store on any fsspec filesystem; test it with ``memory://``."""

    def __init__(self, url: str, **storage_options):
        import fsspec

        self.url = url
        self.fs, root = fsspec.core.url_to_fs(url, **storage_options)
        self.root = root.rstrip("/")

    def _p(self, key: str) -> str:
        return f"{self.root}/{key}"

    def exists(self, key: str) -> bool:
        return self.fs.exists(self._p(key))

    def size(self, key: str) -> int | None:
        try:
            return int(self.fs.size(self._p(key)))
        except FileNotFoundError:
            return None

    def read(self, key: str) -> bytes:
        return self.fs.cat_file(self._p(key))

    def open(self, key: str) -> BinaryIO:
        return self.fs.open(self._p(key), "rb")

    def create(self, key: str, data: bytes, readonly: bool = True) -> bool:
        p = self._p(key)
        if self.fs.exists(p):
            return False
        try:
            with self.fs.open(p, "xb") as f:  # create-only where the filesystem supports it
                f.write(bytes(data))
        except (FileExistsError, ValueError, NotImplementedError, TypeError):
            if self.fs.exists(p):
                return False
            self.fs.pipe_file(p, bytes(data))
        return True

    def replace(self, key: str, data: bytes, readonly: bool = False) -> None:
        self.fs.pipe_file(self._p(key), bytes(data))

    def delete(self, key: str) -> None:
        try:
            self.fs.rm_file(self._p(key))
        except FileNotFoundError:
            pass

    def list(self, prefix: str) -> Iterator[str]:
        base = self._p(prefix)
        if not self.fs.exists(base):
            return
        for full in self.fs.find(base):
            full = full.lstrip("/") if not self.root.startswith("/") else full
            rel = full[len(self.root) + 1:] if full.startswith(self.root) else full
            yield rel.lstrip("/")

    def local_path(self, key: str) -> str | None:
        return None


def open_backend(url: str) -> Backend:
    if "://" in url and not url.startswith("file://"):
        return FsspecBackend(url)
    return LocalBackend(url[len("file://"):] if url.startswith("file://") else url)
