"""The DAG runner: plans nodes from the registry and a workspace, runs what is missing.

A node is ``(stage, level, owner)``; its ref is ``<level>/<owner>/<stage>``.  Edges come
from the stages' declared inputs.  For each node the runner computes the action key
``digest(stage, VERSION, canonical config, input artifact ids)``; a hit (whose blobs
are all present) is skipped, a miss becomes one task (or one task per frame chunk for
chunked stages, each with its own action key, so a killed run resumes per chunk).  The
action entry is written last, after the artifact, and refs after that.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from capture_pipeline.engine import registry
from capture_pipeline.engine.artifacts import RawView, hash_raw, merge_results, write_result
from capture_pipeline.errors import ConfigError, PipelineError, StageError
from capture_pipeline.engine.events import EventLog
from capture_pipeline.engine.executors import Executor, SerialExecutor, iter_chunks
from capture_pipeline.store.hashing import digest_json
from capture_pipeline.engine.stage import Input, Inputs, Raw, Stage, config_from_dict, config_to_dict
from capture_pipeline.store import Store, open_store
from capture_pipeline.engine.workspace import Owner, Workspace


@dataclass(frozen=True)
class Node:
    stage: str
    level: str
    owner: str

    @property
    def ref(self) -> str:
        return f"{self.level}/{self.owner}/{self.stage}"


@dataclass(frozen=True)
class Task:
    """What a worker needs to compute one node or one chunk: ids, never arrays."""

    store_url: str
    stage: str
    module: str
    params: dict
    inputs: dict          # slot -> [kind ("raw"|"artifact"), id, location] or None
    key: str              # action key
    chunk: tuple[int, int] | None = None
    force: bool = False


def _provenance(stage: Stage, params: dict, inputs: dict, chunk=None) -> dict:
    p = {"stage": stage.name, "version": stage.version, "params": params,
         "inputs": {k: (v[1] if v else None) for k, v in sorted(inputs.items())}}
    if chunk is not None:
        p["chunk"] = list(chunk)
    return p


def action_key(stage: Stage, params: dict, inputs: dict, chunk=None) -> str:
    return digest_json(_provenance(stage, params, inputs, chunk))


def open_inputs(store: Store, stage: Stage, inputs: dict) -> Inputs:
    out = Inputs()
    for slot, v in inputs.items():
        if v is None:
            out[slot] = None
        elif v[0] == "raw":
            out[slot] = RawView(store, v[1], v[2])
        else:
            out[slot] = store.view(v[1])
    return out


def _deterministic_numerics():
    """BLAS reductions are ordered by the thread count; one BLAS thread in every task makes
    results the same bytes whether a worker process (one thread) or the main process (every
    core) ran it.  OpenCV and torch element-wise work keep their threads."""
    from threadpoolctl import threadpool_limits  # noqa: PLC0415

    return threadpool_limits(limits=1, user_api="blas")


def execute(task: Task) -> tuple[str, dict]:
    """Run one task in whatever process the executor chose; return the artifact id and
    the stage's timings (for the event log; empty on a cache hit)."""
    store = open_store(task.store_url)
    stage = registry.get(task.stage, task.module)
    with store.lock(task.key):
        if not task.force:
            hit = store.lookup_action(task.key)
            if hit:
                return hit, {}
        cfg = config_from_dict(stage.config, task.params, f"stage {stage.name} config")
        inputs = open_inputs(store, stage, task.inputs)
        prov = _provenance(stage, task.params, task.inputs, task.chunk)
        try:
            with _deterministic_numerics():
                if task.chunk is None:
                    result = stage.run(inputs, cfg)  # type: ignore[misc]
                else:
                    result = stage.chunked.run_chunk(inputs, cfg, range(*task.chunk))  # type: ignore[union-attr]
        except PipelineError:
            raise
        except Exception as exc:  # a bug or a numerical failure: say where
            raise StageError(f"stage {stage.name}"
                             f"{' frames %d-%d' % (task.chunk[0], task.chunk[1] - 1) if task.chunk else ''}"
                             f" failed: {type(exc).__name__}: {exc}") from exc
        aid = write_result(store, result, prov)
        store.record_action(task.key, aid)
        return aid, dict(result.timings)


@dataclass
class NodeState:
    node: Node
    status: str                 # done | stale | missing | blocked
    artifact_id: str | None = None
    key: str | None = None
    ref_id: str | None = None


