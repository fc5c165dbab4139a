"""Calibration that survives real rigs (issue 15 items 1-8), on sessions rendered by
tests/calib/boardsim.py against their ground truth: a white-on-black print, a two-sided
board seen from behind by one camera, cameras left out (by the config, or failed under
min_cameras), wide lenses (k1 = -0.34) for the marker check and a board covering only the
image centre for the model choice, known intrinsics, every config field's range, and the
chart / detection-fraction figures that are information, not failures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from calib.evaluate import rig_errors, summary
from calib.stage import Config, absurd_cameras, calibrate_session, failed_check, run
from calib.targets import BoardSpec, detect
from capture_pipeline.engine.stage import config_from_dict
from capture_pipeline.engine.testing import DirFolder
from capture_pipeline.errors import ConfigError, InputError
from tests.calib import boardsim as bs

#: The issue's kind of board: few squares, DICT_4X4_1000 (a 7 x 5 of 40 mm here: 24 corners).
SPEC = BoardSpec("charuco", 7, 5, 40.0, 30.0, "DICT_4X4_1000")
FAST = Config(cross_validate=False)
#: What the normal session below (3 cameras of 640 x 480, f = 800 px, 30 board poses)
#: calibrates to against its ground truth, with margin: centres 0.35 mm, orientations
#: 0.12 deg, focal 0.12 %; the inverted and two-sided sessions must reach the same.
BOUNDS = {"centre_mm": 1.0, "angle_deg": 0.25, "fx_rel": 2.5e-3, "fy_rel": 2.5e-3}
RMS_MAX_PX = 0.3


@pytest.fixture(scope="module")
def rig_session(tmp_path_factory):
    """Three cameras in front of a transparent board, one behind it (cam03: sees every
    pose's print mirrored); 30 poses; returns (folder, ground truth)."""
    out = tmp_path_factory.mktemp("rig") / "session"
    cams = bs.front_rig(3, f=800.0, back=1)
    gt = bs.write_session(out, cams, bs.board_poses(SPEC, 30, spread=(160, 120, 200), tilt_deg=40), SPEC,
                          min_views=20)
    return out, gt


def copy_session(src: Path, dst: Path, cams=None, poses=None, board=None, image_op=None, **extra) -> Path:
    """A copy of session ``src`` with only ``cams`` / ``poses`` (None: all), its board
    object updated by ``board``, each image passed through ``image_op`` and session.json
    fields ``extra`` set."""
    s = json.loads((src / "session.json").read_text())
    cams = cams or s["cameras"]
    for cam in cams:
        (dst / "charuco" / cam).mkdir(parents=True, exist_ok=True)
        for f in sorted((src / "charuco" / cam).glob("*.png")):
            if poses is not None and int(f.stem) not in poses:
                continue
            if image_op is None:
                shutil.copy(f, dst / "charuco" / cam / f.name)
            else:
                cv2.imwrite(str(dst / "charuco" / cam / f.name), image_op(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)))
    s["cameras"] = list(cams)
    s["board"] = {**s["board"], **(board or {})}
    s.update(extra)
    (dst / "session.json").write_text(json.dumps(s))
    return dst


def within_bounds(rig, gt):
    s = summary(rig_errors(rig, gt, list(rig["cameras"])))
    assert all(s[k] <= v for k, v in BOUNDS.items()), s
    assert max(c["rms_px"] for c in rig["cameras"].values()) <= RMS_MAX_PX
    return s


# ---------------------------------------------------------------- 1. inverted prints

