"""Writing an artifact's members out as ordinary files (``capture-pipeline checkout``).

Arrays become ``<name>.npy`` (unless the name already ends so), JSON members keep their
name (``.json`` added when there is no extension), encoded files (EXR, PNG, OBJ, WAV,
text) are written byte for byte; ``manifest.json`` is written beside them.
"""

from __future__ import annotations

import json
import os
from pathlib import Path, PurePosixPath

from capture_pipeline.store import StoredArtifact


def member_filename(name: str, entry: dict) -> str:
    kind = entry.get("kind")
    if kind == "array" and not name.endswith(".npy"):
        return name + ".npy"
    if kind == "json" and not PurePosixPath(name).suffix:
        return name + ".json"
    return name


def checkout(view: StoredArtifact, out_dir: str | os.PathLike, include_qa: bool = True) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, e in sorted(view.manifest["members"].items()):
        if not include_qa and name.startswith("qa/"):
            continue
        p = out / member_filename(name, e)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".part")
        tmp.write_bytes(view.store.get_blob(e["digest"]))
        os.replace(tmp, p)
        written.append(p)
    (out / "manifest.json").write_text(json.dumps(view.manifest, indent=2, sort_keys=True) + "\n")
    return written
