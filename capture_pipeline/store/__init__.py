"""The content-addressed store: backends, blobs, manifests, action cache, refs."""

from capture_pipeline.store.backend import Backend, FsspecBackend, LocalBackend, open_backend
from capture_pipeline.store.store import Store, StoredArtifact, VerifyReport, build_manifest, open_store

__all__ = ["Backend", "FsspecBackend", "LocalBackend", "open_backend", "Store",
           "StoredArtifact", "VerifyReport", "build_manifest", "open_store"]
