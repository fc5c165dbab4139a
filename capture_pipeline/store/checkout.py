"""Writing an artifact's members out as ordinary files (``capture-pipeline checkout``).

Arrays become ``<name>.npy`` (unless the name already ends so), JSON members keep their
name (``.json`` added when there is no extension), encoded files (EXR, PNG, OBJ, WAV,
text) are written byte for byte; ``manifest.json`` is written beside them.

Nothing unverified reaches the user's folder: every member is hashed while it streams into
a staging folder beside the output (same filesystem), and files are moved into place only
once every member matched its manifest digest.  A mismatch (or a missing blob) raises
:class:`~capture_pipeline.errors.CorruptError` naming the artifact, the member and both
digests, and the staging folder is removed: the output folder is left as it was.

:func:`repair_artifact` is the store half of ``checkout --repair``: it hashes every member,
deletes the corrupt objects and the action entries that would serve the artifact, so that
the next run of the workspace recomputes it (the CLI then runs the workspace, when given
one, and checks out again).  Refs are kept: ``status`` shows the node as stale until then.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
from pathlib import Path, PurePosixPath

from capture_pipeline.errors import ConfigError, CorruptError, StoreError
from capture_pipeline.store.store import Store, StoredArtifact


def member_filename(name: str, entry: dict) -> str:
    kind = entry.get("kind")
    if kind == "array" and not name.endswith(".npy"):
        return name + ".npy"
    if kind == "json" and not PurePosixPath(name).suffix:
        return name + ".json"
    return name


def _rel(name: str, entry: dict, what: str) -> PurePosixPath:
    rel = PurePosixPath(member_filename(name, entry))
    if rel.is_absolute() or any(p in ("", ".", "..") for p in rel.parts) or rel.name == "manifest.json":
        raise StoreError(f"{what}: the member name cannot be written as a file under the output folder")
    return rel


def checkout(view: StoredArtifact, out_dir: str | os.PathLike, include_qa: bool = True,
             label: str | None = None, exclude: tuple[str, ...] = ()) -> list[Path]:
    """Write the members (verified) and ``manifest.json`` under ``out_dir``; ``label``
    (a ref name) is how errors name the artifact; members named in ``exclude`` are left
    out (the manifest still lists them).  Returns the files written."""
    out = Path(out_dir).absolute()
    if out.exists() and not out.is_dir():
        raise ConfigError(f"checkout: '{out}' exists and is not a folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.checkout-{os.getpid()}-{secrets.token_hex(4)}"
    stage.mkdir()  # beside the output (same filesystem, so the moves are renames)
    try:
        rels = []
        for name, e in sorted(view.manifest["members"].items()):
            if (not include_qa and name.startswith("qa/")) or name in exclude:
                continue
            rel = _rel(name, e, view.what(name, label))
            p = stage / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            with open(p, "wb") as f:
                view.store.copy_verified(e["digest"], f, view.what(name, label), e.get("size"))
            rels.append(rel)
        (stage / "manifest.json").write_text(json.dumps(view.manifest, indent=2, sort_keys=True) + "\n")
        # every member verified: move into place
        if not out.exists():
            os.rename(stage, out)
        else:
            for rel in [*rels, PurePosixPath("manifest.json")]:
                dst = out / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.replace(stage / rel, dst)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return [out / rel for rel in rels]


def corrupt_members(view: StoredArtifact, label: str | None = None) -> list[tuple[str, str]]:
    """``(member, one-line problem)`` for every member whose bytes are corrupt or gone."""
    bad = []
    for name, e in sorted(view.manifest["members"].items()):
        try:
            view.store.copy_verified(e["digest"], None, view.what(name, label), e.get("size"))
        except CorruptError as exc:
            bad.append((name, str(exc)))
    return bad


def repair_artifact(store: Store, artifact_id: str, label: str | None = None) -> list[str]:
    """Delete what makes the artifact unservable so that the next run recomputes it: its
    corrupt member objects (or its corrupt manifest), and every action entry naming an
    artifact that now lacks a member.  Returns one line per deletion."""
    lines = []
    who = f"{label} ({artifact_id[:12]})" if label and label != artifact_id else artifact_id[:12]
    try:
        view = store.view(artifact_id)
    except CorruptError:
        store.delete_blob(artifact_id)
        lines.append(f"deleted the corrupt manifest of artifact {who}")
        doomed = {artifact_id}
    else:
        doomed = set()
        for name, _problem in corrupt_members(view, label):
            d = view.manifest["members"][name]["digest"]
            if store.has_object(d):
                store.delete_blob(d)
                lines.append(f"deleted the corrupt blob of artifact {who} member '{name}' ({d[:16]})")
            doomed.add(d)
    if not doomed:
        return lines
    for key, aid in list(store.actions()):
        if aid in doomed or not store.intact(aid):
            store.delete_action(key)
            lines.append(f"deleted action entry {key[:16]} (artifact {aid[:12]}): the next run recomputes it")
    return lines