def test_inverted_print_is_named_then_calibrates(rig_session, tmp_path):
    """A white-on-black print (the images inverted) is never found as it is; the error
    says it was found inverted and which field to set; with board.inverted the session
    calibrates to the normal session's bounds, and to the same corners (same solution)."""
    src, gt = rig_session
    front = ["cam00", "cam01", "cam02"]
    normal = calibrate_session(DirFolder(copy_session(src, tmp_path / "n", front)), FAST)[0]
    within_bounds(normal, gt)
    inv = copy_session(src, tmp_path / "i", front, image_op=lambda g: 255 - g)
    with pytest.raises(InputError, match=r"cameras cam00, cam01, cam02: the board was not detected in any image: "
                                         r"found the board inverted \(a white-on-black print\): set "
                                         r"board.inverted = true in session.json"):
        run({"session": DirFolder(inv)}, FAST)
    s = json.loads((inv / "session.json").read_text())
    s["board"]["inverted"] = True
    (inv / "session.json").write_text(json.dumps(s))
    rig = calibrate_session(DirFolder(inv), FAST)[0]
    within_bounds(rig, gt)
    for cam in front:  # 255 - (255 - g) = g: the very same corners, the same solution
        np.testing.assert_allclose(rig["cameras"][cam]["K"], normal["cameras"][cam]["K"], atol=1e-6)


def test_inverted_real_charuco_shot():
    """OpenCV's real ChArUco photo, inverted: nothing found without board.inverted, all 24
    corners at the original's positions with it."""
    img = cv2.imread(str(Path(__file__).resolve().parents[1] / "data" / "realdata" / "opencv_samples" / "aruco"
                         / "choriginal.jpg"))
    spec = BoardSpec("charuco", 5, 7, 40.0, 20.0, "DICT_6X6_250")
    ref = detect(img, spec)
    assert not detect(255 - img, spec).ok
    d = detect(255 - img, BoardSpec("charuco", 5, 7, 40.0, 20.0, "DICT_6X6_250", inverted=True))
    assert d.ok and sorted(d.ids.tolist()) == list(range(24))
    np.testing.assert_allclose(d.corners[np.argsort(d.ids)], ref.corners[np.argsort(ref.ids)], atol=1e-9)


# ---------------------------------------------------------------- 2. seen from behind

def test_board_seen_from_behind(rig_session, tmp_path):
    """cam03 sees the print mirrored ("3 markers but no corners" per view): the error names
    the camera and says it sees the board from behind; with board.two_sided its views are
    read mirrored (every one found, >= 90 % of them), the corner ids mapped to the same physical corners,
    and all four cameras calibrate to the normal session's bounds."""
    src, gt = rig_session
    with pytest.raises(InputError, match=r"camera cam03: board found in 0 of \d+ images, need 4 .*markers but no "
                                         r"corners.*found the board mirrored: the camera sees it from behind.*"
                                         r"board.two_sided = true"):
        run({"session": DirFolder(src)}, FAST)
    two = copy_session(src, tmp_path / "t", board={"two_sided": True})
    rig, sol, ex = calibrate_session(DirFolder(two), FAST)
    assert set(rig["cameras"]) == {"cam00", "cam01", "cam02", "cam03"}
    assert ex["session"]["mirrored_views"]["cam03"] == len(ex["dets"][3]) >= 0.9 * len(gt["views"]["cam03"])
    assert ex["session"]["mirrored_views"]["cam00"] == 0
    within_bounds(rig, gt)


def test_mirrored_real_charuco_shot():
    """OpenCV's real ChArUco photo flipped left-right (the print seen through the board):
    not found as a board; with two_sided all 24 corners, flipped back onto the original's."""
    img = cv2.imread(str(Path(__file__).resolve().parents[1] / "data" / "realdata" / "opencv_samples" / "aruco"
                         / "choriginal.jpg"))
    spec = BoardSpec("charuco", 5, 7, 40.0, 20.0, "DICT_6X6_250")
    ref = detect(img, spec)
    flip = np.ascontiguousarray(img[:, ::-1])
    assert not detect(flip, spec).ok
    d = detect(flip, BoardSpec("charuco", 5, 7, 40.0, 20.0, "DICT_6X6_250", two_sided=True))
    assert d.ok and d.mirrored
    # in the flipped image corner i sits at x' = W - 1 - x(i): flipped back, the original's
    c = d.corners[np.argsort(d.ids)]
    np.testing.assert_allclose(np.c_[img.shape[1] - 1 - c[:, 0], c[:, 1]], ref.corners[np.argsort(ref.ids)],
                               atol=0.05)


# ---------------------------------------------------------------- 3. cameras left out

