"""Storage backends: where the store's keys (``objects/ab/cdef...``, ``actions/...``,
``refs/...``) live.  One small interface, two implementations.

- :class:`LocalBackend` (default): a folder on disk.  Writes go to a temp file in the
  target folder, are fsynced and ``os.replace`` d into place; objects are then made
  read-only.  Readers therefore never see a partial file, whenever a process dies.
- :class:`FsspecBackend`: any fsspec filesystem (``s3://``, ``gs://``, ``memory://``).
  Objects are create-only; mutable keys (refs) are single PUTs, which object stores make
  atomic.  On ``s3://`` a create is a conditional PUT (``If-None-Match: *``): of two
  writers racing for one key exactly one wins and the other is told, and S3 stores a PUT
  only once its whole body has arrived (``Content-Length``, and the CRC32 checksum botocore
  sends), so a dropped connection leaves no object.  Elsewhere a create is fsspec's
  exists-then-write, which two writers can race (harmless for ``objects/``: both write the
  same bytes under a digest).  Listings are not cached: other processes write the store too.
  The endpoint and credentials come from botocore's own settings (``AWS_ENDPOINT_URL``,
  ``AWS_ACCESS_KEY_ID`` ..., ``~/.aws``); see docs/ARCHITECTURE.md, "The store".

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


#: fsspec protocols whose ``pipe_file(mode="create")`` is an atomic conditional PUT.
CONDITIONAL_CREATE = ("s3", "s3a")


class FsspecBackend:
    """A store on any fsspec filesystem; test it with ``memory://``.  ``storage_options``
    go to the filesystem (e.g. ``endpoint_url=`` for s3fs)."""

    def __init__(self, url: str, **storage_options):
        import fsspec

        self.url = url
        storage_options.setdefault("use_listings_cache", False)  # other processes write too
        self.fs, root = fsspec.core.url_to_fs(url, **storage_options)
        self.root = root.rstrip("/")
        protocols = (self.fs.protocol,) if isinstance(self.fs.protocol, str) else tuple(self.fs.protocol)
        #: True when two writers of one key cannot both win (see :meth:`create`)
        self.atomic_create = any(p in CONDITIONAL_CREATE for p in protocols)

    def _p(self, key: str) -> str:
        return f"{self.root}/{key}"

    def exists(self, key: str) -> bool:
        return self.size(key) is not None

    def size(self, key: str) -> int | None:
        p = self._p(key)
        try:
            if self.atomic_create:  # one HEAD: a key is never a folder, so no listing when it is absent
                bucket, k, _ = self.fs.split_path(p)
                return int(self.fs.call_s3("head_object", Bucket=bucket, Key=k)["ContentLength"])
            return int(self.fs.size(p))
        except FileNotFoundError:
            return None

    def read(self, key: str) -> bytes:
        if self.atomic_create:  # one GET (s3fs would first HEAD, and list when the key is absent)
            return self.fs.cat_file(self._p(key), max_concurrency=1)
        return self.fs.cat_file(self._p(key))

    def open(self, key: str) -> BinaryIO:
        return self.fs.open(self._p(key), "rb")

    def create(self, key: str, data: bytes, readonly: bool = True) -> bool:
        """Write ``key`` unless it exists; True when this call wrote it.  On s3 the write is
        a conditional PUT, so a writer that lost a race is told (False) and the object holds
        the winner's bytes whole; on other filesystems it is exists-then-write (racy)."""
        p = self._p(key)
        if self.exists(key):  # a HEAD: no upload of bytes that are there already
            return False
        try:
            self.fs.pipe_file(p, bytes(data), mode="create")
        except FileExistsError:
            return False
        except TypeError:  # an fsspec whose pipe_file has no ``mode`` (before 2024.12): exists-then-write
            if self.atomic_create:
                raise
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
        try:
            found = self.fs.find(base)
        except FileNotFoundError:
            return
        for full in found:
            full = full.lstrip("/") if not self.root.startswith("/") else full
            rel = full[len(self.root) + 1:] if full.startswith(self.root) else full
            yield rel.lstrip("/")

    def local_path(self, key: str) -> str | None:
        return None


def open_backend(url: str) -> Backend:
    if "://" in url and not url.startswith("file://"):
        return FsspecBackend(url)
    return LocalBackend(url[len("file://"):] if url.startswith("file://") else url)
