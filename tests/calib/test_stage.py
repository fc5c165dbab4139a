"""The calibrate stage on session folders: bad input fails with one line naming the
camera and the cause; a run through the engine (capture_pipeline.engine.testing.run_stage)
stores the rig and its exports."""

import json
import shutil

import numpy as np
import pytest

from calib.stage import Config, run
from capture_pipeline.engine.testing import DirFolder
from capture_pipeline.errors import InputError
from tests.calib.test_realdata import make_session

FAST = Config(cross_validate=False)


def _edit_session(path, **changes):
    s = json.loads((path / "session.json").read_text())
    s.update(changes)
    (path / "session.json").write_text(json.dumps(s))


def test_camera_that_never_sees_the_board(tmp_path):
    sess = make_session(tmp_path)
    _edit_session(sess, cameras=["left", "right", "top"])
    with pytest.raises(InputError, match=r"camera top: never sees the board"):
        run({"session": DirFolder(sess)}, FAST)


def test_camera_whose_images_show_no_board(tmp_path):
    sess = make_session(tmp_path)
    (sess / "charuco" / "top").mkdir()
    blank = (np.full((480, 640), 128, np.uint8))
    import cv2
    for k in range(5):
        cv2.imwrite(str(sess / "charuco" / "top" / f"{k:06d}.png"), blank)
    _edit_session(sess, cameras=["left", "right", "top"])
    with pytest.raises(InputError, match=r"camera top: board found in 0 of 5 images.*no 9x6 chessboard found"):
        run({"session": DirFolder(sess)}, FAST)


def test_wrong_board_spec_names_cameras_and_spec(tmp_path):
    sess = make_session(tmp_path)
    _edit_session(sess, board={"type": "chessboard", "squares_x": 12, "squares_y": 7, "square_mm": 25.0})
    with pytest.raises(InputError, match=r"cameras left, right: the board was not detected in any image; "
                                         r"check the board spec"):
        run({"session": DirFolder(sess)}, FAST)


def test_unknown_dictionary_is_a_spec_error(tmp_path):
    sess = make_session(tmp_path)
    _edit_session(sess, board={"type": "charuco", "squares_x": 10, "squares_y": 7, "square_mm": 25.0,
                               "marker_mm": 18.0, "dictionary": "DICT_9X9_1"})
    with pytest.raises(InputError, match=r"board.dictionary: unknown ArUco dictionary 'DICT_9X9_1'"):
        run({"session": DirFolder(sess)}, FAST)


def test_unreadable_image_names_camera_and_file(tmp_path):
    sess = make_session(tmp_path)
    (sess / "charuco" / "right" / "000003.jpg").write_bytes(b"not a jpeg at all")
    with pytest.raises(InputError, match=r"camera right: unreadable image: .*charuco/right/000003.jpg"):
        run({"session": DirFolder(sess)}, FAST)


def test_wrong_image_size_is_reported(tmp_path):
    sess = make_session(tmp_path)
    _edit_session(sess, resolution=[1280, 960])
    with pytest.raises(InputError, match=r"camera left: charuco/left/000000.jpg is 640x480, "
                                         r"session.json says 1280x960"):
        run({"session": DirFolder(sess)}, FAST)


def test_cameras_sharing_no_pose_are_named(tmp_path):
    sess = make_session(tmp_path)
    d = sess / "charuco" / "right"
    for f in sorted(d.iterdir()):
        f.rename(d / f"{int(f.stem) + 100:06d}.jpg")
    with pytest.raises(InputError, match=r"cameras right share no board pose with the rest of the rig"):
        run({"session": DirFolder(sess)}, FAST)


