"""``inputs.memo``: content-keyed bytes built once, kept in the store as memo artifacts
(manifest with format, schema, provenance), referenced by Results, kept by ``gc`` while a
live artifact references them, dropped after."""

from __future__ import annotations

import pytest

from capture_pipeline.engine.artifacts import write_result
from capture_pipeline.engine.memo import StoreMemo
from capture_pipeline.engine.runner import open_inputs
from capture_pipeline.engine.stage import Inputs, LocalMemo, Result
from capture_pipeline.store import Store, gc, verify
from capture_pipeline.store.hashing import digest_bytes
from capture_pipeline.store.memo import lookup_memo

KEY = "ab" * 32


def _get(memo, data=b"memoised bytes", calls=None):
    def build():
        if calls is not None:
            calls.append(1)
        return data

    return memo.get(KEY, build, schema="demo_map", name="map.bin", attrs={"n": 1},
                    media_type="application/octet-stream")


def test_built_once_across_tasks_and_stored_as_an_artifact(tmp_path):
    st = Store(str(tmp_path / "s"))
    calls: list = []
    a = _get(StoreMemo(st), calls=calls)
    b = _get(StoreMemo(st), calls=calls)  # another task: read, not rebuilt
    assert calls == [1]
    assert (a.digest, a.size) == (b.digest, b.size) == (digest_bytes(b"memoised bytes"), 14)
    assert b.bytes() == b"memoised bytes" and b.path and open(b.path, "rb").read() == b"memoised bytes"
    rec = lookup_memo(st, KEY)
    m = st.get_manifest(rec.artifact_id)
    assert m["format"] == 1 and m["schema"] == "demo_map" and m["attrs"] == {"n": 1}
    assert m["provenance"] == {"stage": "memo", "key": KEY}
    assert m["members"] == {"map.bin": {"digest": a.digest, "size": 14, "kind": "file",
                                        "media_type": "application/octet-stream"}}
    assert StoreMemo(st).lookup(KEY) == a and StoreMemo(st).lookup("cd" * 32) is None
    assert verify(st).ok


def test_a_missing_blob_is_rebuilt(tmp_path):
    st = Store(str(tmp_path / "s"))
    a = _get(StoreMemo(st))
    st.delete_blob(a.digest)
    calls: list = []
    assert _get(StoreMemo(st), calls=calls).bytes() == b"memoised bytes" and calls == [1]


def test_gc_keeps_a_memo_while_an_artifact_references_it(tmp_path):
    st = Store(str(tmp_path / "s"))
    m = _get(StoreMemo(st))
    res = Result(schema="user")
    res.memo("map.bin", m)
    res.json("x.json", {"a": 1})
    user = write_result(st, res, {"stage": "user"})
    assert st.get_manifest(user)["members"]["map.bin"] == {"digest": m.digest, "size": m.size,
                                                           "kind": "ref", "external": False}
    st.set_ref("subject/s/user", user)
    gc(st, dry_run=False)
    assert lookup_memo(st, KEY) is not None and st.intact(lookup_memo(st, KEY).artifact_id)
    other = Result(schema="other")
    other.json("y.json", {})
    st.set_ref("subject/s/user", write_result(st, other, {"stage": "other"}))
    rep = gc(st, dry_run=False)
    assert rep.objects == 4 and rep.actions == 1  # user manifest, x.json, memo manifest, blob
    assert lookup_memo(st, KEY) is None and not st.has_blob(m.digest)


def test_unreferenced_memo_is_collected(tmp_path):
    st = Store(str(tmp_path / "s"))
    _get(StoreMemo(st))
    assert gc(st, dry_run=True).objects == 2
    gc(st, dry_run=False)
    assert lookup_memo(st, KEY) is None


def test_inputs_memo_runner_and_by_hand(tmp_path):
    st = Store(str(tmp_path / "s"))
    assert isinstance(open_inputs(st, {}).memo, StoreMemo)
    ins = Inputs()
    assert isinstance(ins.memo, LocalMemo) and ins.memo is ins.memo
    calls: list = []
    a, b = _get(ins.memo, calls=calls), _get(ins.memo, calls=calls)
    assert a == b and calls == [1] and a.path is None and a.bytes() == b"memoised bytes"
    assert ins.memo.lookup(KEY) == a


def test_result_memo_is_a_ref_member():
    res = Result(schema="x")
    m = LocalMemo().get(KEY, lambda: b"z", schema="s", name="n")
    res.memo("n.bin", m)
    assert res._members["n.bin"] == {"kind": "ref", "digest": digest_bytes(b"z"), "size": 1}
    with pytest.raises(ValueError, match="added twice"):
        res.memo("n.bin", m)
