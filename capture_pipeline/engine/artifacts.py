"""Turning stage Results into stored artifacts, and raw folders into raw artifacts.

Member blobs are written here; the manifest itself is built and written by the store
(:meth:`capture_pipeline.store.Store.put_artifact`).

A raw artifact (schema ``raw/folder``) lists a raw input folder's files by relative
POSIX path with their digests and sizes; the bytes stay where they are (``external``)
and the artifact id depends on content only, so a capture moved to another disk keeps
its id.  Hidden files (names starting with ``.``) are not part of a raw folder.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from capture_pipeline.engine.stage import Metric, Result
from capture_pipeline.errors import InputError
from capture_pipeline.store import Store
from capture_pipeline.store.hashing import canonical_json


def _clean(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def metric_dict(m: Metric) -> dict:
    return {"value": _clean(m.value), "threshold": m.threshold, "compare": m.compare,
            "unit": m.unit, "label": m.label, "headline": m.headline, "ok": m.ok}


def write_result(store: Store, result: Result, provenance: dict) -> str:
    """Store every member blob, then the manifest; return the artifact id."""
    members, qa = store_members(store, result)
    return store.put_artifact(schema=result.schema, schema_version=result.schema_version,
                              attrs=result.attrs, members=members, provenance=provenance, qa=qa)


def store_members(store: Store, result: Result) -> tuple[dict, dict]:
    """Write a Result's member blobs; return its manifest ``members`` and ``qa``."""
    members: dict[str, dict] = {}
    for name, e in result._members.items():
        if e["kind"] == "ref":
            if not store.has_blob(e["digest"], e["size"]):
                raise ValueError(f"member '{name}' refers to blob {e['digest'][:12]} unknown to the store")
            members[name] = {"digest": e["digest"], "size": e["size"], "kind": "ref",
                             "external": not store.has_object(e["digest"])}
            continue
        data = e["data"]
        d = store.put_blob(data)
        entry = {"digest": d, "size": len(data), "kind": e["kind"]}
        for k in ("shape", "dtype", "units", "media_type"):
            if e.get(k):
                entry[k] = e[k]
        members[name] = entry
    qa: dict[str, Any] = {}
    if result.metrics:
        qa["metrics"] = {k: metric_dict(m) for k, m in sorted(result.metrics.items())}
    if result.tables:
        data = canonical_json(result.tables)
        members["qa/tables.json"] = {"digest": store.put_blob(data), "size": len(data), "kind": "json"}
    if result.figures:
        qa["figures"] = {}
        for key, fig in sorted(result.figures.items()):
            name = f"qa/figures/{key}.png"
            members[name] = {"digest": store.put_blob(fig["data"]), "size": len(fig["data"]),
                             "kind": "file", "media_type": "image/png"}
            qa["figures"][key] = {"member": name, "caption": fig["caption"]}
    return members, qa


def merge_results(store: Store, chunk_ids: list[str], final: Result | None, provenance: dict,
                  schema: str) -> str:
    """The artifact of a chunked stage: the chunks' members plus the finalize Result."""
    members: dict[str, dict] = {}
    for cid in chunk_ids:
        m = store.get_manifest(cid)
        for name, e in m["members"].items():
            if name.startswith("qa/"):
                continue  # per-chunk QA stays in the chunk artifacts
            if name in members and members[name]["digest"] != e["digest"]:
                raise ValueError(f"member '{name}' produced by two chunks")
            members[name] = e
    final = final or Result(schema=schema)
    fmembers, qa = store_members(store, final)
    for name, e in fmembers.items():
        if name in members:
            raise ValueError(f"finalize member '{name}' clashes with a chunk member")
        members[name] = e
    return store.put_artifact(schema=final.schema, schema_version=final.schema_version,
                              attrs=final.attrs, members=members, provenance=provenance, qa=qa)


def hash_raw(store: Store, path: str | os.PathLike, what: str) -> tuple[str, str]:
    """Hash a raw folder (or single file) once; return ``(raw artifact id, location)``."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what}: '{p}' does not exist")
    members: dict[str, dict] = {}
    if p.is_file():
        d, size = store.register_external(p)
        members[p.name] = {"digest": d, "size": size, "kind": "file", "external": True}
    else:
        for dirpath, dirs, files in os.walk(p):
            dirs[:] = sorted(x for x in dirs if not x.startswith("."))
            for name in sorted(files):
                if name.startswith("."):
                    continue
                full = Path(dirpath) / name
                rel = full.relative_to(p).as_posix()
                d, size = store.register_external(full)
                members[rel] = {"digest": d, "size": size, "kind": "file", "external": True}
        if not members:
            raise InputError(f"{what}: folder '{p}' is empty")
    aid = store.put_artifact(schema="raw/folder", schema_version=1, attrs={"single_file": p.is_file()},
                             members=members, provenance={"stage": "raw", "kind": what})
    return aid, str(p.absolute())


class RawView:
    """A raw artifact seen as a folder (implements ``stage.RawFolder``)."""

    def __init__(self, store: Store, artifact_id: str, location: str = ""):
        self.store = store
        self.id = artifact_id
        self.manifest = store.get_manifest(artifact_id)
        self.location = location or f"raw:{artifact_id[:12]}"
        self._m = self.manifest["members"]

    def files(self) -> list[str]:
        return sorted(self._m)

    def exists(self, rel: str) -> bool:
        return rel in self._m

    def _e(self, rel: str) -> dict:
        try:
            return self._m[rel]
        except KeyError:
            raise InputError(f"{self.location}: file '{rel}' is missing") from None

    def read_bytes(self, rel: str) -> bytes:
        return self.store.get_blob(self._e(rel)["digest"])

    def digest(self, rel: str) -> str:
        return self._e(rel)["digest"]

    def size(self, rel: str) -> int:
        return int(self._e(rel)["size"])