def test_rejected_views_are_listed_with_reason(tmp_path):
    """A view of the wrong board pose is rejected and listed with its reason.  It can only
    be attributed to one camera when the pose has a third view: camera ``left_b`` holds
    copies of the left images (a second camera at the left one's place), so pose 7 is seen
    by left, left_b and right, and right's view is the odd one out."""
    sess = make_session(tmp_path, copies={"left_b": "left"})
    # Overwrite one right image with a left one of another pose: the chessboard is found
    # but it is the wrong board pose, so its corners disagree with the other two views.
    shutil.copy(sess / "charuco" / "left" / "000004.jpg", sess / "charuco" / "right" / "000007.jpg")
    r = run({"session": DirFolder(sess)}, FAST)
    rows = r.tables["rejected"]["rows"]
    assert [(row["camera"], row["pose"]) for row in rows] == [("right", 7)], rows
    assert "inconsistent with the other cameras' views of pose 7" in rows[0]["reason"]
    assert r.metrics["rms_px_max"].value < 0.3
    assert r.metrics["detections_rejected"].value == 1


def test_two_views_that_disagree_are_both_rejected(tmp_path):
    """With only two views of a pose, nothing says which one is wrong: both are rejected
    (and listed), and the rest of the calibration is unharmed."""
    sess = make_session(tmp_path)
    shutil.copy(sess / "charuco" / "left" / "000004.jpg", sess / "charuco" / "right" / "000007.jpg")
    r = run({"session": DirFolder(sess)}, FAST)
    rows = r.tables["rejected"]["rows"]
    assert sorted((row["camera"], row["pose"]) for row in rows) == [("left", 7), ("right", 7)], rows
    assert all("inconsistent with the other cameras' views of pose 7" in row["reason"] for row in rows)
    assert r.metrics["rms_px_max"].value < 0.3


def test_stage_runs_through_the_engine(tmp_path):
    from capture_pipeline.engine.testing import run_stage
    sess = make_session(tmp_path / "s")
    view = run_stage("calibrate", raws={"session": sess}, store=tmp_path / "store",
                     overrides={"calibrate": {"cross_validate": False}})
    assert view.manifest is not None
    rig = view.json("rig.json")
    assert set(rig["cameras"]) == {"left", "right"}
    assert "colmap/cameras.txt" in view.members()


_CHARUCO = {"type": "charuco", "squares_x": 12, "squares_y": 9, "square_mm": 30.0, "marker_mm": 22.0}


@pytest.mark.parametrize("key, value, match", [
    ("squares_x", 12.7, r"board.squares_x: expected an integer, found 12.7 \(float\)"),
    ("squares_y", "9", r"board.squares_y: expected an integer, found '9' \(str\)"),
    ("squares_x", True, r"board.squares_x: expected an integer, found True \(bool\)"),
    ("squares_x", 2, r"board.squares_x: expected an integer >= 3 \(squares, not corners\), found 2"),
    ("square_mm", "30", r"board.square_mm: expected a number, found '30' \(str\)"),
    ("square_mm", 0, r"board.square_mm: expected a number > 0, found 0"),
    ("marker_mm", "22", r"board.marker_mm: expected a number, found '22' \(str\)"),
    ("dictionary", 5, r"board.dictionary: expected an ArUco dictionary name, found 5"),
    ("legacy_pattern", "false", r"board.legacy_pattern: expected true or false, found 'false'"),
    ("squares_x", None, r"board.squares_x: expected an integer, found None"),
])
def test_board_fields_are_type_checked_not_cut(tmp_path, key, value, match):
    """squares_x = 12.7 used to become 12; every board field names itself and the value."""
    sess = make_session(tmp_path)
    _edit_session(sess, board={**_CHARUCO, key: value})
    with pytest.raises(InputError, match=r"session.json board\." + match.split("board.", 1)[1]):
        run({"session": DirFolder(sess)}, FAST)


def test_missing_board_field_is_named(tmp_path):
    sess = make_session(tmp_path)
    _edit_session(sess, board={k: v for k, v in _CHARUCO.items() if k != "square_mm"})
    with pytest.raises(InputError, match=r"session.json board.square_mm: required field is missing"):
        run({"session": DirFolder(sess)}, FAST)


def test_chart_must_be_an_object(tmp_path):
    sess = make_session(tmp_path)
    _edit_session(sess, chart="classic")
    with pytest.raises(InputError, match=r"session.json: 'chart' must be an object .*found 'classic'"):
        run({"session": DirFolder(sess)}, FAST)
