"""Calibration on real images nobody on this project made (OpenCV's sample data).

Checks: left01..14 intrinsics against OpenCV's published calibration; the stereo pairs
as a two-camera rig against cv2.stereoCalibrate; the ChArUco shot's 24 corners; the
ColorChecker photo's patches against OpenCV's measured values.
"""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib import colour as col
from calib.intrinsics import calibrate_intrinsics
from calib.stage import Config, calibrate_session, run
from calib.targets import BoardSpec, detect
from capture_pipeline import thresholds as TH
from capture_pipeline.engine.testing import DirFolder

DATA = Path(__file__).resolve().parents[1] / "data" / "realdata" / "opencv_samples"
CHESS = BoardSpec("chessboard", 10, 7, 25.0)  # 9x6 inner corners, 25 mm squares


def published_left():
    fs = cv2.FileStorage(str(DATA / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    return fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat().ravel()


def stereo_pairs():
    fs = cv2.FileStorage(str(DATA / "stereo_calib.xml"), cv2.FILE_STORAGE_READ)
    names = [fs.getNode("imagelist").at(i).string() for i in range(fs.getNode("imagelist").size())]
    return list(zip(names[0::2], names[1::2]))


def make_session(tmp: Path, sides=("left", "right"), copies: dict | None = None) -> Path:
    """A calibration session folder over the stereo pairs (pose k = pair k).  ``copies``
    adds cameras whose images are another side's (``{"left_b": "left"}``): a second
    camera at the same place, so that a board pose has three views."""
    copies = copies or {}
    for k, pair in enumerate(stereo_pairs()):
        for side, name in zip(("left", "right"), pair):
            targets = ([side] if side in sides else []) + [c for c, src in copies.items() if src == side]
            for cam in targets:
                (tmp / "charuco" / cam).mkdir(parents=True, exist_ok=True)
                shutil.copy(DATA / name, tmp / "charuco" / cam / f"{k:06d}.jpg")
    (tmp / "session.json").write_text(json.dumps({
        "format": "lightstage-calibration-session", "format_version": 1, "cameras": list(sides) + list(copies),
        "resolution": [640, 480], "transfer": "srgb", "bit_depth": 8, "board": CHESS.to_json()}))
    return tmp


def test_left_intrinsics_match_opencv_published(tmp_path):
    """fx, fy within 0.5 % and cx, cy within 2 px of left_intrinsics.yml; RMS <= 0.45 px."""
    K_pub, _ = published_left()
    rig, sol, ex = calibrate_session(DirFolder(make_session(tmp_path, ("left",))), Config(cross_validate=False))
    K = np.array(rig["cameras"]["left"]["K"])
    assert len(ex["dets"][0]) == 13 and not ex["rejected"]
    assert abs(K[0, 0] / K_pub[0, 0] - 1) < TH.CALIB_REAL_FOCAL_REL_MAX
    assert abs(K[1, 1] / K_pub[1, 1] - 1) < TH.CALIB_REAL_FOCAL_REL_MAX
    assert abs(K[0, 2] - K_pub[0, 2]) < TH.CALIB_REAL_PRINCIPAL_MAX_PX
    assert abs(K[1, 2] - K_pub[1, 2]) < TH.CALIB_REAL_PRINCIPAL_MAX_PX
    assert rig["cameras"]["left"]["rms_px"] <= TH.CALIB_REAL_RMS_MAX_PX


def test_published_focal_is_pulled_up_by_left02():
    """Why our fx sits ~0.4 % below the published 535.92: OpenCV's sample recipe (23x23
    cornerSubPix window, loose stop) reproduces 535.92 exactly, with left02 at 1.18 px
    view error; our detector finds left02 as clean as the rest (< 0.3 px), and the same
    recipe without left02 gives a focal within 0.2 % of ours."""
    files = sorted(DATA.glob("left*.jpg"))
    objs, ours, recipe = [], [], []
    for f in files:
        g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        d = detect(g, CHESS)
        objs.append(CHESS.object_points()[d.ids])
        ours.append(d.corners)
        ok, c = cv2.findChessboardCorners(g, (9, 6), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        cv2.cornerSubPix(g, c, (11, 11), (-1, -1), (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1))
        recipe.append(c.reshape(-1, 2))
    o32 = [o.astype(np.float32) for o in objs]
    rms, K, _, _, _, _, _, per_view = cv2.calibrateCameraExtended(
        o32, [r.astype(np.float32) for r in recipe], (640, 480), np.eye(3), np.zeros(5),
        flags=cv2.CALIB_FIX_ASPECT_RATIO)
    K_pub, _ = published_left()
    assert K[0, 0] == pytest.approx(K_pub[0, 0], rel=1e-4)
    i02 = [f.name for f in files].index("left02.jpg")
    assert per_view.ravel()[i02] > 1.0
    fit = calibrate_intrinsics(objs, ours, (640, 480))
    assert fit.view_rms[i02] < 0.3
    keep = [i for i in range(len(files)) if i != i02]
    _, K_wo, *_ = cv2.calibrateCameraExtended(
        [o32[i] for i in keep], [recipe[i].astype(np.float32) for i in keep], (640, 480), np.eye(3), np.zeros(5),
        flags=cv2.CALIB_FIX_ASPECT_RATIO)
    assert abs(fit.K[0, 0] / K_wo[0, 0] - 1) < 0.002


def test_stereo_rig_matches_stereo_calibrate(tmp_path):
    """The two-camera rig's baseline and relative rotation vs cv2.stereoCalibrate run on
    the same corners (each camera seeded by cv2.calibrateCamera, all refined jointly)."""
    rig, sol, ex = calibrate_session(DirFolder(make_session(tmp_path)), Config(cross_validate=False))
    obj = CHESS.object_points().astype(np.float32)
    poses = sorted(ex["dets"][0])
    assert poses == sorted(ex["dets"][1]) and len(poses) == 13
    L = [ex["dets"][0][p][1].astype(np.float32) for p in poses]
    R = [ex["dets"][1][p][1].astype(np.float32) for p in poses]
    objs = [obj] * len(poses)
    _, K1, d1, _, _ = cv2.calibrateCamera(objs, L, (640, 480), None, None)
    _, K2, d2, _, _ = cv2.calibrateCamera(objs, R, (640, 480), None, None)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    _, *_, Rs, Ts, _, _ = cv2.stereoCalibrate(objs, L, R, K1, d1, K2, d2, (640, 480),
                                                 flags=cv2.CALIB_USE_INTRINSIC_GUESS, criteria=crit)
    Rr = np.array(rig["cameras"]["right"]["R"])
    tr = np.array(rig["cameras"]["right"]["t"])
    assert np.allclose(rig["cameras"]["left"]["R"], np.eye(3)) and np.allclose(rig["cameras"]["left"]["t"], 0)
    assert np.linalg.norm(tr) == pytest.approx(np.linalg.norm(Ts), rel=0.002)   # ~83.2 mm
    ang = np.degrees(np.arccos(np.clip((np.trace(Rs.T @ Rr) - 1) / 2, -1, 1)))
    assert ang < 0.1
    assert max(c["rms_px"] for c in rig["cameras"].values()) < 0.3


def test_stereo_stage_result_exports(tmp_path):
    """The stage's Result holds the rig and its exports, which read back."""
    from capture_pipeline.exchange import rig as rigio
    r = run({"session": DirFolder(make_session(tmp_path))}, Config(cross_validate=False))
    m = r._members
    rig = rigio.read_rig_json(m["rig.json"]["data"])
    back = rigio.read_colmap_text(m["colmap/cameras.txt"]["data"], m["colmap/images.txt"]["data"])
    np.testing.assert_allclose(back["cameras"]["right"]["t"], rig["cameras"]["right"]["t"], atol=1e-9)
    assert {"opencv/left.yml", "opencv/right.yml", "metashape/cameras.xml", "calibration.json"} <= set(m)
    assert r.metrics["rms_px_max"].ok and r.metrics["colour_missing"].value == 2
    assert {"residual_histogram", "residual_vectors", "coverage", "uncertainty", "rig_3d",
            "camera_graph"} <= set(r.figures)


def test_charuco_shot_gives_all_24_corners():
    spec = BoardSpec("charuco", 5, 7, 40.0, 20.0, "DICT_6X6_250")
    d = detect(cv2.imread(str(DATA / "aruco" / "choriginal.jpg")), spec)
    assert d.ok and sorted(d.ids.tolist()) == list(range(24))
    # The corners sit on a board->image homography to well under a pixel.
    H, _ = cv2.findHomography(spec.object_points()[d.ids, :2], d.corners, 0)
    p = np.c_[spec.object_points()[d.ids, :2], np.ones(24)] @ H.T
    assert np.abs(p[:, :2] / p[:, 2:] - d.corners).max() < 0.5


def test_charuco_wrong_spec_is_rejected_with_reason():
    img = cv2.imread(str(DATA / "aruco" / "choriginal.jpg"))
    wrong_marker = detect(img, BoardSpec("charuco", 5, 7, 40.0, 30.0, "DICT_6X6_250"))
    assert not wrong_marker.ok and "marker corners disagree" in wrong_marker.reason
    wrong_dict = detect(img, BoardSpec("charuco", 5, 7, 40.0, 20.0, "DICT_5X5_250"))
    assert not wrong_dict.ok and "no ChArUco markers" in wrong_dict.reason


def test_colorchecker_photo_patches_match_opencv_measurement():
    bgr = cv2.imread(str(DATA / "mcc_ccm_test.jpg"))
    quads = col.find_chart(bgr)
    assert quads is not None
    # Chart corners near the ones README gives: (251,90) (619,93) (640,347) (235,343).
    outer = np.array([quads[0, 0], quads[5, 1], quads[23, 2], quads[18, 3]])
    assert np.abs(outer - [[251, 90], [619, 93], [640, 347], [235, 343]]).max() < 30
    means, _ = col.patch_means(bgr[..., ::-1].astype(np.float64) / 255.0, quads)
    ref = np.loadtxt(DATA / "ccm_test_data.txt")
    assert np.abs(means - ref).max() < 0.01
    # A fitted 3x4 correction brings the photo closer to the chart's reference colours.
    from capture_pipeline.imaging.colour import srgb_decode
    lin, _ = col.patch_means(srgb_decode(bgr[..., ::-1] / 255.0), quads)
    R = col.reference_linear_srgb()
    M = col.fit_correction(lin, R)
    assert col.delta_e2000(col.apply_correction(M, lin), R).mean() < 0.6 * col.delta_e2000(lin, R).mean()
