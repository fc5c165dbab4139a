"""Locks between runs (capture_pipeline.store.locks): a lock file names its owner (pid, host,
run) and is removed when released; a run that waits says for whom; a stale lock of a dead
process on this host is broken, one of another host is waited for; a node that another
run finished is a cache hit, not computed or merged twice."""

from __future__ import annotations

import fcntl
import json
import logging
import os
import subprocess
import sys
import time

import pytest

from capture_pipeline.errors import StoreError
from capture_pipeline.store import Store, locks
from tests.conftest import ROOT, toy_workspace

HOLD = """
import sys, time
from capture_pipeline.store import Store, locks
locks.set_run(int(sys.argv[3]), "other")
with locks.hold(Store(sys.argv[1]), sys.argv[2], what="holder"):
    print("held", flush=True)
    time.sleep(float(sys.argv[4]))
"""


def _env():
    return dict(os.environ, CAPTURE_PIPELINE_STAGES="tests.toy_stages", CAPTURE_PIPELINE_NO_BUILTIN="1",
                PYTHONPATH=str(ROOT))


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _started(log, node: str) -> bool:
    if not log.exists():
        return False
    for ln in log.read_text().splitlines():
        try:
            e = json.loads(ln)
        except ValueError:
            continue
        if e.get("event") == "stage_start" and e.get("node") == node:
            return True
    return False


def _lock_files(store_dir) -> list:
    return sorted((store_dir / "locks").glob("*.lock")) if (store_dir / "locks").is_dir() else []


def test_lock_file_names_its_owner_and_is_removed(tmp_path):
    st = Store(str(tmp_path / "store"))
    locks.set_run(4242, "run1")
    try:
        with locks.hold(st, "ab" * 32, what="subject/s1/x"):
            files = _lock_files(tmp_path / "store")
            assert len(files) == 1
            owner = json.loads(files[0].read_text())
            assert owner["pid"] == os.getpid() and owner["host"] == locks.HOST
            assert owner["run_pid"] == 4242 and owner["run"] == "run1" and owner["what"] == "subject/s1/x"
        assert _lock_files(tmp_path / "store") == []
    finally:
        locks.set_run()


def test_a_run_leaves_no_lock_files(toy, tmp_path):
    """store/locks used to keep one file per action key ever computed."""
    from capture_pipeline.engine import workspace as wsmod
    from capture_pipeline.engine.runner import Runner

    d = toy_workspace(tmp_path)
    Runner(wsmod.load(d)).run()
    assert _lock_files(d / "store") == []


def test_a_waiting_run_says_for_whom(tmp_path, caplog):
    st = Store(str(tmp_path / "store"))
    key = "cd" * 32
    p = subprocess.Popen([sys.executable, "-c", HOLD, st.url, key, "777", "1.0"], stdout=subprocess.PIPE,
                         text=True, env=_env())
    try:
        assert p.stdout.readline().strip() == "held"
        t = time.time()
        with caplog.at_level(logging.WARNING, logger="capture_pipeline"):
            with locks.hold(st, key, what="subject/s1/toy_frames frames 0-9", timeout=60):
                waited = time.time() - t
    finally:
        p.wait(timeout=60)
    assert waited > 0.3
    assert f"subject/s1/toy_frames frames 0-9: waiting for run 777 on {locks.HOST}" in caplog.text
    assert _lock_files(tmp_path / "store") == []


def test_stale_locks(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(locks, "STALE_GRACE_S", 0.3)
    st = Store(str(tmp_path / "store"))
    key = "ef" * 32
    d = tmp_path / "store" / "locks"
    d.mkdir(parents=True)
    path = d / f"{key[:32]}.lock"

    # left by a killed run (its flock went with it): taken over at once
    path.write_text(json.dumps({"pid": _dead_pid(), "host": locks.HOST, "run_pid": 1}))
    t = time.time()
    with locks.hold(st, key, timeout=5):
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert time.time() - t < 1 and not path.exists()

    def held_by(owner: dict) -> int:
        fd = os.open(path, os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, json.dumps(owner).encode())
        return fd

    # flock still held (a leftover child kept the descriptor) but the owner on this host is dead: broken
    dead = _dead_pid()
    fd = held_by({"pid": dead, "host": locks.HOST, "run_pid": dead})
    try:
        with caplog.at_level(logging.WARNING, logger="capture_pipeline"):
            with locks.hold(st, key, what="x", timeout=10):
                pass
        assert f"x: broke the stale lock of run {dead} on {locks.HOST}" in caplog.text
    finally:
        os.close(fd)
    assert not path.exists()

    # another host's owner cannot be checked: never broken, the wait names it
    fd = held_by({"pid": dead, "host": "elsewhere.example", "run_pid": 99})
    try:
        with caplog.at_level(logging.WARNING, logger="capture_pipeline"):
            with pytest.raises(StoreError, match="still held by run 99 on elsewhere.example after 1 s"):
                with locks.hold(st, key, what="y", timeout=1.0):
                    pass
        assert "y: waiting for run 99 on elsewhere.example" in caplog.text
        assert json.loads(path.read_text())["host"] == "elsewhere.example"
    finally:
        os.close(fd)
    assert locks.sweep(st) == 1 and not path.exists()


@pytest.mark.slow
def test_second_run_waits_says_so_and_counts_the_first_runs_nodes_as_cached(tmp_path):
    d = toy_workspace(tmp_path / "ws", n_frames=40, chunk=2)
    t = (d / "workspace.toml").read_text().replace("chunk_frames = 2", "chunk_frames = 2\nsleep = 0.4")
    (d / "workspace.toml").write_text(t)
    cmd = [sys.executable, "-m", "capture_pipeline.cli", "run", "-w", str(d), "--executor", "serial"]
    log = d / "logs" / "events.jsonl"
    a = subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while not _started(log, "subject/s1/toy_frames"):  # the first run is computing chunks
            assert a.poll() is None and time.time() < deadline, a.stderr.read() if a.poll() is not None else ""
            time.sleep(0.05)
        b = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
        oa, ea = a.communicate(timeout=300)
    finally:
        if a.poll() is None:
            a.kill()
    assert a.returncode == 0 and b.returncode == 0, ea + b.stderr
    assert f"waiting for run {a.pid} on {locks.HOST}" in b.stderr
    ev = [json.loads(ln) for ln in log.read_text().splitlines()]
    runs = list(dict.fromkeys(e["run"] for e in ev if e["event"] == "run_start"))
    assert len(runs) == 2
    ends = [e["node"] for e in ev if e["event"] == "stage_end"]
    nodes = {"rig/r1/toy_rig", "subject/s1/toy_source", "subject/s1/toy_frames", "subject/s1/toy_sum"}
    assert sorted(ends) == sorted(nodes), "every node computed (and merged) exactly once"
    b_ends = [e["node"] for e in ev if e["run"] == runs[1] and e["event"] == "stage_end"]
    b_hits = {e["node"] for e in ev if e["run"] == runs[1] and e["event"] == "cache_hit"}
    assert b_hits == nodes - set(b_ends)
    assert f"4 node(s) done ({4 - len(b_ends)} cached)" in b.stdout
    assert _lock_files(d / "store") == []
