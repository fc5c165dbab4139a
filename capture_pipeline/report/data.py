"""Gathering what the HTML report shows from the store (the report never recomputes).

A stage's QA lives in its artifact: ``qa.metrics`` in the manifest, tables in the
``qa/tables.json`` member and figures as ``qa/figures/<key>.png`` members.
"""

from __future__ import annotations

import json

from capture_pipeline.engine.runner import NodeState
from capture_pipeline.store import Store


def page_for(store: Store, level: str, owner: str, stage: str, status: str,
             artifact_id: str | None, version: str = "", error: str = ""):
    from capture_pipeline.report.html import Page

    page = Page(level=level, owner=owner, stage=stage, status=status,
                artifact_id=artifact_id, version=version, error=error)
    if artifact_id and store.has_blob(artifact_id):
        m = store.get_manifest(artifact_id)
        page.schema = m.get("schema", "")
        qa = m.get("qa", {})
        page.metrics = qa.get("metrics", {})
        if "qa/tables.json" in m["members"]:
            page.tables = json.loads(store.get_blob(m["members"]["qa/tables.json"]["digest"]))
        for key, f in qa.get("figures", {}).items():
            e = m["members"].get(f["member"])
            if e:
                page.figures[key] = {"caption": f.get("caption", ""), "data": store.get_blob(e["digest"])}
        prov = dict(m.get("provenance", {}))
        prov.pop("chunks", None)
        page.provenance = prov
        page.version = prov.get("version", version)
        page.members = [{"name": k, "size": e.get("size", 0), "kind": e.get("kind", "")}
                        for k, e in sorted(m["members"].items())]
    return page


def pages_from_status(store: Store, states: list[NodeState], versions: dict[str, str]):
    return [page_for(store, s.node.level, s.node.owner, s.node.stage, s.status,
                     s.artifact_id, versions.get(s.node.stage, "")) for s in states]
