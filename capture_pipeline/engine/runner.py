"""Running the planned DAG: waves of nodes, tasks, chunk fan-out, status.

:class:`Runner` takes the nodes :class:`~capture_pipeline.engine.plan.Planner` gives and
runs them in waves of nodes whose inputs are done.  A node whose action key hits (all
blobs present) is skipped; a miss becomes one task (or one task per frame chunk for
chunked stages, each with its own action key, so a killed run resumes per chunk, then
``finalize`` here).  Tasks carry only ids, config JSON and chunk ranges: :func:`execute`
opens the store in whatever process runs it.  The action entry is written last, after
the artifact, and refs after that.

Each task and merge holds its action key's lock (:mod:`capture_pipeline.store.locks`) and
looks the key up again once it has it: a node that another run finished meanwhile is a
``cache_hit`` (the wait is logged: ``waiting for run <pid> on <host>``), not computed or
merged twice.  A node that fails gets a ``stage_error`` event (its message, one line),
which :meth:`Runner.status` reports as ``failed`` until a later run finishes the node.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass
from typing import Any

from capture_pipeline.engine import registry
from capture_pipeline.engine.artifacts import RawView, merge_results, write_result
from capture_pipeline.engine.events import EventLog
from capture_pipeline.engine.executors import Executor, SerialExecutor, iter_chunks
from capture_pipeline.engine.memo import StoreMemo
from capture_pipeline.engine.plan import Node, Planner, action_key, provenance
from capture_pipeline.engine.stage import PREVIOUS_CHUNK, Inputs, config_from_dict
from capture_pipeline.engine.workspace import Owner, Workspace
from capture_pipeline.errors import ConfigError, PipelineError, StageError
from capture_pipeline.store import Store, locks, open_store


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
    run: tuple = ()       # (pid of the run's main process, run id): written into the locks
    label: str = ""       # the node (and frames), for messages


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


def execute(task: Task) -> tuple[str, dict, bool]:
    """Run one task in whatever process the executor chose; return the artifact id, the
    stage's timings (for the event log; empty on a cache hit) and whether the result was
    found done (by another run, while this task waited for the lock).  An exception leaves
    with ``task_key`` set, so the runner can say which node failed."""
    try:
        return _execute(task)
    except BaseException as exc:
        with contextlib.suppress(Exception):
            exc.task_key = task.key  # type: ignore[attr-defined]
        raise


def _execute(task: Task) -> tuple[str, dict, bool]:
    if task.run:
        locks.set_run(*task.run)
    store = open_store(task.store_url)
    stage = registry.get(task.stage, task.module)
    with locks.hold(store, task.key, what=task.label or task.stage):
        if not task.force:
            hit = store.lookup_action(task.key)
            if hit:
                return hit, {}, True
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
        return aid, dict(result.timings), False


@dataclass
class NodeState:
    node: Node
    status: str                 # done | stale | corrupt | missing | failed
    artifact_id: str | None = None
    key: str | None = None
    ref_id: str | None = None
    error: str = ""             # failed: the stage_error message
    log: str = ""               # failed: where the event is (log file and run id)


def _one_line(exc: BaseException) -> str:
    lines = [ln for ln in str(exc).splitlines() if ln.strip()]
    return lines[0] if lines else type(exc).__name__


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
    forced: bool = False
    chunk_ids: list[str | None] | None = None   # chunked stages only
    config: Any = None                          # chunked: for finalize
    inputs: Inputs | None = None                # chunked: for finalize
    ranges: list | None = None                  # chunked: the frame ranges
    carry: bool = False                         # Chunked(carry=True): one chunk at a time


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
        for n in pl.plan(subjects, datasets=True):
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
                aid = self.store.lookup_action(key, check=False) or ref_id  # a manifest that fails its hash
                bad = aid is not None and self.store.manifest_corrupt(aid)  # is "corrupt", not "stale"
                out.append(NodeState(n, "corrupt" if bad else "stale" if ref_id else "missing", ref_id, key, ref_id))
        fails = self.failures()
        for s in out:
            f = fails.get(s.node.ref)
            if f is not None and s.status in ("stale", "missing"):
                s.status, s.error = "failed", f.get("message", "")
                s.log = f"{self.log_path} (stage_error event of run {f.get('run', '?')})"
        return out

    @property
    def log_path(self):
        return self.events.path or self.ws.log_dir / "events.jsonl"

    def failures(self) -> dict[str, dict]:
        """node ref -> its last ``stage_error`` event, for nodes no later run finished."""
        out: dict[str, dict] = {}
        try:
            f = open(self.log_path, encoding="utf-8")
        except OSError:
            return out
        with f:
            for line in f:
                if not any(k in line for k in ('"stage_error"', '"stage_end"', '"cache_hit"')):
                    continue
                try:
                    e = json.loads(line)
                except ValueError:
                    continue  # a line cut by a kill
                node = e.get("node") if isinstance(e, dict) else None
                if not isinstance(node, str):
                    continue
                if e.get("event") == "stage_error":
                    out[node] = e
                elif e.get("event") in ("stage_end", "cache_hit"):
                    out.pop(node, None)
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
        if not nodes:
            src = self.ws.source or "workspace"
            if not self.ws.rigs and not self.ws.subjects:
                raise ConfigError(f"{src}: nothing to run: no [rigs.<id>] or [subjects.<id>] in it (add a"
                                  f" subject's capture folder, or use `capture-pipeline init --capture DIR`)")
            raise ConfigError(f"{src}: nothing to run: no stage can run for the selected rigs/subjects"
                              f" (check their raw inputs; known stages: {', '.join(sorted(self.stages))})")
        ev = self.events
        locks.set_run(os.getpid(), ev.run_id)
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
            with contextlib.suppress(OSError):
                locks.sweep(self.store)  # lock files left by killed runs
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
            run = (os.getpid(), ev.run_id)
            if st.chunked is None:
                tasks.append(Task(self.store.url, st.name, st.module, params, ins, key, None, forced, run, n.ref))
                owners.append((n, None))
                running[n] = _Running(n, key, params, ins, time.time(), forced=forced)
            else:
                try:
                    cfg = config_from_dict(st.config, params, f"stage {st.name} config")
                    inputs = open_inputs(self.store, ins)
                    nf = int(st.chunked.n_frames(inputs, cfg))
                except Exception as exc:
                    self._failed(n, exc)
                    raise
                size = int(getattr(cfg, "chunk_frames", 0) or st.chunked.chunk_frames)
                ranges = list(iter_chunks(nf, size))
                carry = st.chunked.carry
                running[n] = _Running(n, key, params, ins, time.time(), len(ranges), forced,
                                      [None] * len(ranges), cfg, inputs, ranges, carry)
                for ci in range(1 if carry and ranges else len(ranges)):
                    tasks.append(self._chunk_task(running[n], ci))
                    owners.append((n, ci))
                ev.start_progress(n.ref, len(ranges))
        if not running:
            return
        counts: dict[Node, int] = {}
        while tasks:
            # carried chunks (Chunked(carry=True)) follow their predecessor: one round per
            # chunk of the longest chain; every other task runs in the first round
            following: list[Task] = []
            next_owners: list[tuple[Node, int | None]] = []
            by_key = {t.key: owners[i][0] for i, t in enumerate(tasks)}
            try:
                for i, (aid, timings, cached) in self.executor.map(execute, tasks):
                    n, ci = owners[i]
                    counts[n] = counts.get(n, 0) + 1
                    r = running[n]
                    if ci is None:
                        done[n] = aid
                        if cached:
                            self._cached(r, aid)
                        else:
                            self._finish(r, aid, timings)
                    else:
                        r.chunk_ids[ci] = aid  # type: ignore[index]
                        ev.emit("chunk_done", node=n.ref, chunk=list(tasks[i].chunk), artifact=aid,
                                timings=timings, **({"cached": True} if cached else {}))
                        ev.advance(n.ref, counts[n], r.n_tasks)
                        if r.carry and ci + 1 < len(r.ranges):  # type: ignore[arg-type]
                            following.append(self._chunk_task(r, ci + 1))
                            next_owners.append((n, ci + 1))
            except Exception as exc:
                failed = by_key.get(getattr(exc, "task_key", None))
                if failed is not None:
                    self._failed(failed, exc)
                raise
            tasks, owners = following, next_owners
        for n, r in running.items():
            if r.chunk_ids is not None:
                try:
                    done[n] = aid = self._finalize(r)
                except Exception as exc:
                    self._failed(n, exc)
                    raise

    def _chunk_task(self, r: _Running, ci: int) -> Task:
        """The task of chunk ``ci`` of a chunked node; a carried chunk's inputs name its
        predecessor's artifact (:data:`PREVIOUS_CHUNK`), so its action key does too."""
        st = self.stages[r.node.stage]
        rg = r.ranges[ci]  # type: ignore[index]
        ins = r.ins
        if r.carry:
            prev = r.chunk_ids[ci - 1] if ci else None  # type: ignore[index]
            ins = {**ins, PREVIOUS_CHUNK: None if prev is None else ["artifact", prev, ""]}
        ck = action_key(st, r.params, ins, (rg.start, rg.stop))
        return Task(self.store.url, st.name, st.module, r.params, ins, ck, (rg.start, rg.stop), r.forced,
                    (os.getpid(), self.events.run_id), f"{r.node.ref} frames {rg.start}-{rg.stop - 1}")

    def _failed(self, n: Node, exc: BaseException) -> None:
        """Record a node's failure (the report and ``status`` show it as failed)."""
        self.events.emit("stage_error", node=n.ref, stage=n.stage, type=type(exc).__name__,
                         message=_one_line(exc))

    def _finalize(self, r: _Running) -> str:
        """Merge a chunked node's chunk artifacts with its ``finalize`` Result."""
        st = self.stages[r.node.stage]
        ids: list[str] = list(r.chunk_ids)  # type: ignore[arg-type]
        with locks.hold(self.store, r.key, what=f"{r.node.ref} (merge)"):
            hit = None if r.forced else self.store.lookup_action(r.key)
            if hit:  # another run merged it while this one waited for the lock
                self._cached(r, hit)
                return hit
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

    def _cached(self, r: _Running, aid: str) -> None:
        """A node that another run (or task) finished while this one waited for its lock."""
        self.store.set_ref(r.node.ref, aid)
        self.events.emit("cache_hit", node=r.node.ref, artifact=aid, waited=True,
                         seconds=round(time.time() - r.t0, 3))

    def _finish(self, r: _Running, aid: str, timings: dict) -> None:
        self.store.set_ref(r.node.ref, aid)
        self.events.emit("stage_end", node=r.node.ref, artifact=aid,
                         seconds=round(time.time() - r.t0, 3), chunks=r.n_tasks, timings=timings)
