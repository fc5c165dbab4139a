"""The command line: bad input gives one clear line and exit 2 with the store unchanged;
show / checkout / verify / gc / status / init work on a finished toy workspace."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT, store_snapshot, toy_workspace

EXE = [sys.executable, "-m", "capture_pipeline.cli"]


def cli(*args, env_extra=None, check=None):
    env = dict(os.environ, CAPTURE_PIPELINE_STAGES="tests.toy_stages", CAPTURE_PIPELINE_NO_BUILTIN="1",
               PYTHONPATH=str(ROOT))
    env.update(env_extra or {})
    p = subprocess.run([*EXE, *map(str, args)], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    if check is not None:
        assert p.returncode == check, p.stdout + p.stderr
    return p


def _one_error_line(p) -> str:
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    d = toy_workspace(tmp_path_factory.mktemp("ws"), n_frames=60, chunk=20)
    cli("run", "-w", d, check=0)
    return d


@pytest.mark.parametrize("case", ["malformed_toml", "missing_capture", "unknown_stage", "unknown_executor",
                                  "bad_override"])
def test_bad_input_one_line_exit_2_store_unchanged(finished, tmp_path, case):
    before = store_snapshot(finished / "store")
    args = ["run", "-w", finished]
    if case == "malformed_toml":
        ws = tmp_path / "ws"
        ws.mkdir()
        (ws / "workspace.toml").write_text("[workspace\nstore = 'store'\n")
        args = ["run", "-w", ws]
        expect = "not valid TOML"
    elif case == "missing_capture":
        ws = tmp_path / "ws"
        ws.mkdir()
        (ws / "workspace.toml").write_text(f"[workspace]\nstore = '{finished / 'store'}'\n"
                                           "[subjects.s1]\ncapture = 'no/such/folder'\n")
        args = ["run", "-w", ws]
        expect = r"[subjects.s1].capture: path"
    elif case == "unknown_stage":
        args += ["--until", "nosuchstage"]
        expect = "unknown stage 'nosuchstage'"
    elif case == "unknown_executor":
        args += ["--executor", "threads"]
        expect = "--executor: expected one of serial, process, dask, found 'threads'"
    else:
        ws = tmp_path / "ws"
        toy_workspace(ws, extra="[stages.toy_sum]\nscale = 'x'\n")
        (ws / "workspace.toml").write_text((ws / "workspace.toml").read_text().replace(
            'store = "store"', f"store = '{finished / 'store'}'"))
        args = ["run", "-w", ws]
        expect = "[stages.toy_sum].scale: expected a number, found 'x'"
    p = cli(*args)
    assert p.returncode == 2, p.stderr
    line = _one_error_line(p)
    assert expect in line
    assert store_snapshot(finished / "store") == before


def test_status_show_checkout_verify_gc(finished, tmp_path):
    p = cli("status", "-w", finished, check=0)
    assert p.stdout.count("done") == 4
    p = cli("show", "subject/s1/toy_sum", "-w", finished, check=0)
    m = json.loads(p.stdout)
    assert m["schema"] == "toy_sum" and m["provenance"]["stage"] == "toy_sum"
    cli("checkout", "subject/s1/toy_frames", tmp_path / "co", "-w", finished, check=0)
    import numpy as np

    arr = np.load(tmp_path / "co" / "frames" / "000020.npy")
    assert arr.shape == (20, 16)
    assert (tmp_path / "co" / "manifest.json").exists()
    p = cli("verify", "-w", finished, check=0)
    assert "0 missing, 0 corrupt" in p.stdout
    p = cli("gc", "-w", finished, check=0)
    assert p.stdout.startswith("would delete 0 object(s)")


def test_rerun_of_finished_workspace_is_all_cache_hits(finished):
    p = cli("run", "-w", finished, check=0)
    assert "(4 cached)" in p.stdout
    events = [json.loads(ln) for ln in (finished / "logs" / "events.jsonl").read_text().splitlines()]
    last_run = events[-1]["run"]
    kinds = {e["event"] for e in events if e["run"] == last_run}
    assert "cache_miss" not in kinds and "cache_hit" in kinds


def test_init_writes_a_workspace_that_loads(tmp_path):
    (tmp_path / "cap").mkdir()
    cli("init", tmp_path / "w", "--capture", tmp_path / "cap", check=0)
    from capture_pipeline.engine import workspace as wsmod

    ws = wsmod.load(tmp_path / "w")
    assert ws.subjects["subj01"].raws["capture"] == (tmp_path / "cap").absolute()
    p = cli("init", tmp_path / "w", "--capture", tmp_path / "cap")
    assert p.returncode == 2 and "already exists" in _one_error_line(p)


@pytest.mark.browser
def test_report_of_a_workspace_opens_cleanly_in_chromium(finished, tmp_path):
    """`capture-pipeline report` renders from the store; the index and every stage page
    load from file:// with no console errors and no broken images."""
    from tests.capture_pipeline.report.cdp import Browser, find_chromium

    exe = find_chromium()
    if exe is None:
        pytest.skip("headless Chromium not found; install the Debian package 'chromium'")
    p = cli("report", "-w", finished, "--out", tmp_path / "rep", check=0)
    index = tmp_path / "rep" / "index.html"
    assert p.stdout.strip().endswith("index.html") and index.exists()
    pages = sorted((tmp_path / "rep").rglob("*.html"))
    assert len(pages) == 5  # index + 4 stage pages
    b = Browser(exe, tmp_path / "profile")
    try:
        for page in pages:
            r = b.check(page.as_uri())
            assert r["problems"] == [], (page.name, r["problems"])
    finally:
        b.close()
    assert "toy_sum" in index.read_text()


