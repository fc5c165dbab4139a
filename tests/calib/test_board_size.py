"""Boards too small to detect (issue 16 item 9): the calibrate stage's error says how many
pixels a board square spans in the session's images and how many the detector needs
(thresholds.CALIB_CHARUCO_MIN_SQUARE_PX), on the simulator's session at 1/16 scale (the
size the format docs use in their examples), whose ~14-18 px squares no view passes."""

from __future__ import annotations

import json
import shutil

import pytest

from calib.stage import Config, run
from calib.targets import BoardSpec, min_square_px
from capture_pipeline import thresholds as TH
from capture_pipeline.engine.testing import DirFolder
from capture_pipeline.errors import InputError

FAST = Config(cross_validate=False)


@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    """cam00 and cam01 of the simulator's shared small capture (tests/fixtures' SMALL:
    6 cameras at 1/16 scale, cached), so the failing detection is quick."""
    from fixtures.cache import cached_synth
    from tests.fixtures.conftest import small_params

    src = cached_synth(**small_params()) / "session"
    out = tmp_path_factory.mktemp("small") / "session"
    cams = ["cam00", "cam01"]
    for c in cams:
        shutil.copytree(src / "charuco" / c, out / "charuco" / c)
        shutil.copytree(src / "colorchecker" / c, out / "colorchecker" / c)
    s = json.loads((src / "session.json").read_text())
    s["cameras"] = cams
    s.pop("world", None)
    (out / "session.json").write_text(json.dumps(s))
    return out


def test_too_small_squares_name_their_size_and_the_need(small_session):
    """Every image rejected: the one-line error names the cameras, the squares' size in
    pixels (measured on upscaled images, 13-18 px at this scale) and the 28 px needed."""
    need = f"{TH.CALIB_CHARUCO_MIN_SQUARE_PX:.0f}"
    with pytest.raises(InputError, match=r"cameras cam00, cam01: the board was not detected in any image: "
                                         r"its squares span about 1[2-9]\.\d px in these images .*"
                                         rf"the ChArUco detector needs >= {need} px") as e:
        run({"session": DirFolder(small_session)}, FAST)
    assert "\n" not in str(e.value)
    assert "square 30.0 mm" in str(e.value)


def test_min_square_px_has_opencvs_perimeter_floor_on_large_images():
    """The measured limit on small images; on a full 4096 px sensor OpenCV's marker
    perimeter floor (3 % of the larger side) binds: 46 px squares for 2/3-square markers."""
    spec = BoardSpec.from_json({"type": "charuco", "squares_x": 12, "squares_y": 9, "square_mm": 30.0,
                                "marker_mm": 20.0})
    assert min_square_px(spec, (256, 188)) == TH.CALIB_CHARUCO_MIN_SQUARE_PX
    assert min_square_px(spec, (4096, 3000)) == pytest.approx(0.03 * 4096 / 4 * 1.5)
    chess = BoardSpec.from_json({"type": "chessboard", "squares_x": 10, "squares_y": 7, "square_mm": 25.0})
    assert min_square_px(chess, (4096, 3000)) == TH.CALIB_CHESSBOARD_MIN_SQUARE_PX
