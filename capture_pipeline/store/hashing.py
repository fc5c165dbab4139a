"""BLAKE3 digests of bytes and files, and the hash cache for raw input files.

Digests are 64-char lowercase hex strings (BLAKE3-256).  Raw capture files are hashed
once: :class:`HashCache` remembers ``(path, inode, size, mtime_ns) -> digest`` in a small
SQLite file, so a second ingest of a terabyte capture only ``stat`` s its files.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
from pathlib import Path
from typing import BinaryIO

import blake3

#: Read files in 8 MiB blocks: large enough that hashing, not syscalls, dominates.
_BLOCK = 8 << 20


def digest_bytes(data: bytes | memoryview) -> str:
    return blake3.blake3(data).hexdigest()


def digest_file(path: str | os.PathLike) -> tuple[str, int]:
    """``(digest, size)`` of a file, streamed (memory-mapped by blake3 when possible)."""
    h = blake3.blake3()
    size = os.path.getsize(path)
    if size > _BLOCK:
        h.update_mmap(str(path))
    else:
        with open(path, "rb") as f:
            h.update(f.read())
    return h.hexdigest(), size


def copy_hashing(src: BinaryIO, dst: BinaryIO | None = None) -> tuple[str, int]:
    """Stream ``src`` to ``dst`` (or nowhere) in 8 MiB blocks, hashing as it goes:
    ``(digest, size)`` of the bytes read, so what was written is what was hashed."""
    h = blake3.blake3()
    size = 0
    while True:
        block = src.read(_BLOCK)
        if not block:
            break
        h.update(block)
        if dst is not None:
            dst.write(block)
        size += len(block)
    return h.hexdigest(), size


def canonical_json(obj: object) -> bytes:
    """Canonical JSON bytes: sorted keys, no whitespace, UTF-8, no NaN/inf."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False).encode()


def digest_json(obj: object) -> str:
    return digest_bytes(canonical_json(obj))


class HashCache:
    """``(path, inode, size, mtime_ns) -> digest`` for raw input files, in SQLite.

    Safe to share between processes (SQLite locking); a file whose inode, size or
    mtime changed is hashed again.
    """

    def __init__(self, db_path: str | os.PathLike):
        self.db_path = str(db_path)
        Path(self.db_path).parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()

    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.db_path, timeout=60)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("CREATE TABLE IF NOT EXISTS files (path TEXT PRIMARY KEY, inode INTEGER,"
                         " size INTEGER, mtime_ns INTEGER, digest TEXT)")
            self._local.conn = conn
        return conn

    def digest(self, path: str | os.PathLike) -> tuple[str, int]:
        """``(digest, size)`` of ``path``, from the cache when its stat is unchanged."""
        p = os.path.abspath(path)
        st = os.stat(p)
        conn = self._conn()
        row = conn.execute("SELECT inode, size, mtime_ns, digest FROM files WHERE path=?",
                           (p,)).fetchone()
        if row and row[0] == st.st_ino and row[1] == st.st_size and row[2] == st.st_mtime_ns:
            return row[3], st.st_size
        d, size = digest_file(p)
        with conn:
            conn.execute("INSERT OR REPLACE INTO files VALUES (?,?,?,?,?)",
                         (p, st.st_ino, st.st_size, st.st_mtime_ns, d))
        return d, size

    def lookup(self, path: str | os.PathLike) -> str | None:
        """The cached digest if ``path``'s stat still matches, else None (no hashing)."""
        p = os.path.abspath(path)
        try:
            st = os.stat(p)
        except OSError:
            return None
        row = self._conn().execute("SELECT inode, size, mtime_ns, digest FROM files WHERE path=?",
                                   (p,)).fetchone()
        if row and row[0] == st.st_ino and row[1] == st.st_size and row[2] == st.st_mtime_ns:
            return row[3]
        return None
