"""Helpers for tests of stages: run a stage through a temporary store, fake folders.

``run_stage(name, raws={...}, store=...)`` runs a stage (and what it needs) exactly as
the CLI does; ``DirFolder(path)`` is a RawFolder over a directory for calling a stage's
``run`` directly.
"""

from __future__ import annotations

import os
from pathlib import Path

from capture_pipeline.engine.standalone import run_standalone
from capture_pipeline.errors import InputError
from capture_pipeline.store import Store, StoredArtifact
from capture_pipeline.store.hashing import digest_file


class DirFolder:
    """A ``stage.RawFolder`` reading a directory directly (no store, no hash cache)."""

    def __init__(self, path: str | os.PathLike):
        self.root = Path(path)
        self.location = str(self.root)
        self.id = "dir:" + str(self.root.absolute())
        if self.root.is_file():
            self._files = [self.root.name]
            self.root = self.root.parent
        else:
            self._files = sorted(p.relative_to(self.root).as_posix() for p in self.root.rglob("*")
                                 if p.is_file() and not any(x.startswith(".") for x in p.relative_to(self.root).parts))

    def files(self) -> list[str]:
        return list(self._files)

    def exists(self, rel: str) -> bool:
        return rel in self._files

    def read_bytes(self, rel: str) -> bytes:
        if rel not in self._files:
            raise InputError(f"{self.location}: file '{rel}' is missing")
        return (self.root / rel).read_bytes()

    def digest(self, rel: str) -> str:
        return digest_file(self.root / rel)[0]

    def size(self, rel: str) -> int:
        return (self.root / rel).stat().st_size


def run_stage(name: str, raws: dict, store: Store | str, overrides: dict | None = None,
              force: tuple[str, ...] = ()) -> StoredArtifact:
    """Run stage ``name`` on raw folders ``{kind: path}`` through ``store``; return its artifact."""
    st = store if isinstance(store, Store) else Store(str(store))
    view, _ = run_standalone(name, raws, store=st, overrides=overrides, force=force)
    return view
