"""The one place stages register.

Built-in stages are the modules listed in ``BUILTIN``; importing one calls
:func:`register`.  A site adds stages of its own without editing this file in either of
two ways: an installed distribution declaring modules in the ``capture_pipeline.stages``
entry-point group (``[project.entry-points."capture_pipeline.stages"] mine =
"my_site.stages.mine"``; each entry point's module is imported, and a callable it names
is called), or ``$CAPTURE_PIPELINE_STAGES`` (comma-separated module names).
``CAPTURE_PIPELINE_NO_BUILTIN=1`` leaves the built-in ones out (engine tests).  Tests
register toy stages of their own (never listed here), and the runner re-imports a
stage's ``module`` in worker processes so every executor sees the same registry;
:func:`isolated` gives a test an empty registry and puts the real one back after.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.metadata
import os
from typing import Iterator

from capture_pipeline.engine.stage import Stage
from capture_pipeline.errors import ConfigError

#: Modules whose import registers the stages users see, in DAG order.
BUILTIN: tuple[str, ...] = (
    "stages.ingest",
    "calib.stage",
    "stages.import_rig",
    "stages.import_meshes",
    "stages.track",
    "stages.texture",
    "stages.blend",
    "stages.align",
    "stages.export",
)

#: The entry-point group through which installed distributions add stages.
ENTRY_POINT_GROUP = "capture_pipeline.stages"

_STAGES: dict[str, Stage] = {}
_loaded = False


def register(stage: Stage) -> Stage:
    """Add ``stage``; re-registering the same name from the same module replaces it."""
    old = _STAGES.get(stage.name)
    if old is not None and old.module and stage.module and old.module != stage.module:
        raise ValueError(f"stage '{stage.name}' registered by {old.module} and {stage.module}")
    _STAGES[stage.name] = stage
    return stage


def _load_entry_points() -> None:
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            obj = ep.load()
        except ImportError as exc:
            raise ConfigError(f"entry point '{ep.name}' ({ep.value}) of group {ENTRY_POINT_GROUP}:"
                              f" cannot be imported: {exc}") from exc
        if callable(obj):
            obj()


def load_builtin() -> None:
    """Import every built-in stage module that exists in this checkout, then the site's
    (entry points, ``$CAPTURE_PIPELINE_STAGES``)."""
    global _loaded
    if _loaded:
        return
    extra = tuple(m.strip() for m in os.environ.get("CAPTURE_PIPELINE_STAGES", "").split(",") if m.strip())
    builtin = () if os.environ.get("CAPTURE_PIPELINE_NO_BUILTIN") == "1" else BUILTIN
    for mod in builtin + extra:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:  # a real missing dependency inside the module
                raise
    _load_entry_points()
    _loaded = True


def get(name: str, module: str | None = None) -> Stage:
    if name not in _STAGES and module:
        importlib.import_module(module)
    if name not in _STAGES:
        load_builtin()
    if name not in _STAGES:
        raise ConfigError(f"unknown stage '{name}'; known stages: {', '.join(sorted(_STAGES)) or 'none'}")
    return _STAGES[name]


def all_stages() -> dict[str, Stage]:
    load_builtin()
    return dict(_STAGES)


@contextlib.contextmanager
def isolated() -> Iterator[None]:
    """An empty registry that loads nothing by itself (tests register toy stages in it);
    the registry as it was afterwards."""
    global _loaded
    saved, saved_loaded = dict(_STAGES), _loaded
    _STAGES.clear()
    _loaded = True
    try:
        yield
    finally:
        _STAGES.clear()
        _STAGES.update(saved)
        _loaded = saved_loaded
