"""The content-addressed store: backends, blobs, manifests, action cache, refs; verify
and gc over a store; memo artifacts; checkout; hashing and the raw-file hash cache."""

from capture_pipeline.store.backend import Backend, FsspecBackend, LocalBackend, open_backend
from capture_pipeline.store.gc import GcReport, gc
from capture_pipeline.store.store import Store, StoredArtifact, build_manifest, open_store
from capture_pipeline.store.verify import VerifyReport, verify

__all__ = ["Backend", "FsspecBackend", "LocalBackend", "open_backend", "Store", "StoredArtifact",
           "VerifyReport", "GcReport", "build_manifest", "gc", "open_store", "verify"]
