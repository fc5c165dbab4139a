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
