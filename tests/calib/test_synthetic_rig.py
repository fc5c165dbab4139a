"""The calibrate stage on the simulator's 24-camera rig at 1/4 scale, noise on (issue 4
"Must show"), against the simulator's ground truth (gt/rig.json): reprojection RMS,
camera centres and orientations after removing the gauge by a rigid transform (no scale),
focal lengths, distortion over the image, colour after correction; the QA report holds
every figure and table the issue lists.  Then bad sessions made from the same images:
each fails with one line naming the camera(s) and the cause."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from calib.evaluate import rig_errors, summary
from calib.stage import Config, run
from capture_pipeline import thresholds as TH
from capture_pipeline.engine.testing import DirFolder, run_stage
from capture_pipeline.errors import InputError

#: Issue 4's synthetic rig: 24 cameras, 1/4 of the 4096x3000 sensor, one frame.
SYNTH = dict(frames=1, scale=0.25, cameras=24, seed=0, texture_size=512, calib_views=80)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def data():
    """The cached capture; ``CALIB_TEST_SYNTH_DIR`` may name one rendered earlier with the
    same parameters (while the simulator's code changes under development, every edit
    of fixtures/ means a new ~15 min render)."""
    if os.environ.get("CALIB_TEST_SYNTH_DIR"):
        return Path(os.environ["CALIB_TEST_SYNTH_DIR"])
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**SYNTH, audio=speech_wav())


@pytest.fixture(scope="module")
def calibrated(data, tmp_path_factory):
    """The stage run through the engine (store, manifest, QA), cross-validation on."""
    store = tmp_path_factory.mktemp("store")
    return run_stage("calibrate", {"session": data / "session"}, store)


def _errors(calibrated, data):
    rig = calibrated.json("rig.json")
    gt = json.loads((data / "gt" / "rig.json").read_text())
    assert set(rig["cameras"]) == set(gt["cameras"]) and len(gt["cameras"]) == 24
    errs = rig_errors(rig, gt)
    s = summary(errs)
    worst = {k: max(errs, key=lambda c: abs(errs[c][k])) for k in s}
    return rig, errs, s, worst


def test_geometry_matches_ground_truth(calibrated, data):
    """RMS <= 0.3 px per camera; centres within 1 mm of GT after a rigid gauge alignment
    (no scale: metric from the board); fx, fy within 0.1 %."""
    rig, errs, s, worst = _errors(calibrated, data)
    rms = {c: v["rms_px"] for c, v in rig["cameras"].items()}
    assert max(rms.values()) <= TH.CALIB_SYNTH_RMS_MAX_PX, rms
    assert s["centre_mm"] <= TH.CALIB_SYNTH_CENTRE_MAX_MM, (s, worst)
    assert max(s["fx_rel"], s["fy_rel"]) <= TH.CALIB_SYNTH_FOCAL_REL_MAX, (s, worst)


def test_orientation_and_distortion_match_ground_truth(calibrated, data):
    """Orientations within 0.02 deg of GT after the rigid gauge alignment, and the
    estimated distortion displacing no pixel of the image by 0.2 px or more against the
    true one (issue 4).  Both need a session that covers every camera's whole image in
    many tilted views (fixtures/calib_session.py): with these long lenses a principal
    point error is undone by a camera rotation of the same angle, and only views over
    the image's edges and corners tell them apart."""
    _, errs, s, worst = _errors(calibrated, data)
    assert s["angle_deg"] <= TH.CALIB_SYNTH_ANGLE_MAX_DEG, (s, worst)
    assert s["distortion_px_max"] < TH.CALIB_SYNTH_DISTORTION_MAX_PX, (s, worst)


def test_errors_agree_with_reported_uncertainty(calibrated, data):
    """What the calibration does not pin down it says it does not: every camera's
    principal-point error against GT is within 4 reported standard deviations
    (calibration.json intrinsics_std, from the BA covariance), and the mean squared
    z-score is that of a Gaussian (< 3); the reported (mrcal-style) projection
    uncertainty stays under its threshold because projection is what is well determined."""
    _, errs, _, _ = _errors(calibrated, data)
    std = calibrated.json("calibration.json")["intrinsics_std"]
    z = np.array([[errs[c]["cx_px"] / std[c][2], errs[c]["cy_px"] / std[c][3]] for c in errs])
    assert np.abs(z).max() <= 4.0, z
    assert np.mean(z ** 2) < 3.0, z
    m = calibrated.manifest["qa"]["metrics"]["uncertainty_px_max"]
    assert m["threshold"] == TH.CALIB_UNCERTAINTY_MAX_PX and m["ok"], m


def test_colour_after_correction(calibrated):
    """Mean CIEDE2000 to the chart reference <= 1.5 for every camera and <= 1.0 between
    any two cameras after correction; correction improves on the raw camera colours."""
    m = calibrated.manifest["qa"]["metrics"]
    assert m["delta_e_after_max"]["value"] <= TH.CALIB_DE_REFERENCE_MAX and m["delta_e_after_max"]["ok"]
    assert m["delta_e_between_max"]["value"] <= TH.CALIB_DE_BETWEEN_MAX and m["delta_e_between_max"]["ok"]
    assert "colour_missing" not in m
    rows = calibrated.json("qa/tables.json")["colour"]["rows"]
    assert len(rows) == 24 and all(r["de_after_mean"] < r["de_before_mean"] for r in rows)
    rig = calibrated.json("rig.json")
    assert all(not np.allclose(c["colour_matrix"], np.c_[np.eye(3), np.zeros(3)]) for c in rig["cameras"].values())


