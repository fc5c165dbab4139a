"""The content-addressed store: blobs, manifests, action cache, refs, verify, gc."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from capture_pipeline.engine.artifacts import hash_raw, write_result
from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import StoreError
from capture_pipeline.store import FsspecBackend, Store, gc, verify
from capture_pipeline.store.hashing import canonical_json, digest_bytes


def _result() -> Result:
    r = Result(schema="demo", attrs={"n": 3})
    r.array("x", np.arange(6, dtype=np.float32).reshape(2, 3), units="mm")
    r.json("meta.json", {"b": 1, "a": [1, 2]})
    r.file("note.txt", b"hello")
    r.metric("rms", 0.2, threshold=0.3)
    return r


def test_blob_layout_readonly_and_dedup(tmp_path):
    st = Store(str(tmp_path / "s"))
    d1 = st.put_blob(b"abc")
    d2 = st.put_blob(b"abc")
    assert d1 == d2 == digest_bytes(b"abc")
    p = tmp_path / "s" / "objects" / d1[:2] / d1[2:]
    assert p.read_bytes() == b"abc"
    assert not (p.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)), "objects are read-only"
    assert len(list((tmp_path / "s" / "objects").rglob("*"))) == 2  # one folder, one file


def test_manifest_is_canonical_and_id_is_its_digest(tmp_path):
    st = Store(str(tmp_path / "s"))
    aid = write_result(st, _result(), {"stage": "demo", "version": "1", "params": {}, "inputs": {}})
    m = st.get_manifest(aid)
    assert digest_bytes(canonical_json(m)) == aid
    assert m["members"]["x"]["shape"] == [2, 3] and m["members"]["x"]["dtype"] == "<f4"
    assert m["members"]["x"]["units"] == "mm"
    assert m["qa"]["metrics"]["rms"]["ok"] is True
    v = st.view(aid)
    np.testing.assert_array_equal(v.array("x"), np.arange(6).reshape(2, 3))
    assert v.json("meta.json") == {"a": [1, 2], "b": 1}
    assert v.bytes("note.txt") == b"hello"
    # same content, same id
    assert write_result(st, _result(), {"stage": "demo", "version": "1", "params": {}, "inputs": {}}) == aid


def test_action_cache_hit_with_missing_blob_is_a_miss(tmp_path):
    st = Store(str(tmp_path / "s"))
    aid = write_result(st, _result(), {"stage": "demo"})
    st.record_action("k" * 64, aid)
    assert st.lookup_action("k" * 64) == aid
    victim = st.get_manifest(aid)["members"]["note.txt"]["digest"]
    st.delete_blob(victim)
    assert st.lookup_action("k" * 64) is None


def test_refs_resolve_and_bad_names(tmp_path):
    st = Store(str(tmp_path / "s"))
    aid = write_result(st, _result(), {"stage": "demo"})
    st.set_ref("subject/s1/demo", aid)
    assert st.resolve("subject/s1/demo") == aid
    assert st.resolve(aid[:10]) == aid
    with pytest.raises(StoreError, match="no ref or artifact named 'nope'"):
        st.resolve("nope")
    with pytest.raises(StoreError, match="bad ref name"):
        st.set_ref("../x", aid)


def test_verify_finds_corrupt_and_missing(tmp_path):
    st = Store(str(tmp_path / "s"))
    aid = write_result(st, _result(), {"stage": "demo"})
    st.record_action("a" * 64, aid)
    assert verify(st).ok
    m = st.get_manifest(aid)
    bad = m["members"]["note.txt"]["digest"]
    p = tmp_path / "s" / "objects" / bad[:2] / bad[2:]
    os.chmod(p, 0o644)
    p.write_bytes(b"HELLO")  # same size, other bytes
    gone = m["members"]["meta.json"]["digest"]
    st.delete_blob(gone)
    rep = verify(st)
    assert rep.corrupt == [bad]
    assert gone in rep.missing


def test_gc_marks_from_refs(tmp_path):
    st = Store(str(tmp_path / "s"))
    keep = write_result(st, _result(), {"stage": "demo"})
    r2 = Result(schema="other")
    r2.file("y.bin", b"unreferenced bytes")
    drop = write_result(st, r2, {"stage": "demo"})
    st.set_ref("subject/s/demo", keep)
    dry = gc(st, dry_run=True)
    assert dry.objects == 2 and st.has_blob(drop)  # manifest + y.bin, nothing deleted
    gc(st, dry_run=False)
    assert not st.has_blob(drop) and st.intact(keep)


def test_hash_cache_does_not_reread_unchanged_files(tmp_path):
    st = Store(str(tmp_path / "s"))
    f = tmp_path / "raw" / "a.bin"
    f.parent.mkdir()
    f.write_bytes(b"x" * 1000)
    rid1, _ = hash_raw(st, f.parent, "capture")
    st0 = f.stat()
    # same size, same mtime, same inode, other bytes: only a re-read would notice
    with open(f, "r+b") as fh:
        fh.write(b"y")
    os.utime(f, ns=(st0.st_atime_ns, st0.st_mtime_ns))
    rid2, _ = hash_raw(st, f.parent, "capture")
    assert rid1 == rid2
    os.utime(f, ns=(st0.st_atime_ns, st0.st_mtime_ns + 10**9))  # mtime changed -> rehash
    rid3, _ = hash_raw(st, f.parent, "capture")
    assert rid3 != rid1


def test_raw_artifact_id_depends_on_content_not_location(tmp_path):
    st = Store(str(tmp_path / "s"))
    for name in ("a", "b"):
        (tmp_path / name / "sub").mkdir(parents=True)
        (tmp_path / name / "sub" / "f.txt").write_text("same")
    assert hash_raw(st, tmp_path / "a", "capture")[0] == hash_raw(st, tmp_path / "b", "capture")[0]


def test_fsspec_memory_backend_round_trip_and_create_only():
    import fsspec

    fsspec.filesystem("memory").store.clear()
    be = FsspecBackend("memory://teststore")
    st = Store(be, hash_cache_path=":memory:")
    aid = write_result(st, _result(), {"stage": "demo"})
    st.record_action("b" * 64, aid)
    st.set_ref("rig/r/demo", aid)
    assert st.lookup_action("b" * 64) == aid
    assert st.resolve("rig/r/demo") == aid
    np.testing.assert_array_equal(st.view(aid).array("x"), np.arange(6).reshape(2, 3))
    d = st.get_manifest(aid)["members"]["note.txt"]["digest"]
    assert be.create(f"objects/{d[:2]}/{d[2:]}", b"other") is False  # create-only
    assert st.view(aid).bytes("note.txt") == b"hello"
    assert verify(st).ok
    assert sorted(st.refs()) == ["rig/r/demo"]
