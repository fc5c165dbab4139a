"""The DAG runner on toy stages: ordering, caching, chunking, executors, status."""

from __future__ import annotations

import time

import numpy as np
import pytest

from capture_pipeline.engine import workspace as wsmod
from capture_pipeline.engine.executors import DaskExecutor, make_executor
from capture_pipeline.engine.plan import Node
from capture_pipeline.engine.runner import Runner
from capture_pipeline.errors import ConfigError
from capture_pipeline.store import verify
from tests.conftest import toy_workspace

REFS = ["rig/r1/toy_rig", "subject/s1/toy_frames", "subject/s1/toy_source", "subject/s1/toy_sum"]


def _run(ws_dir, executor=None, **kw):
    ws = wsmod.load(ws_dir)
    r = Runner(ws, executor=executor)
    done = r.run(**kw)
    return r, {n.ref: a for n, a in done.items()}


def test_runs_in_topological_order_and_reruns_are_cache_hits(toy, tmp_path):
    d = toy_workspace(tmp_path)
    r, ids = _run(d)
    assert sorted(ids) == REFS
    order = [e["node"] for e in r.events.events if e["event"] == "stage_end"]
    assert (order.index("subject/s1/toy_source") < order.index("subject/s1/toy_frames")
            < order.index("subject/s1/toy_sum"))
    frames = r.store.view(ids["subject/s1/toy_frames"])
    assert [m for m in frames.members() if m.startswith("frames/")] == [f"frames/{a:06d}" for a in (0, 30, 60, 90)]
    r2, ids2 = _run(d)
    assert ids2 == ids
    assert {e["event"] for e in r2.events.events} >= {"cache_hit"}
    assert not [e for e in r2.events.events if e["event"] == "cache_miss"]


def test_config_change_recomputes_only_downstream(toy, tmp_path):
    d = toy_workspace(tmp_path)
    _, ids = _run(d)
    toy_workspace(tmp_path, extra="[stages.toy_sum]\nscale = 3.0\n")
    r, ids2 = _run(d)
    misses = {e["node"] for e in r.events.events if e["event"] == "cache_miss"}
    assert misses == {"subject/s1/toy_sum"}
    assert ids2["subject/s1/toy_frames"] == ids["subject/s1/toy_frames"]
    assert ids2["subject/s1/toy_sum"] != ids["subject/s1/toy_sum"]


def test_raw_change_invalidates_everything_downstream(toy, tmp_path):
    d = toy_workspace(tmp_path)
    _, ids = _run(d)
    (tmp_path / "cap" / "a.txt").write_text("changed")
    r, ids2 = _run(d)
    assert ids2["subject/s1/toy_source"] != ids["subject/s1/toy_source"]
    assert ids2["rig/r1/toy_rig"] == ids["rig/r1/toy_rig"]


def test_status_reports_done_stale_missing(toy, tmp_path):
    d = toy_workspace(tmp_path)
    r = Runner(wsmod.load(d))
    assert {s.status for s in r.status()} == {"missing"}
    _run(d)
    assert {s.status for s in Runner(wsmod.load(d)).status()} == {"done"}
    toy_workspace(tmp_path, extra="[stages.toy_sum]\nscale = 2.0\n")
    st = {s.node.ref: s.status for s in Runner(wsmod.load(d)).status()}
    assert st["subject/s1/toy_sum"] == "stale" and st["subject/s1/toy_frames"] == "done"


def test_until_only_force(toy, tmp_path):
    d = toy_workspace(tmp_path)
    _, ids = _run(d, until="toy_frames")
    assert sorted(ids) == ["subject/s1/toy_frames", "subject/s1/toy_source"]
    with pytest.raises(ConfigError, match="input 'rig'"):
        _run(d, only="toy_sum")
    _run(d)
    r, ids2 = _run(d, force=("toy_frames",))
    assert any(e["event"] == "cache_miss" and e["node"] == "subject/s1/toy_frames" for e in r.events.events)
    assert ids2["subject/s1/toy_frames"] == ids["subject/s1/toy_frames"]  # recomputed, same bytes
    with pytest.raises(ConfigError, match="unknown stage 'nope'"):
        _run(d, until="nope")


def test_chunk_results_are_reused_after_a_failed_run(toy, tmp_path):
    """A chunk finished before a crash is not computed again (per-chunk action keys)."""
    d = toy_workspace(tmp_path)
    ws = wsmod.load(d)
    r = Runner(ws)
    r.run(until="toy_frames")
    # delete the stage-level action entry: chunks remain, the stage must re-merge them
    st_node = Node("toy_frames", "subject", "s1")
    for k, aid in list(r.store.actions()):
        if aid == r.store.get_ref(st_node.ref):
            r.store.backend.delete(f"actions/{k[:2]}/{k[2:]}")
    r2 = Runner(wsmod.load(d))
    t = time.time()
    r2.run(until="toy_frames")
    assert time.time() - t < 5


@pytest.mark.parametrize("name", ["serial", "process", "dask"])
def test_every_executor_gives_identical_artifacts(toy, tmp_path, name):
    """Same inputs -> byte-identical artifacts and ids under serial, process and dask."""
    ref_dir = toy_workspace(tmp_path / "ref", n_frames=90, chunk=15)
    _, ref_ids = _run(ref_dir)
    d = toy_workspace(tmp_path / name, n_frames=90, chunk=15)
    ex = DaskExecutor(2) if name == "dask" else make_executor(name, 2)
    try:
        r, ids = _run(d, executor=ex)
    finally:
        ex.close()
    assert ids == ref_ids
    assert verify(r.store).ok