def test_report_has_every_figure_and_flag(calibrated):
    """The QA report: per camera RMS, used/rejected, residual histogram and vectors,
    coverage, uncertainty map; rig 3-D picture and camera graph; colour patches and
    CIEDE2000 table; metrics carry their thresholds (shown red when exceeded)."""
    members = set(calibrated.members())
    for fig in ("residual_histogram", "residual_vectors", "coverage", "uncertainty", "rig_3d",
                "camera_graph", "colour_patches"):
        assert f"qa/figures/{fig}.png" in members, fig
    m = calibrated.manifest["qa"]["metrics"]
    for key, th in (("rms_px_max", TH.CALIB_RMS_MAX_PX), ("uncertainty_px_max", TH.CALIB_UNCERTAINTY_MAX_PX),
                    ("crossval_px_max", TH.CALIB_CROSSVAL_MAX_PX), ("delta_e_after_max", TH.CALIB_DE_REFERENCE_MAX),
                    ("delta_e_between_max", TH.CALIB_DE_BETWEEN_MAX)):
        assert m[key]["threshold"] == th, (key, m[key])
        assert m[key]["ok"] == (m[key]["value"] <= th), (key, m[key])
    assert all(f"rms_px/cam{i:02d}" in m for i in range(24))
    tables = calibrated.json("qa/tables.json")
    assert {"cameras", "rejected", "colour"} <= set(tables)
    assert [r["camera"] for r in tables["cameras"]["rows"]] == [f"cam{i:02d}" for i in range(24)]
    assert {"rms_px", "used", "rejected", "uncertainty_px", "crossval_px"} <= set(tables["cameras"]["rows"][0])
    details = calibrated.json("calibration.json")
    assert set(details["used_views"]) == {f"cam{i:02d}" for i in range(24)}
    assert all(v >= 4 for v in details["used_views"].values())


# ---------------------------------------------------------------- bad sessions

def _subset(data, tmp_path, cams=("cam00", "cam01", "cam02")):
    """A session of three neighbouring cameras copied from the synthetic one, with only
    the shared board poses (the simulator's first N_SHARED, which several cameras see;
    the close coverage poses after them would only make these tests slower)."""
    from fixtures.calib_session import N_SHARED

    out = tmp_path / "s"
    for c in cams:
        shutil.copytree(data / "session" / "colorchecker" / c, out / "colorchecker" / c)
        (out / "charuco" / c).mkdir(parents=True)
        for f in sorted((data / "session" / "charuco" / c).iterdir()):
            if int(f.stem) < N_SHARED:
                shutil.copy(f, out / "charuco" / c / f.name)
    s = json.loads((data / "session" / "session.json").read_text())
    s["cameras"] = list(cams)
    (out / "session.json").write_text(json.dumps(s))
    return out, s


FAST = Config(cross_validate=False)


def test_wrong_dictionary_names_cameras_and_cause(data, tmp_path):
    out, s = _subset(data, tmp_path)
    s["board"]["dictionary"] = "DICT_4X4_250"
    (out / "session.json").write_text(json.dumps(s))
    with pytest.raises(InputError, match=r"cameras cam00, cam01, cam02: the board was not detected in any image; "
                                         r"check the board spec .*DICT_4X4_250.*no ChArUco markers"):
        run({"session": DirFolder(out)}, FAST)


def test_wrong_square_size_names_cameras_and_cause(data, tmp_path):
    """square_mm 34 instead of 30 (markers 20 mm): the markers sit where a 30 mm board
    puts them, not where the spec says."""
    out, s = _subset(data, tmp_path)
    assert s["board"]["square_mm"] == 30.0 and s["board"]["marker_mm"] == 20.0
    s["board"]["square_mm"] = 34.0
    (out / "session.json").write_text(json.dumps(s))
    with pytest.raises(InputError, match=r"cameras cam00, cam01, cam02: the board was not detected in any image; "
                                         r"check the board spec .*square 34.0 mm.*marker corners disagree"):
        run({"session": DirFolder(out)}, FAST)


def test_camera_that_never_sees_the_board(data, tmp_path):
    """cam02's board images replaced by its chart image: it never sees the board."""
    out, _ = _subset(data, tmp_path)
    chart = (out / "colorchecker" / "cam02" / "000000.png").read_bytes()
    for f in (out / "charuco" / "cam02").iterdir():
        f.write_bytes(chart)
    n = len(list((out / "charuco" / "cam02").iterdir()))
    with pytest.raises(InputError, match=rf"camera cam02: board found in 0 of {n} images, need 4"):
        run({"session": DirFolder(out)}, FAST)


def test_unreadable_image_names_camera_and_file(data, tmp_path):
    out, _ = _subset(data, tmp_path)
    f = sorted((out / "charuco" / "cam01").iterdir())[1]
    f.write_bytes(f.read_bytes()[:200])
    with pytest.raises(InputError, match=rf"camera cam01: unreadable image: .*charuco/cam01/{f.name}"):
        run({"session": DirFolder(out)}, FAST)


def test_chart_not_found_names_camera(data, tmp_path):
    out, _ = _subset(data, tmp_path)
    board = sorted((out / "charuco" / "cam01").iterdir())[0].read_bytes()
    (out / "colorchecker" / "cam01" / "000000.png").write_bytes(board)
    with pytest.raises(InputError, match=r"camera cam01: no ColorChecker found in .*colorchecker/cam01/000000.png"):
        run({"session": DirFolder(out)}, FAST)
