"""The content-addressed store: backends, blobs, manifests, action cache, refs."""

from .backend import Backend, FsspecBackend, LocalBackend, open_backend
from .store import Store, StoredArtifact, VerifyReport, build_manifest, open_store

__all__ = ["Backend", "FsspecBackend", "LocalBackend", "open_backend", "Store",
           "StoredArtifact", "VerifyReport", "build_manifest", "open_store"]
