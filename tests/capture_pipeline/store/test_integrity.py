"""What the store promises about bytes (issue 16, items 1, 2, 3 and 7): gc over artifacts
with unset optional inputs; a write repairs a damaged object; checkout and the report hand
out only verified bytes; verify names artifacts and members, repairs and counts once;
status calls a corrupt manifest "corrupt"."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.engine import workspace as wsmod
from capture_pipeline.engine.artifacts import hash_raw, write_result
from capture_pipeline.engine.registry import register
from capture_pipeline.engine.runner import Runner
from capture_pipeline.engine.stage import Raw, Result, Stage, field_doc
from capture_pipeline.errors import CorruptError
from capture_pipeline.report.data import page_for
from capture_pipeline.store import Store, gc, verify
from capture_pipeline.store.checkout import checkout, repair_artifact
from capture_pipeline.store.verify import repair
from tests.conftest import toy_workspace

PNG = b"\x89PNG\r\n\x1a\n" + bytes(range(64))


def _result() -> Result:
    r = Result(schema="demo", attrs={"n": 3})
    r.array("x", np.arange(6, dtype=np.float32).reshape(2, 3), units="mm")
    r.json("meta.json", {"b": 1, "a": [1, 2]})
    r.file("note.txt", b"hello world")
    r.figure("plot", PNG, caption="a plot")
    return r


def _opath(st: Store, digest: str) -> Path:
    return Path(st.backend.root) / "objects" / digest[:2] / digest[2:]


def _damage(st: Store, digest: str, how: str = "flip") -> bytes:
    """Corrupt an object in place: ``flip`` one byte (same size) or ``truncate`` it."""
    p = _opath(st, digest)
    good = p.read_bytes()
    os.chmod(p, 0o644)
    if how == "truncate":
        p.write_bytes(good[: len(good) // 2])
    else:
        p.write_bytes(good[:-1] + bytes([good[-1] ^ 0xFF]))
    os.chmod(p, 0o444)
    return good


def _run(ws_dir: Path) -> tuple[Runner, dict[str, str]]:
    r = Runner(wsmod.load(ws_dir))
    done = r.run()
    return r, {n.ref: a for n, a in done.items()}


# ------------------------------------------------------------------ item 1: gc

@dataclass(frozen=True)
class OptConfig:
    """Toy: a stage with an optional raw input, like the texture stage's gt_textures."""

    tag: str = field_doc("", "mixed into the output")


def run_opt(inputs, cfg):
    res = Result(schema="toy_opt")
    res.json("seen.json", {"gt_textures": inputs["gt_textures"] is not None, "tag": cfg.tag})
    return res


def test_gc_of_a_store_whose_artifact_has_an_unset_optional_input(tmp_path):
    st = Store(str(tmp_path / "s"))
    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "f.txt").write_text("x")
    rid, _ = hash_raw(st, tmp_path / "raw", "capture")
    prov = {"stage": "demo", "version": "1", "params": {}, "inputs": {"capture": rid, "gt_textures": None}}
    aid = write_result(st, _result(), prov)
    st.record_action("c" * 64, aid)
    st.set_ref("subject/s1/demo", aid)
    junk = Result(schema="junk")
    junk.file("y.bin", b"nobody wants these bytes")
    dead = write_result(st, junk, {"stage": "demo", "inputs": {"gt_textures": None}})
    dry = gc(st, dry_run=True)
    assert (dry.objects, dry.actions) == (2, 0)  # junk's manifest and y.bin
    gc(st, dry_run=False)
    assert st.intact(aid) and st.intact(rid) and not st.has_blob(dead)
    assert st.lookup_action("c" * 64) == aid


