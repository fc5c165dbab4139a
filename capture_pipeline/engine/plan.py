"""Planning the DAG: nodes, edges, action keys and validation, before anything runs.

A node is ``(stage, level, owner)``; its ref is ``<level>/<owner>/<stage>``.  Edges come
from the stages' declared inputs: ``Raw(kind)`` slots from the owner's raw folders,
``Input(name, sources)`` slots from the first source stage that can run for that
rig/subject (a subject-level stage naming a rig-level one gets its rig's node).  A
node's action key is ``digest(stage, VERSION, canonical config, input artifact ids)``
(plus ``[start, stop]`` for a chunk); :class:`Planner` computes them, hashing raw
folders once per run, and checks every override and raw path up front.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from capture_pipeline.engine.artifacts import hash_raw
from capture_pipeline.engine.stage import Input, Raw, Stage, config_from_dict, config_to_dict
from capture_pipeline.engine.workspace import Owner, Workspace
from capture_pipeline.errors import ConfigError
from capture_pipeline.store import Store
from capture_pipeline.store.hashing import digest_json


@dataclass(frozen=True)
class Node:
    stage: str
    level: str
    owner: str

    @property
    def ref(self) -> str:
        return f"{self.level}/{self.owner}/{self.stage}"


def provenance(stage: Stage, params: dict, inputs: dict, chunk=None) -> dict:
    """What an artifact records of how it was made (and what its action key hashes)."""
    p = {"stage": stage.name, "version": stage.version, "params": params,
         "inputs": {k: (v[1] if v else None) for k, v in sorted(inputs.items())}}
    if chunk is not None:
        p["chunk"] = list(chunk)
    return p


def action_key(stage: Stage, params: dict, inputs: dict, chunk=None) -> str:
    return digest_json(provenance(stage, params, inputs, chunk))


class Planner:
    """Nodes, edges and keys of a workspace's DAG over the registered ``stages``."""

    def __init__(self, ws: Workspace, stages: dict[str, Stage], store: Store):
        self.ws = ws
        self.stages = stages
        self.store = store
        self._avail: dict[tuple[str, str, str], bool] = {}
        self._raw_ids: dict[str, tuple[str, str]] = {}

    # ------------------------------------------------------------ edges
    def owner(self, level: str, oid: str) -> Owner:
        if level == "dataset":
            return self.ws.dataset
        return (self.ws.rigs if level == "rig" else self.ws.subjects)[oid]

    def dataset_subjects(self, st: Stage) -> list[str]:
        """The subjects a dataset-level stage gathers: those (sorted) for which every
        required ``per_subject`` slot has a source that can run."""
        out = []
        for sid in sorted(self.ws.subjects):
            o = self.ws.subjects[sid]
            if all(inp.optional or self._choose(inp, o) is not None for inp in st.inputs
                   if isinstance(inp, Input) and inp.per_subject):
                out.append(sid)
        return out

    def _slot_owner(self, src: Stage, owner: Owner) -> Owner | None:
        if src.level == owner.level:
            return owner
        if src.level == "rig" and owner.level == "subject":
            return self.ws.rigs.get(owner.rig) if owner.rig else None
        return None  # a rig stage cannot consume a subject stage (nor a subject a dataset's)

    def available(self, name: str, owner: Owner) -> bool:
        """Whether stage ``name`` can run for ``owner`` (its required inputs exist)."""
        k = (name, owner.level, owner.id)
        if k in self._avail:
            return self._avail[k]
        self._avail[k] = False  # cycle guard
        st = self.stages.get(name)
        ok = st is not None and st.level == owner.level
        if ok:
            for inp in st.inputs:
                if isinstance(inp, Raw):
                    if inp.kind not in owner.raws and not inp.optional:
                        ok = False
                elif inp.per_subject:
                    continue
                elif self._choose(inp, owner) is None and not inp.optional:
                    ok = False
            if ok and any(isinstance(i, Input) and i.per_subject for i in st.inputs):
                ok = bool(self.dataset_subjects(st))
        self._avail[k] = ok
        return ok

    def _choose(self, inp: Input, owner: Owner) -> Node | None:
        for src in inp.sources:
            st = self.stages.get(src)
            if st is None:
                continue
            so = self._slot_owner(st, owner)
            if so is not None and self.available(src, so):
                return Node(src, so.level, so.id)
        return None

    def deps(self, node: Node) -> dict[str, Any]:
        """slot -> Node | ("raw", kind, path) | None."""
        st = self.stages[node.stage]
        owner = self.owner(node.level, node.owner)
        out: dict[str, Any] = {}
        for inp in st.inputs:
            if isinstance(inp, Raw):
                out[inp.name] = ("raw", inp.kind, owner.raws[inp.kind]) if inp.kind in owner.raws else None
            elif inp.per_subject:
                for sid in self.dataset_subjects(st):
                    out[f"{inp.name}/{sid}"] = self._choose(inp, self.ws.subjects[sid])
            else:
                out[inp.name] = self._choose(inp, owner)
        return out

    def plan(self, subjects: list[str] | None = None, until: str | None = None,
             only: str | None = None, datasets: bool = False) -> list[Node]:
        """Nodes to consider, in topological order.  Dataset-level stages (every subject
        together: the export) are planned only when named (``until`` / ``only``) or asked
        for (``datasets``, e.g. for ``status``): a plain run builds subjects, and one
        subject's change never makes a run rebuild the dataset's package."""
        for name in (until, only):
            if name is not None and name not in self.stages:
                raise ConfigError(f"unknown stage '{name}'; known stages: {', '.join(sorted(self.stages))}")
        for s in subjects or []:
            if s not in self.ws.subjects:
                raise ConfigError(f"{self.ws.source or 'workspace'}: unknown subject '{s}';"
                                  f" expected one of {sorted(self.ws.subjects)}")
        owners: list[Owner] = []
        sel = subjects or list(self.ws.subjects)
        rigs = (list(self.ws.rigs) if not subjects else
                sorted({self.ws.subjects[s].rig for s in sel if self.ws.subjects[s].rig}))
        owners += [self.ws.rigs[r] for r in rigs]
        owners += [self.ws.subjects[s] for s in sel]
        named_dataset = any(n in self.stages and self.stages[n].level == "dataset" for n in (until, only))
        if named_dataset or (datasets and not subjects):
            owners.append(self.ws.dataset)
        roots = [Node(n, o.level, o.id) for o in owners for n in self.stages
                 if self.available(n, o)]
        named = {until, only} - {None}
        roots = [r for r in roots if r.stage in named or not any(
            self.available(y, self.owner(r.level, r.owner)) for y in self.stages[r.stage].yields_to)]
        if only:
            roots = [r for r in roots if r.stage == only]
            if not roots:
                raise ConfigError(f"--only {only}: this stage cannot run for the selected rigs/subjects"
                                  f" (its inputs are not configured)")
            return roots
        seen: dict[Node, None] = {}

        def visit(n: Node) -> None:
            if n in seen:
                return
            for d in self.deps(n).values():
                if isinstance(d, Node):
                    visit(d)
            seen[n] = None

        if until:
            targets = [r for r in roots if r.stage == until]
            if not targets:
                raise ConfigError(f"--until {until}: this stage cannot run for the selected rigs/subjects")
        else:
            targets = roots
        for t in targets:
            visit(t)
        return list(seen)

    def depths(self, nodes: list[Node]) -> dict[Node, int]:
        """Each node's wave: 0 for nodes with no input among ``nodes``, else one more
        than its deepest input (``nodes`` in topological order)."""
        depth: dict[Node, int] = {}
        for n in nodes:
            ds = [d for d in self.deps(n).values() if isinstance(d, Node) and d in depth]
            depth[n] = 1 + max((depth[d] for d in ds), default=-1)
        return depth

    # ------------------------------------------------------------ validation
    def check_config(self, nodes: list[Node]) -> None:
        """Every config override valid and every raw path present, before anything runs."""
        src = self.ws.source or "workspace"
        for name in self.ws.stage_overrides:
            if name not in self.stages:
                raise ConfigError(f"{src} [stages.{name}]: unknown stage '{name}';"
                                  f" known stages: {', '.join(sorted(self.stages))}")
        for o in list(self.ws.rigs.values()) + list(self.ws.subjects.values()) + [self.ws.dataset]:
            for name in o.overrides:
                if name not in self.stages:
                    raise ConfigError(f"{src} [{o.level}s.{o.id}.stages.{name}]: unknown stage '{name}';"
                                      f" known stages: {', '.join(sorted(self.stages))}")
            for kind, p in o.raws.items():
                if not p.exists():
                    table = "dataset" if o.level == "dataset" else f"{o.level}s.{o.id}"
                    raise ConfigError(f"{src} [{table}].{kind}: path '{p}' does not exist")
        for n in nodes:
            self.params(n)

    def check_force(self, force: tuple[str, ...]) -> None:
        for f in force:
            if f not in self.stages:
                raise ConfigError(f"--force {f}: unknown stage; known stages: {', '.join(sorted(self.stages))}")

    # ------------------------------------------------------------ keys
    def raw_id(self, kind: str, path) -> tuple[str, str]:
        k = str(path)
        if k not in self._raw_ids:
            self._raw_ids[k] = hash_raw(self.store, path, kind)
        return self._raw_ids[k]

    def params(self, node: Node) -> dict:
        st = self.stages[node.stage]
        owner = self.owner(node.level, node.owner)
        where = f"{self.ws.source or 'workspace'} [stages.{node.stage}]"
        return config_to_dict(config_from_dict(st.config, self.ws.overrides_for(owner, node.stage), where))

    def task_inputs(self, node: Node, done: dict[Node, str]) -> dict | None:
        """slot -> ``[kind ("raw"|"artifact"), id, location]`` or None; None when an
        input node is not in ``done`` yet."""
        ins: dict[str, Any] = {}
        for slot, d in self.deps(node).items():
            if d is None:
                ins[slot] = None
            elif isinstance(d, Node):
                if d not in done:
                    return None
                ins[slot] = ["artifact", done[d], d.ref]
            else:
                rid, loc = self.raw_id(d[1], d[2])
                ins[slot] = ["raw", rid, loc]
        return ins

    def key(self, node: Node, ins: dict) -> str:
        return action_key(self.stages[node.stage], self.params(node), ins)
