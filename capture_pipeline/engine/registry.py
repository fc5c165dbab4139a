"""The one place stages register.

Built-in stages are the modules listed in ``BUILTIN``; importing one calls
:func:`register`.  Modules named in ``$CAPTURE_PIPELINE_STAGES`` (comma-separated) are
imported too: the way to add a site-specific stage without editing this file;
``CAPTURE_PIPELINE_NO_BUILTIN=1`` leaves the built-in ones out (engine tests).  Tests register toy stages of their own (never listed here), and the
runner re-imports a stage's ``module`` in worker processes so every executor sees the
same registry.
"""

from __future__ import annotations

import importlib
import os

from capture_pipeline.errors import ConfigError
from capture_pipeline.engine.stage import Stage

#: Modules whose import registers the stages users see, in DAG order.
BUILTIN: tuple[str, ...] = (
    "stages.ingest",
    "calib.stage",
    "stages.import_rig",
    "stages.import_meshes",
    "stages.texture",
)

_STAGES: dict[str, Stage] = {}
_loaded = False


def register(stage: Stage) -> Stage:
    """Add ``stage``; re-registering the same name from the same module replaces it."""
    old = _STAGES.get(stage.name)
    if old is not None and old.module and stage.module and old.module != stage.module:
        raise ValueError(f"stage '{stage.name}' registered by {old.module} and {stage.module}")
    _STAGES[stage.name] = stage
    return stage


def unregister(name: str) -> None:
    _STAGES.pop(name, None)


def load_builtin() -> None:
    """Import every built-in stage module that exists in this checkout."""
    global _loaded
    if _loaded:
        return
    extra = tuple(m for m in os.environ.get("CAPTURE_PIPELINE_STAGES", "").split(",") if m.strip())
    builtin = () if os.environ.get("CAPTURE_PIPELINE_NO_BUILTIN") == "1" else BUILTIN
    for mod in builtin + extra:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:  # a real missing dependency inside the module
                raise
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
