"""Gathering what the HTML report shows from the store (the report never recomputes).

A stage's QA lives in its artifact: ``qa.metrics`` in the manifest, tables in the
``qa/tables.json`` member and figures as ``qa/figures/<key>.png`` members.

What the report copies out of the store (tables, figures) is read through the store's
verified read: bytes that do not hash to their digest never reach a page.  A corrupt
manifest or member makes the page "failed" with the one-line error (artifact, member,
both digests) instead of the figure.
"""

from __future__ import annotations

import json

from capture_pipeline.engine.runner import NodeState
from capture_pipeline.errors import CorruptError
from capture_pipeline.store import Store

_REPAIR = "; 'capture-pipeline verify --repair' and a rerun recompute it"


def page_for(store: Store, level: str, owner: str, stage: str, status: str,
             artifact_id: str | None, version: str = "", error: str = ""):
    from capture_pipeline.report.html import Page

    label = f"{level}/{owner}/{stage}"
    if status == "corrupt":  # runner.status: the manifest does not hash to its id
        status, error = "failed", error or f"{label}: the artifact's manifest is corrupt{_REPAIR}"
    page = Page(level=level, owner=owner, stage=stage, status=status,
                artifact_id=artifact_id, version=version, error=error)
    if artifact_id and store.has_blob(artifact_id):
        try:
            m = store.get_manifest(artifact_id)
        except CorruptError as exc:
            page.status, page.error = "failed", f"{label}: {exc}{_REPAIR}"
            return page
        page.schema = m.get("schema", "")
        qa = m.get("qa", {})
        page.metrics = qa.get("metrics", {})
        view = store.view(artifact_id)
        problems = []
        try:
            if "qa/tables.json" in m["members"]:
                page.tables = json.loads(view.read_verified("qa/tables.json", label))
        except CorruptError as exc:
            problems.append(str(exc))
        for key, f in qa.get("figures", {}).items():
            if f["member"] in m["members"]:
                try:
                    page.figures[key] = {"caption": f.get("caption", ""),
                                         "data": view.read_verified(f["member"], label)}
                except CorruptError as exc:
                    problems.append(str(exc))
        if problems:
            page.status = "failed"
            page.error = "; ".join([*([page.error] if page.error else []), *problems]) + _REPAIR
        prov = dict(m.get("provenance", {}))
        prov.pop("chunks", None)
        page.provenance = prov
        page.version = prov.get("version", version)
        page.members = [{"name": k, "size": e.get("size", 0), "kind": e.get("kind", "")}
                        for k, e in sorted(m["members"].items())]
    return page


def pages_from_status(store: Store, states: list[NodeState], versions: dict[str, str]):
    """One page per node.  The scrubbers and players are added by
    :func:`capture_pipeline.report.sequences.add_strips` / ``add_players`` (they draw with
    the maths packages, which the engine's CLI, importing this module, may not reach)."""
    pages = [page_for(store, s.node.level, s.node.owner, s.node.stage, s.status,
                      s.artifact_id, versions.get(s.node.stage, ""), getattr(s, "error", "")) for s in states]
    for p, s in zip(pages, states):
        if s.status == "failed":  # a stage_error in the event log: say where
            p.log = getattr(s, "log", "")
    return pages