# ------------------------------------------------------------------ the store commands on a damaged store

def _corrupt(store_dir, digest: str) -> bytes:
    """Flip the last byte of an object (same size: a cache hit does not notice)."""
    p = store_dir / "objects" / digest[:2] / digest[2:]
    good = p.read_bytes()
    os.chmod(p, 0o644)
    p.write_bytes(good[:-1] + bytes([good[-1] ^ 0xFF]))
    os.chmod(p, 0o444)
    return good


def _member(ws, ref: str, name: str) -> tuple[str, str]:
    from capture_pipeline.store import Store

    st = Store(str(ws / "store"))
    aid = st.get_ref(ref)
    return aid, st.get_manifest(aid)["members"][name]["digest"]


def _fresh(tmp_path):
    d = toy_workspace(tmp_path / "w", n_frames=60, chunk=20)
    cli("run", "-w", d, check=0)
    return d


def test_gc_of_a_store_with_an_unset_optional_input(tmp_path):
    from capture_pipeline.engine.artifacts import hash_raw, write_result
    from capture_pipeline.engine.stage import Result
    from capture_pipeline.store import Store

    st = Store(str(tmp_path / "s"))
    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "f.txt").write_text("x")
    rid, _ = hash_raw(st, tmp_path / "raw", "capture")
    keep = Result(schema="texture")
    keep.file("t.bin", b"texture bytes")
    aid = write_result(st, keep, {"stage": "texture", "inputs": {"capture": rid, "gt_textures": None}})
    st.record_action("d" * 64, aid)
    st.set_ref("subject/s1/texture", aid)
    junk = Result(schema="junk")
    junk.file("y.bin", b"unreferenced")
    write_result(st, junk, {"stage": "junk", "inputs": {}})
    p = cli("gc", "--store", tmp_path / "s", check=0)
    assert p.stdout.startswith("would delete 2 object(s)"), p.stdout
    p = cli("gc", "--store", tmp_path / "s", "--yes", check=0)
    assert p.stdout.startswith("deleted 2 object(s)")
    assert st.intact(aid) and st.intact(rid)


def test_checkout_stops_on_corrupt_bytes_and_repair_recomputes(tmp_path):
    import io

    import numpy as np

    d = _fresh(tmp_path)
    _aid, dig = _member(d, "subject/s1/toy_frames", "frames/000020")
    good = _corrupt(d / "store", dig)
    p = cli("checkout", "subject/s1/toy_frames", tmp_path / "co", "-w", d)
    assert p.returncode == 3, p.stdout + p.stderr
    line = _one_error_line(p)
    assert "subject/s1/toy_frames" in line and "member 'frames/000020'" in line
    assert f"expected digest {dig}, found " in line and "checkout --repair" in line
    assert not (tmp_path / "co").exists(), "nothing written to the user's folder"
    p = cli("checkout", "subject/s1/toy_frames", tmp_path / "co", "-w", d, "--repair", check=0)
    assert "deleted the corrupt blob of artifact subject/s1/toy_frames" in p.stdout
    assert "member 'frames/000020'" in p.stdout and "recomputed" in p.stdout
    assert (d / "store" / "objects" / dig[:2] / dig[2:]).read_bytes() == good
    np.testing.assert_array_equal(np.load(tmp_path / "co" / "frames" / "000020.npy"),
                                  np.load(io.BytesIO(good)))
    cli("verify", "-w", d, check=0)


def test_verify_names_artifact_and_member_and_repair_says_what_and_exits_0(tmp_path):
    d = _fresh(tmp_path)
    _aid, dig = _member(d, "subject/s1/toy_source", "files.json")
    _corrupt(d / "store", dig)
    p = cli("verify", "-w", d, check=1)
    assert f"corrupt blob {dig[:16]}: subject/s1/toy_source (" in p.stdout
    assert "member 'files.json'" in p.stdout and "0 missing, 1 corrupt" in p.stdout
    p = cli("verify", "-w", d, "--repair", check=0)
    assert f"deleted corrupt blob {dig[:16]}" in p.stdout
    assert "deleted action entry" in p.stdout and "repaired" in p.stdout
    p = cli("verify", "-w", d, check=0)
    assert "0 missing, 0 corrupt" in p.stdout
    p = cli("run", "-w", d, check=0)
    assert "(3 cached)" in p.stdout, p.stdout  # toy_source recomputed; same bytes, so the rest hit
    cli("verify", "-w", d, check=0)
    _aid, dig2 = _member(d, "subject/s1/toy_source", "files.json")
    assert dig2 == dig


def test_a_bad_manifest_is_counted_once_and_status_says_corrupt(tmp_path):
    d = _fresh(tmp_path)
    from capture_pipeline.store import Store

    sid = Store(str(d / "store")).get_ref("subject/s1/toy_sum")
    _corrupt(d / "store", sid)
    p = cli("verify", "-w", d, check=1)
    assert "0 missing, 1 corrupt" in p.stdout
    assert f"corrupt blob {sid[:16]}: subject/s1/toy_sum ({sid[:12]}) manifest" in p.stdout
    p = cli("status", "-w", d, check=0)
    row = next(ln for ln in p.stdout.splitlines() if "toy_sum" in ln)
    assert "corrupt" in row and "stale" not in row
    cli("verify", "-w", d, "--repair", check=0)
    cli("run", "-w", d, check=0)
    p = cli("status", "-w", d, check=0)
    assert p.stdout.count("done") == 4
