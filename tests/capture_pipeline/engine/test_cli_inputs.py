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


def test_init_gt_textures_writes_the_subjects_key(tmp_path):
    """`init --gt-textures DIR` puts the subject's `gt_textures` (the texture stage's
    optional ground truth) in workspace.toml, absolute, and the workspace loads with it;
    a folder that does not exist is refused like every other path."""
    import tomllib

    from capture_pipeline.engine import workspace as wsmod

    cap, gt = tmp_path / "cap", tmp_path / "gt" / "textures"
    cap.mkdir()
    gt.mkdir(parents=True)
    p = cli("init", tmp_path / "w", "--capture", cap, "--gt-textures", gt)
    assert p.returncode == 0, p.stdout + p.stderr
    doc = tomllib.loads((tmp_path / "w" / "workspace.toml").read_text())
    assert doc["subjects"]["subj01"]["gt_textures"] == str(gt.absolute())
    assert wsmod.load(tmp_path / "w").subjects["subj01"].raws["gt_textures"] == gt.absolute()
    p = cli("init", tmp_path / "w2", "--capture", cap, "--gt-textures", tmp_path / "nope")
    assert p.returncode == 2
    assert "[subjects.subj01].gt_textures (--gt-textures): path" in _one_error_line(p)