def test_cameras_left_out_are_listed_and_the_rest_calibrate(rig_session, tmp_path):
    """cam03 (mirrored, board not two-sided) and cam04 (never sees the board) fail; with
    min_cameras = 3 the other three calibrate to the normal bounds and the report lists
    both with their reasons; exclude_cameras leaves cam03 out by name; min_cameras = 4 is
    one line naming who failed."""
    src, gt = rig_session
    s = copy_session(src, tmp_path / "s")
    doc = json.loads((s / "session.json").read_text())
    doc["cameras"].append("cam04")
    (s / "session.json").write_text(json.dumps(doc))
    r = run({"session": DirFolder(s)}, Config(cross_validate=False, min_cameras=3))
    rig = json.loads(r._members["rig.json"]["data"])
    assert set(rig["cameras"]) == {"cam00", "cam01", "cam02"}
    within_bounds(rig, gt)
    rows = {row["camera"]: row["reason"] for row in r.tables["left_out"]["rows"]}
    assert set(rows) == {"cam03", "cam04"}
    assert "found the board mirrored" in rows["cam03"] and "never sees the board" in rows["cam04"]
    assert r.metrics["cameras_left_out"].value == 2
    with pytest.raises(InputError, match=r"^3 of 5 cameras calibrate, min_cameras is 4: camera cam03: .*; "
                                         r"camera cam04: never sees the board"):
        run({"session": DirFolder(s)}, Config(cross_validate=False, min_cameras=4))
    r = run({"session": DirFolder(s)}, Config(cross_validate=False, exclude_cameras="cam03, cam04"))
    assert [row["camera"] for row in r.tables["left_out"]["rows"]] == ["cam03", "cam04"]
    with pytest.raises(ConfigError, match=r"exclude_cameras: camera 'cam9' is not in .*session.json's cameras"):
        run({"session": DirFolder(s)}, Config(cross_validate=False, exclude_cameras=["cam9"]))


def test_absurd_solution_is_a_failed_camera():
    """A camera whose focal length comes out 40x the others' (the issue's webcam), or whose
    RMS is several pixels, is named as failed, not returned; sane cameras are not."""
    K = {c: np.diag([800.0, 800.0, 1.0]) for c in range(4)}
    K[2] = np.diag([32000.0, 32000.0, 1.0])
    sol = SimpleNamespace(ba=SimpleNamespace(K=K, dist={c: np.zeros(5) for c in range(4)},
                                             rms_px={0: 0.2, 1: 0.2, 2: 0.3, 3: 4.5}))
    bad = absurd_cameras(sol)
    assert set(bad) == {2, 3}
    assert "40 x the other cameras' median 800 px" in bad[2] and "RMS 4.50 px > 3 px" in bad[3]


# ---------------------------------------------------------------- 4 and 6. wide lenses

WIDE = (-0.34, 0.12, 0.0, 0.0, 0.0)   # k1, k2, p1, p2, k3: the webcams, f = 450 px at 640 px


@pytest.fixture(scope="module")
def wide_session(tmp_path_factory):
    """Two wide-lens cameras (f = 450 px on 640 x 480, k1 = -0.34), the board moved over
    the whole image (30 poses)."""
    out = tmp_path_factory.mktemp("wide") / "session"
    cams = bs.front_rig(2, f=450.0, dist=WIDE, radius=520.0, arc_deg=20)
    gt = bs.write_session(out, cams, bs.board_poses(SPEC, 30, spread=(260, 170, 60), tilt_deg=30, seed=3), SPEC,
                          min_views=20)
    return out, gt


@pytest.fixture(scope="module")
def centre_session(tmp_path_factory):
    """The same lenses with the board held at the image centre only (+-40 mm at 520 mm:
    the middle half of the image)."""
    out = tmp_path_factory.mktemp("centre") / "session"
    cams = bs.front_rig(2, f=450.0, dist=WIDE, radius=520.0, arc_deg=20)
    gt = bs.write_session(out, cams, bs.board_poses(SPEC, 30, spread=(40, 30, 60), tilt_deg=35, seed=5), SPEC,
                          min_views=20)
    return out, gt