def test_gc_of_a_workspace_with_an_unset_optional_input_keeps_everything_live(toy, tmp_path):
    register(Stage("toy_opt", "subject", (Raw("capture"), Raw("gt_textures", optional=True)), OptConfig, "1",
                   run=run_opt, module=__name__))
    d = toy_workspace(tmp_path, n_frames=40, chunk=20)
    r, ids = _run(d)
    aid = ids["subject/s1/toy_opt"]
    assert r.store.get_manifest(aid)["provenance"]["inputs"]["gt_textures"] is None
    assert gc(r.store, dry_run=True).objects == 0
    gc(r.store, dry_run=False)
    assert verify(r.store).ok
    r2, ids2 = _run(d)
    assert ids2 == ids and not [e for e in r2.events.events if e["event"] == "cache_miss"]


# ------------------------------------------------------------------ item 2: a write repairs

@pytest.mark.parametrize("how", ["truncate", "flip"])
def test_put_blob_replaces_a_damaged_object_atomically(tmp_path, how):
    st = Store(str(tmp_path / "s"))
    data = bytes(range(200)) * 3
    d = st.put_blob(data)
    _damage(st, d, how)
    assert st.put_blob(data) == d
    p = _opath(st, d)
    assert p.read_bytes() == data
    assert not p.stat().st_mode & 0o222, "still read-only"
    assert not list(p.parent.glob(".tmp-*")), "no temp file left"
    ino = p.stat().st_ino
    st.put_blob(data)  # intact: left alone
    assert p.stat().st_ino == ino


def test_truncated_member_is_recomputed_and_rewritten_by_the_rerun(toy, tmp_path):
    d = toy_workspace(tmp_path, n_frames=60, chunk=20)
    r, ids = _run(d)
    st = r.store
    e = st.get_manifest(ids["subject/s1/toy_frames"])["members"]["frames/000020"]
    good = _damage(st, e["digest"], "truncate")
    assert not st.intact(ids["subject/s1/toy_frames"])
    r2, ids2 = _run(d)
    misses = {e["node"] for e in r2.events.events if e["event"] == "cache_miss"}
    assert "subject/s1/toy_frames" in misses  # the runner saw the size mismatch
    assert ids2 == ids
    assert _opath(st, e["digest"]).read_bytes() == good
    assert verify(st).ok


# ------------------------------------------------------------------ item 3: checkout, report

def test_checkout_refuses_same_size_corruption_and_writes_nothing(tmp_path):
    st = Store(str(tmp_path / "s"))
    aid = write_result(st, _result(), {"stage": "demo"})
    st.set_ref("subject/s1/demo", aid)
    e = st.get_manifest(aid)["members"]["note.txt"]
    _damage(st, e["digest"])
    assert st.intact(aid)  # a cache hit checks sizes only: this one would still hit
    with pytest.raises(CorruptError) as ei:
        checkout(st.view(aid), tmp_path / "new", label="subject/s1/demo")
    msg = str(ei.value)
    assert "\n" not in msg
    assert "subject/s1/demo" in msg and "member 'note.txt'" in msg and e["digest"] in msg
    assert "found " in msg and msg.split("found ")[1][:64] != e["digest"]
    assert not (tmp_path / "new").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".new.")], "staging folder removed"
    # an existing folder is left exactly as it was
    old = tmp_path / "old"
    old.mkdir()
    (old / "note.txt").write_bytes(b"previous")
    with pytest.raises(CorruptError):
        checkout(st.view(aid), old)
    assert sorted(p.name for p in old.iterdir()) == ["note.txt"]
    assert (old / "note.txt").read_bytes() == b"previous"


