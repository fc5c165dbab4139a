"""The content-addressed artifact store.

Layout under the backend root (dvc-objects style)::

    objects/ab/cdef...     blobs and artifact manifests, by BLAKE3 digest, read-only
    actions/ab/cdef...     action cache: action key -> artifact id (the commit marker)
    refs/<name>            human names (rig/<id>/calibrate, subject/<id>/<stage>) -> id
    external/ab/cdef...    raw files referenced by hash, not copied: digest -> location
    hashcache.sqlite       (path, inode, size, mtime_ns) -> digest of raw files
    locks/                 per-action-key lock files (local disk)

An artifact is a canonical JSON manifest (see :func:`build_manifest`); its id is the
digest of the manifest bytes, and :meth:`Store.put_artifact` is the one place manifests
are written.  Write order makes a crash at any moment harmless: member blobs, then the
manifest, then the action entry, then refs.  A manifest without an action entry is
garbage for ``gc``; an action entry whose blobs are gone is a miss.  ``verify`` and
``gc`` are functions over a Store (:mod:`.verify`, :mod:`.gc`).

Integrity: a manifest is re-hashed whenever it is read (it is small), member blobs are not
(a cache hit checks that they exist with their recorded size); what leaves the store for a
user (checkout, the report) goes through :meth:`Store.copy_verified`, which hashes while it
streams and raises :class:`~capture_pipeline.errors.CorruptError` on a mismatch.  A write
whose object exists keeps it only when it holds the right bytes (right size, and hashing
to its name), else replaces it atomically.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import numpy as np

from capture_pipeline.errors import CorruptError, StoreError
from capture_pipeline.store.backend import Backend, LocalBackend, open_backend
from capture_pipeline.store.hashing import HashCache, canonical_json, copy_hashing, digest_bytes, digest_file

MANIFEST_FORMAT = 1


def _okey(digest: str) -> str:
    return f"objects/{digest[:2]}/{digest[2:]}"


def _akey(key: str) -> str:
    return f"actions/{key[:2]}/{key[2:]}"


def _xkey(digest: str) -> str:
    return f"external/{digest[:2]}/{digest[2:]}"


def _check_digest(d: str, what: str) -> str:
    if len(d) != 64 or any(c not in "0123456789abcdef" for c in d):
        raise StoreError(f"{what}: '{d}' is not a 64-hex-digit BLAKE3 digest")
    return d


class Store:
    """Blobs, manifests, the action cache and refs over one :class:`Backend`."""

    def __init__(self, backend: Backend | str, hash_cache_path: str | None = None):
        self.backend = open_backend(backend) if isinstance(backend, str) else backend
        self.url = self.backend.url
        local = isinstance(self.backend, LocalBackend)
        if hash_cache_path is None:
            hash_cache_path = (str(Path(self.backend.root) / "hashcache.sqlite") if local else
                               str(Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
                                   / "capture-pipeline" / "hashcache.sqlite"))
        self.hash_cache = HashCache(hash_cache_path)
        self.is_local = local
        if local:
            Path(self.backend.root).mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------ blobs
    def put_blob(self, data: bytes) -> str:
        """Store ``data`` under its digest.  An object already there is kept only when it
        holds these bytes; a damaged one (truncated, or same size but other bytes) is
        replaced atomically, so a recompute always repairs what it rewrites."""
        d = digest_bytes(data)
        key = _okey(d)
        if not self.backend.create(key, data) and self.object_digest(d, len(data)) != d:
            self.backend.replace(key, data, readonly=True)
        return d

    def object_digest(self, digest: str, size: int | None = None) -> str | None:
        """What the object named ``digest`` really hashes to (None when absent); when
        ``size`` is given and differs, ``"size:<n>"`` without reading it."""
        key = _okey(digest)
        n = self.backend.size(key)
        if n is None:
            return None
        if size is not None and n != size:
            return f"size:{n}"
        path = self.backend.local_path(key)
        try:
            if path is not None:
                return digest_file(path)[0]
            with self.backend.open(key) as f:
                return copy_hashing(f)[0]
        except FileNotFoundError:
            return None

    def has_object(self, digest: str) -> bool:
        """True when the bytes are in ``objects/`` (not only an external raw file)."""
        return self.backend.exists(_okey(digest))

    def has_blob(self, digest: str, size: int | None = None) -> bool:
        s = self.backend.size(_okey(digest))
        if s is None:
            x = self.external(digest)
            if x is None:
                return False
            try:
                s = os.path.getsize(x["path"])
            except OSError:
                return False
        return size is None or s == size

    def get_blob(self, digest: str) -> bytes:
        _check_digest(digest, "blob")
        key = _okey(digest)
        try:
            return self.backend.read(key)
        except FileNotFoundError:
            pass
        x = self.external(digest)
        if x is None:
            raise StoreError(f"blob {digest[:12]} is missing from the store at {self.url}")
        try:
            data = Path(x["path"]).read_bytes()
        except OSError:
            raise StoreError(f"raw file {x['path']} (blob {digest[:12]}) is gone") from None
        return data

    def copy_verified(self, digest: str, dst: BinaryIO | None, what: str, size: int | None = None) -> int:
        """Stream the blob's bytes into ``dst`` (None: only hash them), hashing as they go;
        raise :class:`CorruptError` (naming ``what``, e.g. an artifact and member, and both
        digests) when they are not the bytes named ``digest``, or are gone.  The caller
        must discard what it wrote when this raises.  Returns the number of bytes."""
        _check_digest(digest, what)
        raw = None
        try:
            src = self.backend.open(_okey(digest))
        except FileNotFoundError:
            x = self.external(digest)
            if x is None:
                raise CorruptError(f"{what}: blob {digest} is missing from the store at {self.url}") from None
            raw = x["path"]
            try:
                src = open(raw, "rb")
            except OSError:
                raise CorruptError(f"{what}: raw file {raw} (blob {digest[:12]}) is gone") from None
        with src:
            actual, n = copy_hashing(src, dst)
        if actual != digest or (size is not None and n != size):
            sizes = f", {n} bytes instead of {size}" if size is not None and n != size else ""
            where = f"raw file {raw} changed since it was hashed" if raw else "stored bytes are corrupt"
            raise CorruptError(f"{what}: {where} (expected digest {digest}, found {actual}{sizes})")
        return n

    def read_verified(self, digest: str, what: str, size: int | None = None) -> bytes:
        """The blob's bytes, hashed as they are read (see :meth:`copy_verified`)."""
        buf = io.BytesIO()
        self.copy_verified(digest, buf, what, size)
        return buf.getvalue()

    def blob_path(self, digest: str) -> str | None:
        """A local path holding the blob's bytes, when there is one (for memory-mapping)."""
        p = self.backend.local_path(_okey(digest))
        if p and os.path.exists(p):
            return p
        x = self.external(digest)
        return x["path"] if x else None

    # ------------------------------------------------------------ raw files
    def register_external(self, path: str | os.PathLike) -> tuple[str, int]:
        """Hash a raw file once (hash cache) and remember where its bytes are."""
        p = os.path.abspath(path)
        d, size = self.hash_cache.digest(p)
        key = _xkey(d)
        loc = {"path": p, "size": size}
        cur = self.external(d)
        if cur != loc:
            self.backend.replace(key, canonical_json(loc))
        return d, size

    def external(self, digest: str) -> dict | None:
        """``{"path", "size"}`` of a registered raw file, or None."""
        try:
            return json.loads(self.backend.read(_xkey(digest)))
        except (FileNotFoundError, OSError):
            return None

    # ------------------------------------------------------------ manifests
    def put_artifact(self, *, schema: str, schema_version: int, attrs: dict, members: dict,
                     provenance: dict, qa: dict | None = None) -> str:
        """Write an artifact's manifest (its members' blobs must be stored already, or be
        registered raw files); return its id, the manifest's digest."""
        manifest = build_manifest(schema=schema, schema_version=schema_version, attrs=attrs,
                                  members=members, provenance=provenance, qa=qa)
        return self.put_blob(canonical_json(manifest))

    def get_manifest(self, artifact_id: str, verify: bool = True) -> dict:
        """The artifact's manifest; its bytes are re-hashed (manifests are small) and a
        mismatch raises :class:`CorruptError` unless ``verify`` is False (``gc`` marks
        conservatively from whatever still parses)."""
        data = self.get_blob(_check_digest(artifact_id, "artifact id"))
        if verify and digest_bytes(data) != artifact_id:
            raise CorruptError(f"artifact {artifact_id[:12]}: its manifest is corrupt (expected digest"
                               f" {artifact_id}, found {digest_bytes(data)})")
        try:
            m = json.loads(data)
        except ValueError:
            raise StoreError(f"artifact {artifact_id[:12]} is not a manifest") from None
        if not isinstance(m, dict) or "members" not in m:
            raise StoreError(f"artifact {artifact_id[:12]} is not a manifest")
        return m

    def manifest_corrupt(self, artifact_id: str) -> bool:
        """True when the artifact's manifest object exists but does not hold its bytes."""
        try:
            data = self.backend.read(_okey(_check_digest(artifact_id, "artifact id")))
        except (FileNotFoundError, OSError):
            return False
        return digest_bytes(data) != artifact_id

    def intact(self, artifact_id: str) -> bool:
        """Manifest present and every member blob present with its recorded size."""
        try:
            m = self.get_manifest(artifact_id)
        except StoreError:
            return False
        return all(self.has_blob(e["digest"], e.get("size")) for e in m["members"].values())

    def view(self, artifact_id: str) -> "StoredArtifact":
        return StoredArtifact(self, artifact_id)

    # ------------------------------------------------------------ action cache
    def lookup_action(self, key: str, check: bool = True) -> str | None:
        try:
            aid = self.backend.read(_akey(key)).decode().strip()
        except (FileNotFoundError, OSError):
            return None
        if check and not self.intact(aid):
            return None
        return aid

    def record_action(self, key: str, artifact_id: str) -> None:
        self.backend.replace(_akey(key), artifact_id.encode())

    def actions(self) -> Iterator[tuple[str, str]]:
        for k in self.backend.list("actions"):
            key = k.split("/", 1)[1].replace("/", "")
            try:
                yield key, self.backend.read(k).decode().strip()
            except FileNotFoundError:
                continue

    @contextlib.contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Exclusive per-key lock (local stores): concurrent runs cooperate, not race."""
        if not self.is_local:
            yield
            return
        d = Path(self.backend.root) / "locks"
        d.mkdir(exist_ok=True)
        with open(d / f"{key[:32]}.lock", "a") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    # ------------------------------------------------------------ refs
    def set_ref(self, name: str, artifact_id: str) -> None:
        self.backend.replace(f"refs/{_safe_ref(name)}", artifact_id.encode())

    def get_ref(self, name: str) -> str | None:
        try:
            return self.backend.read(f"refs/{_safe_ref(name)}").decode().strip()
        except (FileNotFoundError, OSError):
            return None

    def refs(self) -> dict[str, str]:
        out = {}
        for k in self.backend.list("refs"):
            try:
                out[k[len("refs/"):]] = self.backend.read(k).decode().strip()
            except FileNotFoundError:
                continue
        return dict(sorted(out.items()))

    def resolve(self, ref_or_id: str) -> str:
        """A ref name, a full id or a unique id prefix (>= 6 hex digits) -> artifact id."""
        aid = self.get_ref(ref_or_id) if not ref_or_id.startswith("/") else None
        if aid:
            return aid
        s = ref_or_id.lower()
        if len(s) == 64 and self.has_blob(s):
            return s
        if len(s) >= 6 and all(c in "0123456789abcdef" for c in s):
            hits = [k.split("/", 1)[1].replace("/", "") for k in self.backend.list(f"objects/{s[:2]}")]
            hits = [h for h in hits if h.startswith(s)]
            if len(hits) == 1:
                return hits[0]
            if len(hits) > 1:
                raise StoreError(f"'{ref_or_id}' is ambiguous: {len(hits)} objects start with it")
        raise StoreError(f"no ref or artifact named '{ref_or_id}' in the store at {self.url}")

    # ------------------------------------------------------------ maintenance (verify, gc)
    def objects(self) -> Iterator[tuple[str, str]]:
        """``(digest, backend key)`` of every object (blob or manifest) in ``objects/``."""
        for k in self.backend.list("objects"):
            yield k.split("/", 1)[1].replace("/", ""), k

    def delete_blob(self, digest: str) -> None:
        self.backend.delete(_okey(digest))

    def delete_action(self, key: str) -> None:
        self.backend.delete(_akey(key))


def _safe_ref(name: str) -> str:
    parts = name.strip("/").split("/")
    if not parts or any(p in ("", ".", "..") for p in parts):
        raise StoreError(f"bad ref name '{name}'")
    return "/".join(parts)


class StoredArtifact:
    """Read-only view of a stored artifact (implements ``stage.ArtifactView``)."""

    def __init__(self, store: Store, artifact_id: str):
        self.store = store
        self.id = artifact_id
        self.manifest = store.get_manifest(artifact_id)

    @property
    def attrs(self) -> dict:
        return self.manifest.get("attrs", {})

    @property
    def schema(self) -> str:
        return self.manifest.get("schema", "")

    def members(self) -> list[str]:
        return sorted(self.manifest["members"])

    def entry(self, name: str) -> dict:
        try:
            return self.manifest["members"][name]
        except KeyError:
            raise StoreError(f"artifact {self.id[:12]} ({self.schema}) has no member '{name}'") from None

    def bytes(self, name: str) -> bytes:
        return self.store.get_blob(self.entry(name)["digest"])

    def read_verified(self, name: str, label: str | None = None) -> bytes:
        """A member's bytes, hashed while read (for what leaves the store: checkout, report)."""
        e = self.entry(name)
        return self.store.read_verified(e["digest"], self.what(name, label), e.get("size"))

    def what(self, name: str, label: str | None = None) -> str:
        """``artifact <label> (<id>) member '<name>'``: how errors name a member."""
        who = f"{label} ({self.id[:12]})" if label and label != self.id else self.id[:12]
        return f"artifact {who} member '{name}'"

    def array(self, name: str) -> np.ndarray:
        e = self.entry(name)
        p = self.store.blob_path(e["digest"])
        if p is not None and e.get("kind") == "array":
            return np.load(p, mmap_mode="r", allow_pickle=False)
        return np.load(io.BytesIO(self.bytes(name)), allow_pickle=False)

    def json(self, name: str) -> Any:
        return json.loads(self.bytes(name))

    def blob(self, digest: str) -> bytes:
        return self.store.get_blob(digest)


def build_manifest(*, schema: str, schema_version: int, attrs: dict, members: dict,
                   provenance: dict, qa: dict | None = None) -> dict:
    """The canonical manifest dict (see docs/ARCHITECTURE.md, "Artifact manifest")."""
    return {
        "format": MANIFEST_FORMAT,
        "schema": schema,
        "schema_version": schema_version,
        "attrs": attrs,
        "members": dict(sorted(members.items())),
        "provenance": provenance,
        "qa": qa or {},
    }


_STORES: dict[str, Store] = {}


def open_store(url: str) -> Store:
    """A per-process cached :class:`Store` for ``url`` (used by executor workers)."""
    st = _STORES.get(url)
    if st is None:
        st = _STORES[url] = Store(url)
    return st