def _marker_views(folder: Path, spec: BoardSpec):
    """Per image: chessboard corners' board xy (mm) and pixels, marker corners' board xy
    and pixels, as OpenCV's CharucoDetector gives them (no checks)."""
    board = spec.charuco_board()
    det = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), cv2.aruco.DetectorParameters())
    pos = {int(b): k for k, b in enumerate(board.getIds().ravel())}
    out = []
    for f in sorted(folder.glob("*.png")):
        cc, ci, mc, mi = det.detectBoard(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE))
        if ci is None or len(ci) < 8:
            continue
        keep = [j for j, m in enumerate(mi.ravel()) if int(m) in pos]
        mo = np.concatenate([np.asarray(board.getObjPoints()[pos[int(mi.ravel()[j])]])[:, :2] for j in keep])
        mp = np.concatenate([np.asarray(mc[j]).reshape(4, 2) for j in keep]).astype(np.float64)
        out.append((spec.object_points()[ci.ravel(), :2], cc.reshape(-1, 2).astype(np.float64), mo, mp))
    return out


def test_marker_check_is_distortion_aware(wide_session, tmp_path):
    """With k1 = -0.34 the old check (marker corners against ONE homography of all the
    corners) misses by more than marker_tol (0.035 of a square) in a third or more of the
    views of the right spec (the issue: 33 of 47); the local check accepts >= 85 % of them,
    and a 44 mm square spec on the 40 mm board still fails, naming the cause."""
    src, _ = wide_session
    tol = Config().marker_tol
    views = _marker_views(src / "charuco" / "cam00", SPEC)
    old = []
    for obj, px, mo, mp in views:   # the check as it was, computed here by hand
        H, _ = cv2.findHomography(obj, px, 0)
        p = np.c_[mo, np.ones(len(mo))] @ H.T
        sq = np.sqrt(abs(np.linalg.det(np.cov(px.T)))) ** 0.5 / np.sqrt(np.linalg.det(np.cov(obj.T))) ** 0.5
        old.append(np.sqrt(np.mean(np.sum((p[:, :2] / p[:, 2:] - mp) ** 2, axis=1))) / (sq * SPEC.square_mm))
    assert np.mean(np.array(old) > tol) >= 1 / 3, np.round(old, 3)
    found = [detect(cv2.imread(str(f), cv2.IMREAD_GRAYSCALE), SPEC) for f in sorted((src / "charuco" / "cam00")
                                                                                      .glob("*.png"))]
    assert np.mean([d.ok for d in found]) >= 0.85, [d.reason for d in found if not d.ok]
    wrong = copy_session(src, tmp_path / "w", board={"square_mm": 44.0})
    with pytest.raises(InputError, match=r"square 44.0 mm.*marker corners disagree with the board spec"):
        run({"session": DirFolder(wrong)}, FAST)


def _lens_error(rig, gt, cam, grid=(32, 24)):
    """``(gy, gx)`` px: GT and estimated lens over the whole image, after the implied rotation."""
    from calib.uncertainty import projection_difference_implied

    e, g = rig["cameras"][cam], gt["cameras"][cam]
    return projection_difference_implied((np.array(g["K"]), np.array(g["dist"])),
                                         (np.array(e["K"]), np.array(e["dist"])), tuple(g["image_size"]), 520.0,
                                         *grid)


def test_model_choice_on_wide_lenses(wide_session):
    """Board over the whole image: auto keeps the terms the views support (k3 dropped: its
    two halves disagree) and the lens is within 0.5 px RMS of the truth over the whole
    image (3 px at the extreme corners, which no view reaches); the report says which
    model each camera got and why."""
    src, gt = wide_session
    r = run({"session": DirFolder(src)}, FAST)
    rig = json.loads(r._members["rig.json"]["data"])
    rows = {row["camera"]: row for row in r.tables["cameras"]["rows"]}
    for cam in rig["cameras"]:
        err = _lens_error(rig, gt, cam)
        assert np.sqrt(np.mean(err ** 2)) <= 0.5 and err.max() <= 3.0, (cam, err.max())
        assert rows[cam]["model"] in ("k1k2p1p2k3", "k1k2p1p2", "k1k2")
        assert "halves" in rows[cam]["model_why"]
    assert r.attrs["models"] == {cam: rows[cam]["model"] for cam in rows}


