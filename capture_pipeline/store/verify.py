"""``verify``: re-hashing a store's objects and checking what its action entries name.

Content corruption (an object whose bytes no longer hash to its name), missing members
of cached artifacts, and raw files changed since they were hashed.  Every problem names
the artifacts and members that need the object (a ref name where one points at the
artifact), so that a user knows what a rerun will recompute.  An object is counted once:
a manifest that is corrupt is "corrupt", not also "missing".

:func:`repair` (``verify --repair``) deletes corrupt objects and the action entries that
would serve an artifact lacking a member (or built from a raw file that changed), so the
next run recomputes exactly those, and says what it deleted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from capture_pipeline.errors import StoreError
from capture_pipeline.store.store import Store


@dataclass(frozen=True)
class Problem:
    """One bad object: ``kind`` is ``corrupt``, ``missing`` or ``changed_raw``; ``owners``
    says which artifact and member need it (``subject/s1/texture (ab12cd34ef56) member
    'textures/000003.exr'``); ``path`` is the raw file of a ``changed_raw``."""

    kind: str
    digest: str
    owners: tuple[str, ...] = ()
    path: str = ""

    def line(self) -> str:
        """One line for the CLI: what is wrong and who needs it."""
        what = {"corrupt": "corrupt", "missing": "missing", "changed_raw": "changed raw file"}[self.kind]
        subject = f"{self.path} (blob {self.digest[:16]})" if self.path else f"blob {self.digest[:16]}"
        who = "; ".join(self.owners) if self.owners else "not part of any artifact a ref or action entry names"
        return f"{what} {subject}: {who}"


@dataclass
class VerifyReport:
    checked: int = 0
    problems: list[Problem] = field(default_factory=list)

    def _of(self, kind: str) -> list[Problem]:
        return [p for p in self.problems if p.kind == kind]

    @property
    def missing(self) -> list[str]:
        return sorted(p.digest for p in self._of("missing"))

    @property
    def corrupt(self) -> list[str]:
        return sorted(p.digest for p in self._of("corrupt"))

    @property
    def changed_raw(self) -> list[str]:
        return sorted({p.path for p in self._of("changed_raw")})

    @property
    def ok(self) -> bool:
        return not self.problems


def _label(refs_of: dict[str, str], aid: str, m: dict | None, parent: str | None) -> str:
    """How a problem names an artifact: its ref, the ref of the artifact it is a chunk of,
    a memo's key, or its stage and id."""
    prov = (m or {}).get("provenance", {})
    if aid in refs_of:
        return f"{refs_of[aid]} ({aid[:12]})"
    if parent and "chunk" in prov:
        a, b = prov["chunk"]
        return f"{parent} chunk frames {a}-{b - 1} ({aid[:12]})"
    if prov.get("stage") == "memo":
        return f"memo '{prov.get('key', '')}' ({aid[:12]})"
    if prov.get("stage") == "raw":
        return f"raw {prov.get('kind', '')} folder ({aid[:12]})"
    if prov.get("stage"):
        return f"{prov['stage']} artifact {aid[:12]}"
    return f"artifact {aid[:12]}"


def _refs_of(store: Store) -> dict[str, str]:
    refs_of: dict[str, str] = {}
    for name, aid in store.refs().items():
        refs_of.setdefault(aid, name)
    return refs_of


def owners(store: Store) -> dict[str, list[str]]:
    """digest -> ``"<artifact> member '<name>'"`` (and ``"<artifact> manifest"``) for every
    artifact a ref or an action entry names, their chunk artifacts and their inputs."""
    refs_of = _refs_of(store)
    out: dict[str, list[str]] = {}
    seen: set[str] = set()
    # refs first, so that a chunk artifact is named after the artifact it is a chunk of
    for root in [*refs_of, *(a for _k, a in store.actions())]:
        stack: list[tuple[str | None, str | None]] = [(root, None)]
        while stack:
            aid, parent = stack.pop()
            if not isinstance(aid, str) or aid in seen:
                continue  # None: an optional input left unset
            seen.add(aid)
            try:
                m = store.get_manifest(aid)
            except StoreError:
                m = None
            label = _label(refs_of, aid, m, parent)
            out.setdefault(aid, []).append(f"{label} manifest")
            if m is None:
                continue
            for name, e in sorted(m["members"].items()):
                out.setdefault(e["digest"], []).append(f"{label} member '{name}'")
            prov = m.get("provenance", {})
            stack.extend((c, refs_of.get(aid, label)) for c in prov.get("chunks") or [])
            stack.extend((i, None) for i in (prov.get("inputs") or {}).values())
    return out


