"""The rig lands in the session's world frame: session.json ``world`` ties the world to one
board pose (``X_world = R X_board + t``), as a LightStage defines its origin with a board at
the head.  On a synthetic session that frame is the ground truth's, so the calibrated
cameras must match gt/rig.json with no alignment at all: that is what lets meshes in the
studio's frame (gt/meshes, a tracker's output) be textured with the calibrated rig."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture_pipeline.engine.testing import DirFolder
from capture_pipeline.errors import InputError

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def data():
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    # the demo test's capture (tests/capture_pipeline/test_demo.py): rendered once for both
    return cached_synth(frames=2, scale=0.125, cameras=24, seed=7, texture_size=1024,
                        audio=str(speech_wav()))


def _centre(c):
    return -np.asarray(c["R"]).T @ np.asarray(c["t"])


def test_calibrated_rig_is_in_the_ground_truth_world_frame(data):
    """With no alignment, camera centres are within 2 mm of GT and the head's vertices
    (gt/tracking.npz, frame 0) project within 0.5 px (RMS per camera, 1/8 scale) of where
    the GT cameras put them: what texturing needs.  (Optical axes alone may differ by a
    few tenths of a degree, traded against the principal point; see issue 4's notes.)"""
    from calib.stage import Config, run
    from capture_pipeline.geometry.camera import project

    r = run({"session": DirFolder(data / "session")}, Config(cross_validate=False))
    rig = json.loads(r._members["rig.json"]["data"])
    gt = json.loads((data / "gt" / "rig.json").read_text())["cameras"]
    X = np.load(data / "gt" / "tracking.npz")["vertices"][0].astype(np.float64)
    d_mm, d_px = [], []
    for cid, c in rig["cameras"].items():
        g = gt[cid]
        d_mm.append(np.linalg.norm(_centre(c) - _centre(g)))
        a, _ = project(X, np.asarray(c["K"]), np.asarray(c["dist"]), np.asarray(c["R"]), np.asarray(c["t"]))
        b, _ = project(X, np.asarray(g["K"]), np.asarray(g["dist"]), np.asarray(g["R"]), np.asarray(g["t"]))
        W, H = g["image_size"]
        inside = (b[:, 0] >= 0) & (b[:, 0] < W) & (b[:, 1] >= 0) & (b[:, 1] < H)
        d_px.append(float(np.sqrt(np.mean(np.sum((a[inside] - b[inside]) ** 2, axis=1)))))
    assert max(d_mm) < 2.0, d_mm
    assert max(d_px) < 0.5, d_px
    assert rig["world"].startswith("board pose")
    # the demo's session (issue 15 item 8): a newcomer's first report carries no red figure
    # that means nothing: boards out of frame no longer count against the detection fraction
    # (it read 0.25 < 0.3), and the chart, present here, is optional information anyway
    red = {k: m.value for k, m in r.metrics.items() if m.ok is False}
    assert not red, red
    assert r.metrics["detection_fraction_min"].value >= 0.3


def test_world_pose_without_images_is_an_error(data, tmp_path):
    """A world board pose that no camera has an image of gives one line naming it, before
    any detection (the same session's calibration takes ~20 s); a malformed world pose, at
    load."""
    import shutil

    from calib.stage import Config, run

    s = tmp_path / "session"
    shutil.copytree(data / "session", s)
    meta = json.loads((s / "session.json").read_text())
    meta["world"]["board_pose"] = 999
    (s / "session.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=r"world.board_pose: pose 999 has no image in any camera "
                                         r"\(no charuco/<camera>/000999"):
        run({"session": DirFolder(s)}, Config(cross_validate=False))
    meta["world"]["world_from_board"] = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
    (s / "session.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="'world' must be"):
        run({"session": DirFolder(s)}, Config(cross_validate=False))
