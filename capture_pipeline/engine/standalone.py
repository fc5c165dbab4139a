"""Running one stage directly on folders, without a workspace.

``capture-pipeline calibrate SESSION --out DIR`` and friends build an ad-hoc workspace
(one rig and one subject named ``adhoc``) from the folders given, run the target stage
and what it needs through the same store and cache as a workspace run, and check the
target's members out under ``DIR``.  A second identical call is a cache hit.
"""

from __future__ import annotations

import os
from pathlib import Path

from capture_pipeline.engine.events import EventLog
from capture_pipeline.engine.executors import Executor
from capture_pipeline.engine.plan import Node
from capture_pipeline.engine.runner import Runner
from capture_pipeline.engine.workspace import RIG_RAW_KINDS, Owner, Workspace
from capture_pipeline.errors import ConfigError
from capture_pipeline.store import Store, StoredArtifact

ADHOC = "adhoc"


def default_store_url() -> str:
    """``$CAPTURE_PIPELINE_STORE`` or the user-level ``~/.cache/capture-pipeline/store``."""
    env = os.environ.get("CAPTURE_PIPELINE_STORE")
    if env:
        return env
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return str(base / "capture-pipeline" / "store")


def adhoc_workspace(raws: dict[str, str | os.PathLike], store_url: str,
                    overrides: dict[str, dict] | None = None, root: str | os.PathLike = ".") -> Workspace:
    rig_raws, subj_raws = {}, {}
    for kind, p in raws.items():
        if p is None:
            continue
        path = Path(p)
        if not path.exists():
            raise ConfigError(f"{kind}: path '{path}' does not exist")
        (rig_raws if kind in RIG_RAW_KINDS else subj_raws)[kind] = path.absolute()
    ws = Workspace(root=Path(root).absolute(), store_url=store_url, source="command line",
                   stage_overrides=overrides or {})
    if rig_raws:
        ws.rigs[ADHOC] = Owner("rig", ADHOC, rig_raws)
    if subj_raws:
        ws.subjects[ADHOC] = Owner("subject", ADHOC, subj_raws, rig=ADHOC if rig_raws else None)
    return ws


#: The overrides table holding a command's ``--set`` items as given (``KEY`` or
#: ``STAGE.KEY``), for :func:`resolve_settings` to place once the plan is known.
COMMAND_LINE = ""


def resolve_settings(overrides: dict, stage: str, planned: list[str], stages: dict) -> dict:
    """``overrides`` with its :data:`COMMAND_LINE` table placed into stage tables:
    ``STAGE.KEY`` goes to ``STAGE``, which must be one the command runs (``planned``); a
    plain ``KEY`` to the target ``stage`` when its config has that field, else to the one
    planned stage whose config has it.  Values the command's own options set win."""
    import dataclasses

    out = {k: dict(v) for k, v in overrides.items() if k != COMMAND_LINE}
    runs = ", ".join(planned)
    for key, val in overrides[COMMAND_LINE].items():
        name, _, field = key.rpartition(".")
        if name:
            if name not in stages:
                raise ConfigError(f"--set {key}: unknown stage '{name}'; this command runs {runs}")
            if name not in planned:
                raise ConfigError(f"--set {key}: stage '{name}' does not run under `{stage}` here; "
                                  f"it runs {runs}")
        else:
            fields = lambda s: {f.name for f in dataclasses.fields(stages[s].config)}  # noqa: E731
            if field in fields(stage):
                name = stage
            else:
                has = [s for s in planned if field in fields(s)]
                if len(has) != 1:
                    why = (f"it is a key of several stages it runs ({', '.join(has)}): give STAGE.KEY" if has else
                           f"expected one of {sorted(fields(stage))}, or STAGE.KEY for a stage it runs ({runs})")
                    raise ConfigError(f"--set {key}: '{field}' is not a key of stage {stage}; {why}")
                name = has[0]
        out.setdefault(name, {}).setdefault(field, val)
    return out


def run_standalone(stage: str, raws: dict, *, store: Store | None = None,
                   store_url: str | None = None, overrides: dict | None = None,
                   executor: Executor | None = None, events: EventLog | None = None,
                   force: tuple[str, ...] = ()) -> tuple[StoredArtifact, Runner]:
    """Run ``stage`` (and what it needs) on the given raw folders; return its artifact.
    ``overrides``: ``{stage: {key: value}}``, and the command line's ``--set`` items under
    :data:`COMMAND_LINE` (placed by :func:`resolve_settings`)."""
    url = store.url if store else (store_url or default_store_url())
    ws = adhoc_workspace(raws, url, overrides)
    runner = Runner(ws, store=store, executor=executor, events=events)
    st = runner.stages.get(stage)
    if st is None:
        raise ConfigError(f"unknown stage '{stage}'")
    owner = ws.rigs.get(ADHOC) if st.level == "rig" else ws.subjects.get(ADHOC)
    if owner is None or not runner.available(stage, owner):
        need = [getattr(i, "kind", None) or "/".join(i.sources) for i in st.inputs]
        raise ConfigError(f"stage {stage}: missing inputs; it needs {', '.join(need)}")
    subjects = [ADHOC] if st.level == "subject" else None
    if overrides and COMMAND_LINE in overrides:
        planned = list(dict.fromkeys(n.stage for n in runner.plan(subjects, until=stage)))
        ws.stage_overrides = resolve_settings(overrides, stage, planned, runner.stages)
    done = runner.run(subjects=subjects, until=stage, force=force)
    aid = done[Node(stage, st.level, ADHOC)]
    return runner.store.view(aid), runner
