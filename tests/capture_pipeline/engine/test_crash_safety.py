"""Crash safety: SIGKILL at random moments, rerun, and the result equals an uninterrupted
run's with ``verify`` clean; two runs at once on one workspace cooperate."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from capture_pipeline.store import verify
from tests.conftest import ROOT, toy_workspace


def _ws(tmp, name):
    # 12 chunks of 10 frames, 200k floats a frame (8 MB a chunk): writes take real time
    d = toy_workspace(tmp / name, n_frames=120, chunk=10)
    t = (d / "workspace.toml").read_text().replace("chunk_frames = 10",
                                                    "chunk_frames = 10\nsize = 200000\nsleep = 0.02")
    (d / "workspace.toml").write_text(t)
    return d


def _env():
    return dict(os.environ, CAPTURE_PIPELINE_STAGES="tests.toy_stages", CAPTURE_PIPELINE_NO_BUILTIN="1",
                PYTHONPATH=str(ROOT))


def _cmd(d, executor="serial"):
    return [sys.executable, "-m", "capture_pipeline.cli", "run", "-w", str(d), "--executor", executor, "--workers", "2"]


def _final_ids(d):
    from capture_pipeline.store import Store

    st = Store(str(d / "store"))
    return {k: v for k, v in st.refs().items()}, st


@pytest.mark.slow
def test_twenty_sigkills_then_rerun_equals_uninterrupted(tmp_path):
    ref = _ws(tmp_path, "ref")
    subprocess.run(_cmd(ref), env=_env(), check=True, capture_output=True, timeout=300)
    ref_ids, _ = _final_ids(ref)
    rng = np.random.default_rng(20)
    kills = 0
    for i in range(20):
        d = _ws(tmp_path, f"killed{i}")
        ex = "process" if i % 4 == 3 else "serial"
        p = subprocess.Popen(_cmd(d, ex), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        time.sleep(float(rng.uniform(0.2, 2.2)))
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)  # the run and its workers, wherever they are
            kills += 1
        p.wait()
        p = subprocess.run(_cmd(d), env=_env(), capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr
        ids, st = _final_ids(d)
        assert ids == ref_ids, f"trial {i}"
        rep = verify(st)
        assert rep.ok, (i, rep)
    assert kills >= 15, "the toy run was too short to be killed mid-way"


@pytest.mark.slow
def test_two_concurrent_runs_cooperate(tmp_path):
    ref = _ws(tmp_path, "ref")
    subprocess.run(_cmd(ref), env=_env(), check=True, capture_output=True, timeout=300)
    ref_ids, _ = _final_ids(ref)
    d = _ws(tmp_path, "both")
    a = subprocess.Popen(_cmd(d), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    b = subprocess.Popen(_cmd(d), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    oa, ea = a.communicate(timeout=300)
    ob, eb = b.communicate(timeout=300)
    assert a.returncode == 0 and b.returncode == 0, ea + eb
    ids, st = _final_ids(d)
    assert ids == ref_ids and verify(st).ok
    # each chunk computed once: the second run waited on the lock and found the first's result
    ev = [json.loads(ln) for ln in (d / "logs" / "events.jsonl").read_text().splitlines()]
    assert len([e for e in ev if e["event"] == "stage_end" and e["node"] == "subject/s1/toy_frames"]) <= 2


def _proc_table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state) of every process (Linux /proc)."""
    out = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat", "rb") as f:
                    rest = f.read().rsplit(b")", 1)[1].split()
            except (OSError, IndexError):
                continue
            out[int(name)] = (int(rest[1]), rest[0].decode())
    return out


def _descendants(pid: int) -> set[int]:
    table = _proc_table()
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for c, (pp, _) in table.items():
            if pp == p and c not in found:
                found.add(c)
                todo.append(c)
    return found


def _alive(pid: int) -> bool:
    st = _proc_table().get(pid)
    return st is not None and st[1] not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("how", ["pdeathsig", "watchdog"])
def test_sigkill_of_a_process_run_leaves_no_worker(tmp_path, how):
    """The process pool's workers (and multiprocessing's helper) used to outlive a SIGKILLed
    parent for minutes; now they die with it: by the parent-death signal, and by the
    watchdog alone where there is none (CAPTURE_PIPELINE_NO_PDEATHSIG)."""
    d = toy_workspace(tmp_path / "ws", n_frames=40, chunk=2)
    t = (d / "workspace.toml").read_text().replace("chunk_frames = 2", "chunk_frames = 2\nsleep = 0.5")
    (d / "workspace.toml").write_text(t)
    log = d / "logs" / "events.jsonl"
    env = dict(_env(), **({"CAPTURE_PIPELINE_NO_PDEATHSIG": "1"} if how == "watchdog" else {}))
    p = subprocess.Popen(_cmd(d, "process"), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    pids: set[int] = set()
    try:
        deadline = time.time() + 120
        while not (log.exists() and '"chunk_done"' in log.read_text()):  # workers are computing chunks
            assert p.poll() is None, "the run ended before it could be killed"
            assert time.time() < deadline, "no chunk finished in 120 s"
            time.sleep(0.05)
        pids = _descendants(p.pid)
        assert len(pids) >= 2, pids
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        t0 = time.time()
        while time.time() - t0 < 5 and any(_alive(x) for x in pids):
            time.sleep(0.1)
        left = sorted(x for x in pids if _alive(x))
        assert not left, f"processes {left} outlived the killed run"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        for x in pids:
            if _alive(x):
                os.kill(x, signal.SIGKILL)