def test_checkout_of_intact_artifact_and_repair_then_rerun(toy, tmp_path):
    d = toy_workspace(tmp_path, n_frames=60, chunk=20)
    r, ids = _run(d)
    st = r.store
    fid = ids["subject/s1/toy_frames"]
    files = checkout(st.view(fid), tmp_path / "co")
    assert (tmp_path / "co" / "frames" / "000020.npy") in files and (tmp_path / "co" / "manifest.json").exists()
    e = st.get_manifest(fid)["members"]["frames/000040"]
    good = _damage(st, e["digest"])
    lines = repair_artifact(st, fid, "subject/s1/toy_frames")
    assert any("member 'frames/000040'" in ln and "deleted" in ln for ln in lines)
    assert not st.has_object(e["digest"])
    states = {s.node.ref: s.status for s in Runner(wsmod.load(d)).status()}
    assert states["subject/s1/toy_frames"] == "stale"  # the ref stays; the next run recomputes
    _, ids2 = _run(d)
    assert ids2 == ids and _opath(st, e["digest"]).read_bytes() == good
    checkout(st.view(fid), tmp_path / "co2")
    np.testing.assert_array_equal(np.load(tmp_path / "co2" / "frames" / "000040.npy"),
                                  np.load(tmp_path / "co" / "frames" / "000040.npy"))


def test_report_page_never_shows_corrupt_figure_bytes(tmp_path):
    st = Store(str(tmp_path / "s"))
    aid = write_result(st, _result(), {"stage": "demo", "version": "1"})
    page = page_for(st, "subject", "s1", "demo", "done", aid)
    assert page.status == "done" and page.figures["plot"]["data"] == PNG
    e = st.get_manifest(aid)["members"]["qa/figures/plot.png"]
    _damage(st, e["digest"])
    page = page_for(st, "subject", "s1", "demo", "done", aid)
    assert "plot" not in page.figures
    assert page.status == "failed"
    assert "subject/s1/demo" in page.error and "qa/figures/plot.png" in page.error and e["digest"] in page.error


# ------------------------------------------------------------------ item 7: verify, status

def test_verify_names_artifact_and_member_and_repair_makes_it_clean(toy, tmp_path):
    d = toy_workspace(tmp_path, n_frames=60, chunk=20)
    r, ids = _run(d)
    st = r.store
    e = st.get_manifest(ids["subject/s1/toy_frames"])["members"]["frames/000000"]
    _damage(st, e["digest"])
    rep = verify(st)
    assert rep.corrupt == [e["digest"]] and rep.missing == []
    (p,) = rep.problems
    line = p.line()
    assert line.startswith(f"corrupt blob {e['digest'][:16]}")
    assert "subject/s1/toy_frames (" in line and "member 'frames/000000'" in line
    assert "subject/s1/toy_frames chunk frames 0-19" in line  # the chunk artifact that holds it
    fixed = repair(st, rep)
    assert fixed.ok
    assert any(ln.startswith(f"deleted corrupt blob {e['digest'][:16]}") for ln in fixed.deleted)
    assert any(ln.startswith("deleted action entry") and "subject/s1/toy_frames" in ln for ln in fixed.deleted)
    assert verify(st).ok  # nothing left to complain about: the next run recomputes
    _, ids2 = _run(d)
    assert ids2 == ids and verify(st).ok


def test_a_corrupt_manifest_is_counted_once_and_status_says_corrupt(toy, tmp_path):
    d = toy_workspace(tmp_path, n_frames=60, chunk=20)
    r, ids = _run(d)
    st = r.store
    sid = ids["subject/s1/toy_sum"]
    _damage(st, sid)
    rep = verify(st)
    assert rep.corrupt == [sid] and rep.missing == [], rep
    assert "subject/s1/toy_sum" in rep.problems[0].line() and "manifest" in rep.problems[0].line()
    states = {s.node.ref: s.status for s in Runner(wsmod.load(d)).status()}
    assert states["subject/s1/toy_sum"] == "corrupt"
    assert states["subject/s1/toy_frames"] == "done"
    page = page_for(st, "subject", "s1", "toy_sum", "corrupt", sid)
    assert page.status == "failed" and "manifest is corrupt" in page.error
    assert repair(st, rep).ok and verify(st).ok
    _, ids2 = _run(d)
    assert ids2 == ids and verify(st).ok
