"""``gc``: mark from refs, sweep the rest of a store.

Marking follows each live artifact's members and what produced it (provenance inputs and
chunk artifacts, so reruns stay cache hits).  A memo artifact (:mod:`.memo`) is live
while every member of it is: a stage artifact that references its bytes keeps it, and its
action entry, alive.  Action entries whose artifact is not live are dropped, so that
``gc`` really frees what no name points at; leftover temp files of killed writers go too.

Provenance inputs may be None (an optional input left unset, e.g. the texture stage's
``gt_textures``); they name nothing and are skipped.  A manifest whose bytes no longer hash
to its id still marks whatever it lists (gc errs on the side of keeping).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Iterable

from capture_pipeline.errors import StoreError
from capture_pipeline.store.backend import LocalBackend
from capture_pipeline.store.memo import is_memo
from capture_pipeline.store.store import Store


@dataclass(frozen=True)
class GcReport:
    """What ``gc`` deleted (or, in a dry run, would delete)."""

    objects: int
    bytes: int
    actions: int
    temp_files: int
    dry_run: bool


def mark(store: Store, roots: Iterable[str]) -> set[str]:
    """Digests reachable from artifact ids ``roots``: the manifests, their members, and
    their provenance inputs and chunk artifacts."""
    live: set[str] = set()
    stack = list(roots)
    while stack:
        aid = stack.pop()
        if not isinstance(aid, str) or aid in live:
            continue  # None: an optional input that was not set
        live.add(aid)
        try:
            m = store.get_manifest(aid, verify=False)
        except StoreError:
            continue
        for e in m["members"].values():
            live.add(e["digest"])
        prov = m.get("provenance", {})
        stack.extend(v for v in (prov.get("inputs") or {}).values() if isinstance(v, str))
        stack.extend(v for v in (prov.get("chunks") or []) if isinstance(v, str))
    return live


def gc(store: Store, dry_run: bool = True) -> GcReport:
    """Mark from refs (and the memo artifacts whose bytes they reference), sweep the
    rest; nothing is deleted when ``dry_run``."""
    live = mark(store, store.refs().values())
    actions = list(store.actions())
    for _key, aid in actions:
        if aid in live:
            continue
        try:
            m = store.get_manifest(aid, verify=False)
        except StoreError:
            continue
        if is_memo(m) and all(e["digest"] in live for e in m["members"].values()):
            live.add(aid)
    dead_objects, freed = [], 0
    for d, k in store.objects():
        if d not in live:
            dead_objects.append(d)
            freed += store.backend.size(k) or 0
    dead_actions = [key for key, aid in actions if aid not in live]
    temps = list(store.backend.list_temp()) if isinstance(store.backend, LocalBackend) else []
    if not dry_run:
        for key in dead_actions:
            store.delete_action(key)
        for d in dead_objects:
            store.delete_blob(d)
        for t in temps:
            try:
                os.chmod(t, 0o644)
                t.unlink()
            except FileNotFoundError:
                pass
    return GcReport(len(dead_objects), freed, len(dead_actions), len(temps), dry_run)