def test_centre_only_board_is_reported_untrustworthy(centre_session):
    """Board at the image centre only: the 5-term model explodes outside it (the issue's
    k3 blow-up: > 100 px from the truth at the image's edge, at an RMS of 0.2 px), every
    model's halves disagree by more than 2 px over the image (the truth is indeed > 1 px
    off there for each), and the stage fails naming the camera and what to do."""
    src, gt = centre_session
    rig = calibrate_session(DirFolder(src), Config(cross_validate=False, distortion_model="k1k2p1p2k3"))[0]
    assert _lens_error(rig, gt, "cam00").max() > 100 and rig["cameras"]["cam00"]["rms_px"] < 0.3
    for model in ("k1k2p1p2", "k1k2"):
        rig = calibrate_session(DirFolder(src), Config(cross_validate=False, distortion_model=model))[0]
        assert _lens_error(rig, gt, "cam00").max() > 1.0
    with pytest.raises(InputError, match=r"camera cam00: intrinsics failed: no distortion model is supported by its "
                                         r"views \(k1k2p1p2k3: halves differ by .* px.*cover more of the image"):
        run({"session": DirFolder(src)}, FAST)


# ---------------------------------------------------------------- 5. known intrinsics

@pytest.mark.parametrize("layout", ["rig.json", "colmap"])
def test_known_intrinsics_from_a_quarter_of_the_views(rig_session, tmp_path, layout):
    """The lenses' ground truth given as a previous rig (session.json ``intrinsics``: a
    folder in the session with a rig.json or a COLMAP model, as calibrate --out writes; or
    the stage's raw ``intrinsics`` input, ``calibrate --intrinsics RIG``):
    from every 4th board pose (8 views a camera) the intrinsics are held exactly and the
    extrinsics land within 0.3 mm and 0.1 deg of the truth (better than a free
    calibration from all 30 poses: 0.35 mm, 0.12 deg), where a free calibration from those
    8 views cannot pin its lenses down (the stage says so)."""
    from capture_pipeline.exchange import rig as rigio

    src, gt = rig_session
    front = ["cam00", "cam01", "cam02"]
    s = copy_session(src, tmp_path / "s", front, poses=set(range(0, 30, 4)))
    prev = {"units": "mm", "cameras": {c: {**gt["cameras"][c], "colour_matrix": rigio.IDENTITY_COLOUR}
                                       for c in front}}
    (s / "lenses" / "colmap").mkdir(parents=True)
    if layout == "rig.json":
        (s / "lenses" / "rig.json").write_bytes(rigio.write_rig_json(prev))
    else:
        for name, data in rigio.write_colmap_text(prev).items():
            (s / "lenses" / "colmap" / name).write_bytes(data)
    with pytest.raises(InputError, match=r"camera cam0\d: intrinsics failed: no distortion model is supported"):
        run({"session": DirFolder(s)}, FAST)
    doc = json.loads((s / "session.json").read_text())
    doc["intrinsics"] = "lenses"
    (s / "session.json").write_text(json.dumps(doc))
    rig, sol, ex = calibrate_session(DirFolder(s), FAST)
    assert all(len(d) == 8 for d in ex["dets"].values())
    for c in front:
        np.testing.assert_allclose(rig["cameras"][c]["K"], gt["cameras"][c]["K"], rtol=1e-12)
        np.testing.assert_allclose(rig["cameras"][c]["dist"], gt["cameras"][c]["dist"], atol=1e-12)
        assert sol.models[front.index(c)] == "known"
    e = summary(rig_errors(rig, gt, front))
    assert e["centre_mm"] <= 0.3 and e["angle_deg"] <= 0.1, e
    # the same previous rig as the stage's raw input (calibrate --intrinsics RIG, a rig's
    # `intrinsics` in workspace.toml), with session.json naming none: the same solution
    del doc["intrinsics"]
    (s / "session.json").write_text(json.dumps(doc))
    lenses = s / "lenses" / ("rig.json" if layout == "rig.json" else "colmap")
    via_raw = calibrate_session(DirFolder(s), FAST, DirFolder(lenses))[0]
    for c in front:
        np.testing.assert_array_equal(via_raw["cameras"][c]["K"], rig["cameras"][c]["K"])
        np.testing.assert_allclose(via_raw["cameras"][c]["t"], rig["cameras"][c]["t"], atol=1e-9)
    with pytest.raises(InputError, match=r"\(--intrinsics\) intrinsics: no rig under \./"):
        calibrate_session(DirFolder(s), FAST, DirFolder(s / "lenses" / "colmap" if layout == "rig.json" else s))
    doc["intrinsics"] = "nothing_here"
    (s / "session.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"session.json intrinsics: no rig under nothing_here/"):
        run({"session": DirFolder(s)}, FAST)


# ---------------------------------------------------------------- 7. config ranges

@pytest.mark.parametrize("key, value, match", [
    ("min_corners", 3, r"min_corners: expected an integer in \[4, 100000\], found 3"),
    ("homography_tol", 0.0, r"homography_tol: expected a number in \(0, 1\], found 0.0"),
    ("marker_tol", float("nan"), r"marker_tol: expected a number, found nan"),
    ("distortion_model", "k9", r"distortion_model: expected auto or one of k1k2p1p2k3, .*found 'k9'"),
    ("uncertainty_grid", [24], r"uncertainty_grid: expected \[columns, rows\], integers in \[2, 512\], found \(24,\)"),
    ("cameras", [], r"cameras: expected at least one camera id"),
    ("exclude_cameras", ["a", "a"], r"exclude_cameras: expected each camera once"),
    ("min_views", 2, r"min_views: expected an integer in \[3, 100000\], found 2"),
    ("model_cv_fail_px", 1.0, r"model_cv_fail_px: expected a number in \[2, 1000\], found 1.0"),
])
def test_config_fields_are_range_checked(key, value, match):
    """One field of each kind (integer, number, name, grid, camera list, a bound tied to
    another field) out of range is one ConfigError line naming where, the field, the range
    and the value: --set min_corners=3 used to crash in OpenCV's findHomography (exit 4)."""
    from calib.stage import STAGE

    with pytest.raises(ConfigError, match=r"^stage calibrate config: " + match) as e:
        config_from_dict(STAGE.config, {key: value}, "stage calibrate config")
    assert "\n" not in str(e.value)


def test_camera_lists_take_names_separated_by_commas():
    """--set cameras=cam00,cam02 (a TOML string) and a list give the same config."""
    from calib.stage import STAGE

    a = config_from_dict(STAGE.config, {"cameras": "cam00, cam02"}, "x")
    assert a.cameras == ("cam00", "cam02") == config_from_dict(STAGE.config, {"cameras": ["cam00", "cam02"]},
                                                               "x").cameras


# ---------------------------------------------------------------- 8. information, not failures

def test_optional_chart_and_boards_out_of_frame_are_not_failures(rig_session, tmp_path):
    """No chart: colour_missing is information (no threshold, not red).  Views where the
    board is not found or mostly out of frame do not count against a camera's detection
    fraction (what it guards against: views failing the checks), nor does one view's marker
    check (corner noise on small squares; a wrong spec is judged over the session)."""
    src, _ = rig_session
    s = copy_session(src, tmp_path / "s", ["cam00", "cam01", "cam02"])
    for k in range(8):   # blank frames (the board out of view) in cam00
        cv2.imwrite(str(s / "charuco" / "cam00" / f"{100 + k:06d}.png"), np.full((480, 640), 77, np.uint8))
    r = run({"session": DirFolder(s)}, FAST)
    m = r.metrics["colour_missing"]
    assert m.value == 3 and m.threshold is None and m.ok is None
    assert r.metrics["detection_fraction_min"].ok and r.metrics["detection_fraction_min"].value > 0.9
    assert failed_check("inconsistent homography (corner RMS 9.00 px > 3.00 px)")
    assert failed_check("marker corners disagree with the board spec in 46 of the session's 54 found boards: check")
    assert not failed_check("marker corners disagree with the board spec (RMS 0.90 px > 0.82 px from ...)")
    assert not failed_check("no ChArUco markers found (DICT_4X4_1000, 7x5)")
    assert not failed_check("too few corners (3 < 8)")