def verify(store: Store, sample: int | None = None, seed: int = 0) -> VerifyReport:
    """Re-hash objects (all, or a seeded sample of ``sample``), check that every action
    entry's artifact has all its members, and that referenced raw files are unchanged."""
    rep = VerifyReport()
    objects = sorted(store.objects())
    if sample is not None and sample < len(objects):
        rng = np.random.default_rng(seed)
        objects = [objects[i] for i in sorted(rng.choice(len(objects), size=sample, replace=False))]
    found: dict[str, tuple[str, str]] = {}   # digest -> (kind, raw path)
    for d, _k in objects:
        rep.checked += 1
        actual = store.object_digest(d)  # streamed (memory-mapped on local disk)
        if actual is None:
            found.setdefault(d, ("missing", ""))  # deleted while we listed
        elif actual != d:
            found[d] = ("corrupt", "")
    for _key, aid in store.actions():
        if aid in found:
            continue  # counted once, as what the object itself is
        if not store.has_object(aid):
            found[aid] = ("missing", "")
            continue
        try:
            m = store.get_manifest(aid)
        except StoreError:  # there but unreadable (not re-hashed above when sampling)
            found[aid] = ("corrupt", "")
            continue
        for e in m["members"].values():
            d = e["digest"]
            if d in found:
                continue
            if not store.has_blob(d):
                found[d] = ("missing", "")
            elif store.has_object(d):
                if not store.has_blob(d, e.get("size")):
                    found[d] = ("corrupt", "")   # wrong size (not re-hashed above when sampling)
            else:  # a raw file, referenced where it lies
                x = store.external(d)
                if x and store.hash_cache.lookup(x["path"]) != d:
                    found[d] = ("changed_raw", x["path"])
    if found:
        who = owners(store)
        rep.problems = [Problem(kind, d, tuple(who.get(d, ())), path) for d, (kind, path) in sorted(found.items())]
    return rep


@dataclass
class RepairReport:
    """What :func:`repair` deleted (one line each) and what it could not."""

    deleted: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed


def repair(store: Store, rep: VerifyReport) -> RepairReport:
    """Delete ``rep``'s corrupt objects, then every action entry whose artifact lacks a
    member (or was built from a changed raw file): the next run recomputes those."""
    out = RepairReport()
    for p in rep.problems:
        if p.kind != "corrupt" or not store.has_object(p.digest):
            continue
        try:
            store.delete_blob(p.digest)
        except OSError as exc:
            out.failed.append(f"could not delete corrupt blob {p.digest[:16]}: {exc}")
            continue
        out.deleted.append(f"deleted corrupt blob {p.digest[:16]} ("
                           f"{'; '.join(p.owners) or 'not part of any artifact'})")
    changed = {p.digest for p in rep.problems if p.kind == "changed_raw"}
    refs_of = _refs_of(store)
    for key, aid in list(store.actions()):
        why = None
        if not store.intact(aid):
            why = "lacks a member"
        elif changed:
            m = store.get_manifest(aid)
            if any(e["digest"] in changed for e in m["members"].values()):
                why = "was built from a raw file that changed"
        if why is None:
            continue
        try:
            store.delete_action(key)
        except OSError as exc:
            out.failed.append(f"could not delete action entry {key[:16]} (artifact {aid[:12]}): {exc}")
            continue
        who = f"{refs_of[aid]} ({aid[:12]})" if aid in refs_of else aid[:12]
        out.deleted.append(f"deleted action entry {key[:16]}: artifact {who} {why}; the next run recomputes it")
    return out