class Runner:
    """Plans and runs the DAG for a workspace (or an ad-hoc, in-memory one)."""

    def __init__(self, ws: Workspace, store: Store | None = None,
                 executor: Executor | None = None, events: EventLog | None = None):
        self.ws = ws
        self.store = store or Store(ws.store_url)
        self.executor = executor or SerialExecutor()
        self.events = events or EventLog(None, progress=False)
        self.stages = registry.all_stages()
        self._avail: dict[tuple[str, str, str], bool] = {}
        self._raw_ids: dict[str, tuple[str, str]] = {}

    # ------------------------------------------------------------ planning
    def owner(self, level: str, oid: str) -> Owner:
        return (self.ws.rigs if level == "rig" else self.ws.subjects)[oid]

    def _slot_owner(self, src: Stage, owner: Owner) -> Owner | None:
        if src.level == owner.level:
            return owner
        if src.level == "rig" and owner.level == "subject":
            return self.ws.rigs.get(owner.rig) if owner.rig else None
        return None  # a rig stage cannot consume a subject stage

    def available(self, name: str, owner: Owner) -> bool:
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
                elif self._choose(inp, owner) is None and not inp.optional:
                    ok = False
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
            else:
                out[inp.name] = self._choose(inp, owner)
        return out

    def plan(self, subjects: list[str] | None = None, until: str | None = None,
             only: str | None = None) -> list[Node]:
        """Nodes to consider, in topological order."""
        for name in (until, only):
            if name is not None and name not in self.stages:
                raise ConfigError(f"unknown stage '{name}'; known stages: {', '.join(sorted(self.stages))}")
        for s in subjects or []:
            if s not in self.ws.subjects:
                raise ConfigError(f"{self.ws.source or 'workspace'}: unknown subject '{s}';"
                                  f" expected one of {sorted(self.ws.subjects)}")
        owners: list[Owner] = []
        sel = subjects or list(self.ws.subjects)
        rigs = list(self.ws.rigs) if not subjects else sorted({self.ws.subjects[s].rig for s in sel if self.ws.subjects[s].rig})
        owners += [self.ws.rigs[r] for r in rigs]
        owners += [self.ws.subjects[s] for s in sel]
        roots = [Node(n, o.level, o.id) for o in owners for n in self.stages
                 if self.available(n, o)]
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

    def check_config(self, nodes: list[Node]) -> None:
        """Every config override valid and every raw path present, before anything runs."""
        src = self.ws.source or "workspace"
        for name in self.ws.stage_overrides:
            if name not in self.stages:
                raise ConfigError(f"{src} [stages.{name}]: unknown stage; known stages: {', '.join(sorted(self.stages))}")
        for o in list(self.ws.rigs.values()) + list(self.ws.subjects.values()):
            for name in o.overrides:
                if name not in self.stages:
                    raise ConfigError(f"{src} [{o.level}s.{o.id}.stages.{name}]: unknown stage")
            for kind, p in o.raws.items():
                if not p.exists():
                    raise ConfigError(f"{src} [{o.level}s.{o.id}].{kind}: path '{p}' does not exist")
        for n in nodes:
            self.params(n)

    # ------------------------------------------------------------ keys
    def raw_id(self, kind: str, path) -> tuple[str, str]:
        k = str(path)
        if k not in self._raw_ids:
            self._raw_ids[k] = hash_raw(self.store, path, kind)
        return self._raw_ids[k]

    def params(self, node: Node) -> dict:
        st = self.stages[node.stage]
        owner = self.owner(node.level, node.owner)
        where = (f"{self.ws.source or 'workspace'} [stages.{node.stage}]")
        return config_to_dict(config_from_dict(st.config, self.ws.overrides_for(owner, node.stage), where))

    def task_inputs(self, node: Node, done: dict[Node, str]) -> dict | None:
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

    # ------------------------------------------------------------ status
    def status(self, subjects: list[str] | None = None) -> list[NodeState]:
        done: dict[Node, str] = {}
        out = []
        for n in self.plan(subjects):
            st = self.stages[n.stage]
            ref_id = self.store.get_ref(n.ref)
            ins = self.task_inputs(n, done)
            if ins is None:
                out.append(NodeState(n, "stale" if ref_id else "missing", ref_id, None, ref_id))
                continue
            key = action_key(st, self.params(n), ins)
            hit = self.store.lookup_action(key)
            if hit:
                done[n] = hit
                out.append(NodeState(n, "done", hit, key, ref_id))
            else:
                out.append(NodeState(n, "stale" if ref_id else "missing", ref_id, key, ref_id))
        return out

    # ------------------------------------------------------------ running
    def run(self, subjects: list[str] | None = None, until: str | None = None,
            only: str | None = None, force: tuple[str, ...] = ()) -> dict[Node, str]:
        for f in force:
            if f not in self.stages:
                raise ConfigError(f"--force {f}: unknown stage; known stages: {', '.join(sorted(self.stages))}")
        nodes = self.plan(subjects, until, only)
        self.check_config(nodes)
        ev = self.events
        ev.emit("run_start", nodes=[n.ref for n in nodes], executor=self.executor.name)
        t0 = time.time()
        done: dict[Node, str] = {}
        if only:  # inputs must already be done
            for n in nodes:
                for slot, d in self.deps(n).items():
                    if isinstance(d, Node):
                        st = self.status_of(d, done)
                        if st is None:
                            raise ConfigError(f"--only {only}: input '{slot}' ({d.ref}) is not done; run it first")
        depth: dict[Node, int] = {}
        for n in nodes:
            ds = [d for d in self.deps(n).values() if isinstance(d, Node) and d in depth]
            depth[n] = 1 + max((depth[d] for d in ds), default=-1)
        try:
            for level in sorted(set(depth.values())):
                self._run_wave([n for n in nodes if depth[n] == level], done, force)
        except BaseException as exc:
            ev.emit("error", message=str(exc), type=type(exc).__name__)
            raise
        finally:
            ev.close()
        ev.emit("run_end", seconds=round(time.time() - t0, 3))
        return done

    def status_of(self, n: Node, done: dict[Node, str]) -> str | None:
        ins = self.task_inputs(n, done)
        if ins is None:
            for d in self.deps(n).values():
                if isinstance(d, Node) and d not in done:
                    aid = self.status_of(d, done)
                    if aid is None:
                        return None
            ins = self.task_inputs(n, done)
        key = action_key(self.stages[n.stage], self.params(n), ins)  # type: ignore[arg-type]
        hit = self.store.lookup_action(key)
        if hit:
            done[n] = hit
        return hit

    def _run_wave(self, nodes: list[Node], done: dict[Node, str], force: tuple[str, ...]) -> None:
        ev = self.events
        tasks: list[Task] = []
        owners: list[tuple[Node, int | None]] = []   # which node (and chunk no.) each task is
        chunked: dict[Node, dict] = {}
        for n in nodes:
            st = self.stages[n.stage]
            ins = self.task_inputs(n, done)
            if ins is None:
                continue  # an upstream node failed or was not selected
            params = self.params(n)
            key = action_key(st, params, ins)
            forced = n.stage in force
            if not forced:
                hit = self.store.lookup_action(key)
                if hit:
                    done[n] = hit
                    self.store.set_ref(n.ref, hit)
                    ev.emit("cache_hit", node=n.ref, artifact=hit)
                    continue
            ev.emit("cache_miss", node=n.ref, key=key)
            ev.emit("stage_start", node=n.ref, stage=st.name, version=st.version)
            if st.chunked is None:
                tasks.append(Task(self.store.url, st.name, st.module, params, ins, key, None, forced))
                owners.append((n, None))
                chunked[n] = {"t0": time.time(), "key": key, "params": params, "ins": ins, "n": 1}
            else:
                cfg = config_from_dict(st.config, params, f"stage {st.name} config")
                inputs = open_inputs(self.store, st, ins)
                nf = int(st.chunked.n_frames(inputs, cfg))
                size = int(getattr(cfg, "chunk_frames", 0) or st.chunked.chunk_frames)
                ranges = list(iter_chunks(nf, size))
                for ci, r in enumerate(ranges):
                    ck = action_key(st, params, ins, (r.start, r.stop))
                    tasks.append(Task(self.store.url, st.name, st.module, params, ins, ck,
                                      (r.start, r.stop), forced))
                    owners.append((n, ci))
                chunked[n] = {"t0": time.time(), "key": key, "params": params, "ins": ins,
                              "n": len(ranges), "ids": [None] * len(ranges), "cfg": cfg,
                              "inputs": inputs}
                ev.start_progress(n.ref, len(ranges))
        if not tasks and not chunked:
            return
        counts: dict[Node, int] = {}
        for i, (aid, timings) in self.executor.map(execute, tasks):
            n, ci = owners[i]
            counts[n] = counts.get(n, 0) + 1
            info = chunked[n]
            if ci is None:
                done[n] = aid
                self._finish(n, aid, info, timings)
            else:
                info["ids"][ci] = aid
                ev.emit("chunk_done", node=n.ref, chunk=list(tasks[i].chunk), artifact=aid,
                        timings=timings)
                ev.advance(n.ref, counts[n], info["n"])
        for n, info in chunked.items():
            if "ids" not in info:
                continue
            st = self.stages[n.stage]
            with self.store.lock(info["key"]):
                chunks = [self.store.view(c) for c in info["ids"]]
                with _deterministic_numerics():
                    final = st.chunked.finalize(info["inputs"], info["cfg"], chunks) if st.chunked.finalize else None  # type: ignore[union-attr]
                prov = _provenance(st, info["params"], info["ins"])
                prov["chunks"] = list(info["ids"])
                aid = merge_results(self.store, info["ids"], final, prov, schema=st.name)
                self.store.record_action(info["key"], aid)
            done[n] = aid
            self._finish(n, aid, info, final.timings if final is not None else {})

    def _finish(self, n: Node, aid: str, info: dict, timings: dict | None = None) -> None:
        self.store.set_ref(n.ref, aid)
        self.events.emit("stage_end", node=n.ref, artifact=aid,
                         seconds=round(time.time() - info["t0"], 3), chunks=info["n"],
                         timings=timings or {})
