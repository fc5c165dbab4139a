"""Running the planned DAG: waves of nodes, tasks, chunk fan-out, status.

:class:`Runner` takes the nodes :class:`~capture_pipeline.engine.plan.Planner` gives and
runs them in waves of nodes whose inputs are done.  A node whose action key hits (all
blobs present) is skipped; a miss becomes one task (or one task per frame chunk for
chunked stages, each with its own action key, so a killed run resumes per chunk, then
``finalize`` here).  Tasks carry only ids, config JSON and chunk ranges: :func:`execute`
opens the store in whatever process runs it.  The action entry is written last, after
the artifact, and refs after that.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from capture_pipeline.engine import registry
from capture_pipeline.engine.artifacts import RawView, merge_results, write_result
from capture_pipeline.engine.events import EventLog
from capture_pipeline.engine.executors import Executor, SerialExecutor, iter_chunks
from capture_pipeline.engine.memo import StoreMemo
from capture_pipeline.engine.plan import Node, Planner, action_key, provenance
from capture_pipeline.engine.stage import Inputs, config_from_dict
from capture_pipeline.engine.workspace import Owner, Workspace
from capture_pipeline.errors import ConfigError, PipelineError, StageError
from capture_pipeline.store import Store, open_store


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


def open_inputs(store: Store, inputs: dict) -> Inputs:
    """A task's input slots as views, with the store's memo."""
    out = Inputs()
    for slot, v in inputs.items():
        if v is None:
            out[slot] = None
        elif v[0] == "raw":
            out[slot] = RawView(store, v[1], v[2])
        else:
            out[slot] = store.view(v[1])
    out.memo = StoreMemo(store)
    return out


def _deterministic_numerics():
    """BLAS reductions are ordered by the thread count; one BLAS thread in every task makes
    results the same bytes whether a worker process (one thread) or the main process (every
    core) ran it.  OpenCV and torch element-wise work keep their threads."""
    from threadpoolctl import threadpool_limits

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
        inputs = open_inputs(store, task.inputs)
        prov = provenance(stage, task.params, task.inputs, task.chunk)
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
    status: str                 # done | stale | missing
    artifact_id: str | None = None
    key: str | None = None
    ref_id: str | None = None


@dataclass
class _Running:
    """A node of the current wave that missed the cache: its key, config and inputs, and
    (chunked stages) the chunk artifact ids as they arrive."""

    node: Node
    key: str
    params: dict
    ins: dict
    t0: float
    n_tasks: int = 1
    chunk_ids: list[str | None] | None = None   # chunked stages only
    config: Any = None                          # chunked: for finalize
    inputs: Inputs | None = None                # chunked: for finalize


class Runner:
    """Plans and runs the DAG for a workspace (or an ad-hoc, in-memory one)."""

    def __init__(self, ws: Workspace, store: Store | None = None,
                 executor: Executor | None = None, events: EventLog | None = None):
        self.ws = ws
        self.store = store or Store(ws.store_url)
        self.executor = executor or SerialExecutor()
        self.events = events or EventLog(None, progress=False)
        self.stages = registry.all_stages()
        self.planner = Planner(ws, self.stages, self.store)

    def available(self, name: str, owner: Owner) -> bool:
        return self.planner.available(name, owner)

    def plan(self, subjects: list[str] | None = None, until: str | None = None,
             only: str | None = None) -> list[Node]:
        return self.planner.plan(subjects, until, only)

    # ------------------------------------------------------------ status
    def status(self, subjects: list[str] | None = None) -> list[NodeState]:
        pl = self.planner
        done: dict[Node, str] = {}
        out = []
        for n in pl.plan(subjects):
            ref_id = self.store.get_ref(n.ref)
            ins = pl.task_inputs(n, done)
            if ins is None:
                out.append(NodeState(n, "stale" if ref_id else "missing", ref_id, None, ref_id))
                continue
            key = pl.key(n, ins)
            hit = self.store.lookup_action(key)
            if hit:
                done[n] = hit
                out.append(NodeState(n, "done", hit, key, ref_id))
            else:
                out.append(NodeState(n, "stale" if ref_id else "missing", ref_id, key, ref_id))
        return out

    def _status_of(self, n: Node, done: dict[Node, str]) -> str | None:
        """The cached artifact of ``n`` (and of its inputs, recorded in ``done``), or None."""
        pl = self.planner
        if pl.task_inputs(n, done) is None:
            for d in pl.deps(n).values():
                if isinstance(d, Node) and d not in done and self._status_of(d, done) is None:
                    return None
        hit = self.store.lookup_action(pl.key(n, pl.task_inputs(n, done)))  # type: ignore[arg-type]
        if hit:
            done[n] = hit
        return hit

    # ------------------------------------------------------------ running
    def run(self, subjects: list[str] | None = None, until: str | None = None,
            only: str | None = None, force: tuple[str, ...] = ()) -> dict[Node, str]:
        pl = self.planner
        pl.check_force(force)
        nodes = pl.plan(subjects, until, only)
        pl.check_config(nodes)
        ev = self.events
        ev.emit("run_start", nodes=[n.ref for n in nodes], executor=self.executor.name)
        t0 = time.time()
        done: dict[Node, str] = {}
        if only:  # inputs must already be done
            for n in nodes:
                for slot, d in pl.deps(n).items():
                    if isinstance(d, Node) and self._status_of(d, done) is None:
                        raise ConfigError(f"--only {only}: input '{slot}' ({d.ref}) is not done; run it first")
        depth = pl.depths(nodes)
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

    def _run_wave(self, nodes: list[Node], done: dict[Node, str], force: tuple[str, ...]) -> None:
        ev, pl = self.events, self.planner
        tasks: list[Task] = []
        owners: list[tuple[Node, int | None]] = []   # which node (and chunk no.) each task is
        running: dict[Node, _Running] = {}
        for n in nodes:
            st = self.stages[n.stage]
            ins = pl.task_inputs(n, done)
            if ins is None:
                continue  # an upstream node failed or was not selected
            params = pl.params(n)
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
                running[n] = _Running(n, key, params, ins, time.time())
            else:
                cfg = config_from_dict(st.config, params, f"stage {st.name} config")
                inputs = open_inputs(self.store, ins)
                nf = int(st.chunked.n_frames(inputs, cfg))
                size = int(getattr(cfg, "chunk_frames", 0) or st.chunked.chunk_frames)
                ranges = list(iter_chunks(nf, size))
                for ci, r in enumerate(ranges):
                    ck = action_key(st, params, ins, (r.start, r.stop))
                    tasks.append(Task(self.store.url, st.name, st.module, params, ins, ck,
                                      (r.start, r.stop), forced))
                    owners.append((n, ci))
                running[n] = _Running(n, key, params, ins, time.time(), len(ranges),
                                      [None] * len(ranges), cfg, inputs)
                ev.start_progress(n.ref, len(ranges))
        if not running:
            return
        counts: dict[Node, int] = {}
        for i, (aid, timings) in self.executor.map(execute, tasks):
            n, ci = owners[i]
            counts[n] = counts.get(n, 0) + 1
            r = running[n]
            if ci is None:
                done[n] = aid
                self._finish(r, aid, timings)
            else:
                r.chunk_ids[ci] = aid  # type: ignore[index]
                ev.emit("chunk_done", node=n.ref, chunk=list(tasks[i].chunk), artifact=aid,
                        timings=timings)
                ev.advance(n.ref, counts[n], r.n_tasks)
        for n, r in running.items():
            if r.chunk_ids is not None:
                done[n] = aid = self._finalize(r)

    def _finalize(self, r: _Running) -> str:
        """Merge a chunked node's chunk artifacts with its ``finalize`` Result."""
        st = self.stages[r.node.stage]
        ids: list[str] = list(r.chunk_ids)  # type: ignore[arg-type]
        with self.store.lock(r.key):
            chunks = [self.store.view(c) for c in ids]
            final = None
            if st.chunked.finalize:  # type: ignore[union-attr]
                with _deterministic_numerics():
                    final = st.chunked.finalize(r.inputs, r.config, chunks)  # type: ignore[union-attr]
            prov = provenance(st, r.params, r.ins)
            prov["chunks"] = ids
            aid = merge_results(self.store, ids, final, prov, schema=st.name)
            self.store.record_action(r.key, aid)
        self._finish(r, aid, final.timings if final is not None else {})
        return aid

    def _finish(self, r: _Running, aid: str, timings: dict) -> None:
        self.store.set_ref(r.node.ref, aid)
        self.events.emit("stage_end", node=r.node.ref, artifact=aid,
                         seconds=round(time.time() - r.t0, 3), chunks=r.n_tasks, timings=timings)
