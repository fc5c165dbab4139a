"""Bad command-line and workspace input: one line on stderr and exit 2, nothing run or
written (`--workers -1`, an empty workspace, a subject's unknown stage, `init` with a path
that does not exist)."""

from __future__ import annotations

import pytest

from tests.capture_pipeline.engine.test_cli import _one_error_line, cli
from tests.conftest import store_snapshot, toy_workspace


@pytest.mark.parametrize("case", ["negative_workers", "empty_workspace", "unknown_subject_stage"])
def test_bad_input_one_line_exit_2(tmp_path, case):
    """`--workers -1` was a traceback, an empty workspace "ran" with exit 0 and "0 node(s)
    done", and a subject's unknown stage named no known stages."""
    ws = tmp_path / "ws"
    if case == "negative_workers":
        toy_workspace(ws)
        args = ["run", "-w", ws, "--executor", "process", "--workers", "-1"]
        expect = "--workers: expected an integer >= 0 (0 = every core), found -1"
    elif case == "empty_workspace":
        ws.mkdir()
        (ws / "workspace.toml").write_text("[workspace]\nstore = 'store'\n")
        args = ["run", "-w", ws]
        expect = "workspace.toml: nothing to run: no [rigs.<id>] or [subjects.<id>] in it"
    else:
        toy_workspace(ws, extra="[subjects.s1.stages.nope]\nx = 1\n")
        args = ["run", "-w", ws]
        expect = ("workspace.toml [subjects.s1.stages.nope]: unknown stage 'nope';"
                  " known stages: toy_frames, toy_rig, toy_source, toy_sum")
    p = cli(*args)
    assert p.returncode == 2, p.stdout + p.stderr
    assert expect in _one_error_line(p)
    assert store_snapshot(ws / "store") == {}, "nothing ran"


def test_init_refuses_paths_that_do_not_exist(tmp_path):
    p = cli("init", tmp_path / "w", "--capture", tmp_path / "nope")
    assert p.returncode == 2, p.stdout + p.stderr
    line = _one_error_line(p)
    assert "not written: [subjects.subj01].capture (--capture): path" in line and "nope' does not exist" in line
    assert not (tmp_path / "w" / "workspace.toml").exists()
