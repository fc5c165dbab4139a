"""``verify``: re-hashing a store's objects and checking what its action entries name.

Content corruption (an object whose bytes no longer hash to its name), missing members
of cached artifacts, and raw files changed since they were hashed.  The CLI's
``verify --repair`` deletes corrupt objects so that the next run recomputes what needed
them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from capture_pipeline.errors import StoreError
from capture_pipeline.store.hashing import digest_bytes
from capture_pipeline.store.store import Store


@dataclass
class VerifyReport:
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)
    changed_raw: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.missing or self.corrupt or self.changed_raw)


def verify(store: Store, sample: int | None = None, seed: int = 0) -> VerifyReport:
    """Re-hash objects (all, or a seeded sample of ``sample``), check that every action
    entry's artifact has all its members, and that referenced raw files are unchanged."""
    rep = VerifyReport()
    objects = sorted(store.objects())
    if sample is not None and sample < len(objects):
        rng = np.random.default_rng(seed)
        objects = [objects[i] for i in sorted(rng.choice(len(objects), size=sample, replace=False))]
    for d, k in objects:
        rep.checked += 1
        try:
            data = store.backend.read(k)
        except FileNotFoundError:
            rep.missing.append(d)
            continue
        if digest_bytes(data) != d:
            rep.corrupt.append(d)
    for _key, aid in store.actions():
        try:
            m = store.get_manifest(aid)
        except StoreError:
            rep.missing.append(aid)
            continue
        for e in m["members"].values():
            if not store.has_blob(e["digest"]):
                rep.missing.append(e["digest"])
            elif e.get("external"):
                x = store.external(e["digest"])
                if x and store.hash_cache.lookup(x["path"]) != e["digest"]:
                    rep.changed_raw.append(x["path"])
    rep.missing = sorted(set(rep.missing))
    rep.changed_raw = sorted(set(rep.changed_raw))
    return rep