def test_workspace_errors_name_file_and_key(tmp_path):
    p = tmp_path / "workspace.toml"
    p.write_text("[workspace]\nexecutor = 'threads'\n")
    with pytest.raises(ConfigError, match=r"workspace.toml \[workspace\].executor: expected one of serial,"
                                          r" process, dask, found 'threads'"):
        wsmod.load(tmp_path)
    p.write_text("[subjects.s1]\ncapture = 'nowhere'\n")
    with pytest.raises(ConfigError, match=r"\[subjects.s1\].capture: path '.*nowhere' does not exist"):
        wsmod.load(tmp_path)
    p.write_text("[workspace\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        wsmod.load(tmp_path)
    p.write_text("[subjects.s1]\ncapture = '.'\nrig = 'r9'\n")
    with pytest.raises(ConfigError, match=r"\[subjects.s1\].rig: expected one of the rigs \[\], found 'r9'"):
        wsmod.load(tmp_path)


def test_stage_config_override_type_errors(toy, tmp_path):
    d = toy_workspace(tmp_path, extra="[stages.toy_sum]\nscale = 'big'\n")
    with pytest.raises(ConfigError, match=r"\[stages.toy_sum\].scale: expected a number, found 'big'"):
        _run(d)
    toy_workspace(tmp_path, extra="[stages.toy_sum]\nsclae = 2.0\n")
    with pytest.raises(ConfigError, match="unknown key 'sclae'"):
        _run(d)


# ---------------------------------------------------------------- carried chunks


@pytest.fixture
def carry(toy):
    """The toy stages plus ``toy_walk`` (Chunked(carry=True), tests/toy_carry.py)."""
    import importlib

    import tests.toy_carry as tc

    importlib.reload(tc)
    return tc


def _walk(r, aid) -> np.ndarray:
    v = r.store.view(aid)
    return np.concatenate([np.asarray(v.array(m)) for m in sorted(m for m in v.members() if m.startswith("walk/"))])


def _carry_ws(tmp_path, chunk=25, subjects=1):
    d = toy_workspace(tmp_path, extra=f"[stages.toy_walk]\nn_frames = 100\nchunk_frames = {chunk}\n")
    if subjects > 1:
        text = (d / "workspace.toml").read_text()
        for k in range(2, subjects + 1):
            text += f'\n[subjects.s{k}]\ncapture = "cap{k}"\nrig = "r1"\n'
            (d / f"cap{k}").mkdir()
            (d / f"cap{k}" / "a.txt").write_text(f"subject {k}")
        (d / "workspace.toml").write_text(text)
    return d


def test_carried_chunks_run_in_order_from_their_predecessor(carry, tmp_path):
    """Each chunk starts where the previous one stopped: the walk chunked by 25 equals
    the walk made in one piece (chunk 100), and each chunk's provenance names its
    predecessor's artifact (the first chunk's: none)."""
    r, ids = _run(_carry_ws(tmp_path / "a"))
    seed = int(r.store.get_ref("subject/s1/toy_source")[:8], 16)
    np.testing.assert_array_equal(_walk(r, ids["subject/s1/toy_walk"]), carry.walk(seed, range(100), 0.0))
    chunks = r.store.get_manifest(ids["subject/s1/toy_walk"])["provenance"]["chunks"]
    prevs = [r.store.get_manifest(c)["provenance"]["inputs"]["previous_chunk"] for c in chunks]
    assert prevs == [None] + chunks[:-1]
    r1, ids1 = _run(_carry_ws(tmp_path / "b", chunk=100))
    np.testing.assert_array_equal(_walk(r1, ids1["subject/s1/toy_walk"]), _walk(r, ids["subject/s1/toy_walk"]))


def test_a_killed_carried_run_resumes_at_the_failed_chunk(carry, tmp_path, monkeypatch):
    """A crash in the third chunk: the rerun takes the first two from the cache, computes
    the rest, and the artifact is the same id as an uninterrupted run's."""
    _, ref = _run(_carry_ws(tmp_path / "ref"))
    d = _carry_ws(tmp_path / "crash")
    monkeypatch.setenv("TOY_WALK_FAIL_AT", "60")
    with pytest.raises(Exception, match="told to fail at frame 60"):
        _run(d)
    monkeypatch.delenv("TOY_WALK_FAIL_AT")
    r, ids = _run(d)
    done = [e for e in r.events.events if e["event"] == "chunk_done" and e["node"].endswith("toy_walk")]
    assert [e["chunk"] for e in done if e.get("cached")] == [[0, 25], [25, 50]]
    assert [e["chunk"] for e in done if not e.get("cached")] == [[50, 75], [75, 100]]
    assert ids["subject/s1/toy_walk"] == ref["subject/s1/toy_walk"]


def test_carried_chains_of_two_subjects_run_side_by_side(carry, tmp_path):
    """Two subjects on two process workers: the same ids as the serial run, and the two
    chains interleave (subject 2's first chunk finishes before subject 1's last)."""
    _, ref = _run(_carry_ws(tmp_path / "ref", subjects=2))
    ex = make_executor("process", 2)
    try:
        r, ids = _run(_carry_ws(tmp_path / "proc", subjects=2), executor=ex)
    finally:
        ex.close()
    assert ids == ref
    order = [(e["node"], e["chunk"][0]) for e in r.events.events if e["event"] == "chunk_done"
             and e["node"].endswith("toy_walk")]
    assert order.index(("subject/s2/toy_walk", 0)) < order.index(("subject/s1/toy_walk", 75))
