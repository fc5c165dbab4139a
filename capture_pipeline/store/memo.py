"""Memo artifacts: bytes a stage derives from content alone, stored once per content key.

A memo (e.g. the texture stage's texel map of a UV layout at a resolution) is built once
and shared by every task, process and subject that asks for the same ``key``.  It is a
proper artifact: a one-member manifest (``format``, ``schema``, ``attrs``, provenance
``{"stage": "memo", "key": key}``) whose action key is the digest of that provenance, so
``verify`` checks it like any cached artifact and ``gc`` keeps it while a live artifact
references its bytes (see :mod:`.gc`).  The runner hands stages a memo built on these
functions (``Inputs.memo``); stages never call them.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.errors import StoreError
from capture_pipeline.store.hashing import digest_json
from capture_pipeline.store.store import Store


@dataclass(frozen=True)
class MemoRecord:
    """A stored memo: its artifact and its one member's blob."""

    key: str
    artifact_id: str
    name: str
    digest: str
    size: int


def _provenance(key: str) -> dict:
    return {"stage": "memo", "key": key}


def memo_action_key(key: str) -> str:
    return digest_json(_provenance(key))


def is_memo(manifest: dict) -> bool:
    return manifest.get("provenance", {}).get("stage") == "memo"


def lookup_memo(store: Store, key: str) -> MemoRecord | None:
    """The memo stored for ``key``, when it is there with its blob intact."""
    aid = store.lookup_action(memo_action_key(key))
    if aid is None:
        return None
    try:
        m = store.get_manifest(aid)
    except StoreError:
        return None
    if not is_memo(m) or len(m["members"]) != 1:
        return None
    (name, e), = m["members"].items()
    return MemoRecord(key, aid, name, e["digest"], int(e["size"]))


def put_memo(store: Store, key: str, data: bytes, *, schema: str, name: str,
             attrs: dict | None = None, media_type: str = "") -> MemoRecord:
    """Store ``data`` as the memo for ``key`` (member ``name``); the action entry last."""
    d = store.put_blob(data)
    entry = {"digest": d, "size": len(data), "kind": "file"}
    if media_type:
        entry["media_type"] = media_type
    aid = store.put_artifact(schema=schema, schema_version=1, attrs=dict(attrs or {}),
                             members={name: entry}, provenance=_provenance(key))
    store.record_action(memo_action_key(key), aid)
    return MemoRecord(key, aid, name, d, len(data))
