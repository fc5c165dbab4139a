"""The ``calibrate`` stage: a rig calibration session folder -> the rig artifact.

Reads ``session.json``, ``charuco/<cam>/<pose>.png`` (board images; the same pose
index in two cameras is the same board pose) and ``colorchecker/<cam>/000000.png``
(see docs/calibration-session-format.md).  Produces schema "rig" v1: ``rig.json``
(per camera image size, K, dist, R, t world-to-camera in mm, 3x4 colour matrix, RMS,
projection uncertainty), exports ``colmap/{cameras,images,points3D}.txt``,
``opencv/<cam>.yml``, ``metashape/cameras.xml``, and ``calibration.json`` (detections
used / rejected with reasons, per-camera details), plus QA metrics, tables, figures.

Pipeline: detect corners per image (calib.targets; inverted and two-sided boards, the
marker check on global and local homographies) -> per-camera intrinsics (calib.intrinsics;
the distortion model each camera's views support, or known intrinsics from a previous rig
named by session.json ``intrinsics``) -> camera graph + spanning-tree initial poses
(calib.graph) -> one global bundle adjustment (calib.bundle) -> covariance-based projection
uncertainty and two-half cross-validation (calib.uncertainty) -> colour correction
(calib.colour).  Cameras can be chosen (``cameras`` / ``exclude_cameras``) and, under
``min_cameras``, those that fail are left out and listed (docs/calibration.md).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from calib import colour as col
from calib import report as rep
from calib.intrinsics import LADDER, MODELS
from calib.solve import CameraFailed, DisconnectedCameras, RigSolution, solve_rig
from calib.targets import (
    SQUARE_PX_UPSCALE,
    BoardSpec,
    detect,
    imaged_square_px,
    min_square_px,
    polarity_hint,
    square_px,
)
from calib.uncertainty import projection_difference_implied, projection_uncertainty_frames
from capture_pipeline import thresholds as TH
from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Raw, Result, Stage, field_doc
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.exchange import rig as rigio
from capture_pipeline.exchange.images import decode_image
from capture_pipeline.imaging.colour import srgb_encode, to_linear

# VERSION 4: batched BA (same optimum to 1e-11 relative), refit after a last-round view rejection;
# 3: rig in the session's world frame when session.json has one
# 5: cameras / exclude_cameras / min_cameras, board.inverted / two_sided, the marker check on
# local homographies, absurd solutions failed, colour_missing informational (issue 15)
VERSION = "5"
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr")


@dataclass(frozen=True)
class Config:
    distortion_model: str = field_doc("auto", "free distortion terms: auto (per camera the richest of "
                                              + ", ".join(LADDER) + " its views support: two-halves "
                                              "cross-validation over the whole image), or one of "
                                              + ", ".join(MODELS) + " for every camera")
    model_cv_max_px: float = field_doc(2.0, "auto: a model is supported when calibrations on two halves of a "
                                            "camera's views differ by at most this RMS over the whole image (px; "
                                            "each half has half the data, so 2 px means ~1 px for the whole)")
    model_cv_fail_px: float = field_doc(3.5, "auto: when no model reaches model_cv_max_px, the best one is kept "
                                             "(and flagged) up to this; beyond it the camera fails (measured: "
                                             "OpenCV's stereo samples 1.6-3.1 px, the board over a wide lens's "
                                             "whole image 0.7-1.1 px, only at its centre 3.9-8.6 px)")
    min_corners: int = field_doc(8, "ChArUco detections with fewer corners are rejected (>= 4: a homography "
                                    "needs 4 points)")
    subpix_half_window: int = field_doc(11, "cornerSubPix half window (px), capped at 0.4 x corner spacing")
    homography_tol: float = field_doc(0.12, "reject a detection whose board->image homography RMS exceeds this "
                                            "fraction of a square")
    marker_tol: float = field_doc(0.035, "reject when marker corners miss the corners' local board->image map by "
                                         "this fraction of a square (wrong square/marker size; right specs give "
                                         "<= 0.024, 45 mm squares on a 40/30 mm board 0.05)")
    view_outlier_factor: float = field_doc(3.0, "drop a board view whose RMS exceeds this x the camera's median "
                                                "view RMS")
    huber_px: float = field_doc(1.0, "Huber loss knee of the bundle adjustment (px)")
    outlier_px: float = field_doc(5.0, "corners further than this (and 5 robust sigmas) are dropped after the "
                                       "first solve")
    min_views: int = field_doc(4, "minimum usable board views per camera (>= 3: Zhang's method needs 3)")
    cross_validate: bool = field_doc(True, "recalibrate on two halves of the board poses and compare projections")
    colour_affine: bool = field_doc(True, "colour correction with an offset column (3x4) instead of 3x3")
    colour_saturation: float = field_doc(0.98, "chart patches with a channel above this linear value are not fitted")
    uncertainty_grid: tuple = field_doc((24, 18), "grid (columns, rows) of the uncertainty / cross-validation maps")
    cameras: object = field_doc(None, "calibrate only these of session.json's cameras (a list, or names "
                                      "separated by commas; unset: all)")
    exclude_cameras: object = field_doc(None, "leave these cameras out (a list, or names separated by commas)")
    min_cameras: int = field_doc(0, "calibrate what can be calibrated when a camera fails (it is listed as "
                                    "left out) as long as this many remain; 0 = every camera must calibrate")

    def __post_init__(self) -> None:
        """Range-check every field: ``ValueError('<field>: expected ..., found ...')``, which
        the engine turns into one ConfigError line naming the config's origin."""
        def bad(name, want):
            raise ValueError(f"{name}: expected {want}, found {getattr(self, name)!r}")

        def number(name, lo, hi, lo_open=False, integer=False):
            v = getattr(self, name)
            kind = "an integer" if integer else "a number"
            if isinstance(v, bool) or not isinstance(v, int if integer else (int, float)) or not math.isfinite(v):
                bad(name, kind)
            if (v <= lo if lo_open else v < lo) or v > hi:
                bad(name, f"{kind} in {'(' if lo_open else '['}{lo:g}, {hi:g}]")

        if self.distortion_model not in ("auto", *MODELS):
            bad("distortion_model", "auto or one of " + ", ".join(MODELS))
        number("model_cv_max_px", 0, 1000, lo_open=True)
        number("model_cv_fail_px", self.model_cv_max_px, 1000)
        number("min_corners", 4, 100000, integer=True)
        number("subpix_half_window", 1, 64, integer=True)
        number("homography_tol", 0, 1, lo_open=True)
        number("marker_tol", 0, 1, lo_open=True)
        number("view_outlier_factor", 1, 1000)
        number("huber_px", 0, 1000, lo_open=True)
        number("outlier_px", 0, 10000, lo_open=True)
        number("min_views", 3, 100000, integer=True)
        number("colour_saturation", 0, 1, lo_open=True)
        number("min_cameras", 0, 100000, integer=True)
        g = self.uncertainty_grid
        if not (isinstance(g, (list, tuple)) and len(g) == 2
                and all(isinstance(v, int) and not isinstance(v, bool) and 2 <= v <= 512 for v in g)):
            bad("uncertainty_grid", "[columns, rows], integers in [2, 512]")
        object.__setattr__(self, "uncertainty_grid", tuple(g))
        for name in ("cameras", "exclude_cameras"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, str):
                v = [c.strip() for c in v.split(",") if c.strip()]
            if not isinstance(v, (list, tuple)) or not all(isinstance(c, str) and c for c in v):
                bad(name, "a list of camera ids (or names separated by commas)")
            if len(set(v)) != len(v):
                bad(name, "each camera once")
            object.__setattr__(self, name, tuple(v))
        if self.cameras is not None and not self.cameras:
            bad("cameras", "at least one camera id")


# ---------------------------------------------------------------- session reading

def read_session(folder) -> dict:
    if not folder.exists("session.json"):
        raise InputError(f"{folder.location}: session.json is missing (not a calibration session folder)")
    try:
        s = json.loads(folder.read_bytes("session.json"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{folder.location}/session.json: not valid JSON ({exc})") from None
    where = f"{folder.location}/session.json"
    if not isinstance(s, dict):
        raise InputError(f"{where}: expected a JSON object, found {type(s).__name__}")
    if s.get("format") != "lightstage-calibration-session":
        raise InputError(f"{where}: format must be 'lightstage-calibration-session', found {s.get('format')!r}")
    cams = s.get("cameras")
    if not isinstance(cams, list) or not cams or not all(isinstance(c, str) for c in cams):
        raise InputError(f"{where}: 'cameras' must be a non-empty list of camera ids")
    if len(set(cams)) != len(cams):
        raise InputError(f"{where}: 'cameras' lists a camera twice")
    res = s.get("resolution")
    if not (isinstance(res, list) and len(res) == 2 and all(isinstance(v, int) and v > 0 for v in res)):
        raise InputError(f"{where}: 'resolution' must be [W, H] positive integers, found {res!r}")
    if s.get("transfer", "srgb") not in ("srgb", "linear"):
        raise InputError(f"{where}: 'transfer' must be 'srgb' or 'linear', found {s.get('transfer')!r}")
    s["board_spec"] = BoardSpec.from_json(s.get("board"), f"{where} board")
    chart = s.get("chart")
    if chart is not None and not isinstance(chart, dict):
        raise InputError(f"{where}: 'chart' must be an object {{\"reference\": <chart name>}}, found {chart!r}")
    if chart and not isinstance(chart.get("reference", ""), str):
        raise InputError(f"{where} chart.reference: expected a chart name, found {chart['reference']!r}")
    w = s.get("world")
    if w is not None:
        try:
            k = w["board_pose"]
            A = np.asarray(w["world_from_board"], dtype=np.float64)
            ok = isinstance(k, int) and k >= 0 and A.shape in ((3, 4), (4, 4)) and np.isfinite(A).all()
            ok = ok and np.allclose(A[:3, :3] @ A[:3, :3].T, np.eye(3), atol=1e-6) and np.linalg.det(A[:3, :3]) > 0
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(f"{where}: 'world' must be {{\"board_pose\": <pose index>, \"world_from_board\": "
                             f"3x4 [R | t] with R a rotation, mm}}, found {w!r}")
        s["world"] = {"board_pose": int(k), "R": A[:3, :3], "t": A[:3, 3]}
    return s


def world_transform(sol, session: dict, where: str) -> tuple[np.ndarray, np.ndarray] | None:
    """``(M, c)`` taking the solve's gauge frame (camera 0 at the origin) to the session's
    world frame, ``X_world = M X_gauge + c``, from the board pose that defines the world
    (session.json ``world``: ``X_world = R X_board + t`` at that pose); None without one."""
    w = session.get("world")
    if w is None:
        return None
    k = w["board_pose"]
    if k not in sol.ba.board:
        raise InputError(f"{where}: world board pose {k} was not detected (or was rejected) in any "
                         "camera; the world frame cannot be tied to it")
    Rb, tb = (np.asarray(v, dtype=np.float64) for v in sol.ba.board[k])
    M = w["R"] @ Rb.T
    return M, w["t"] - M @ tb.reshape(3)


def _images_of(folder, sub: str, cam: str) -> dict[int, str]:
    out = {}
    prefix = f"{sub}/{cam}/"
    for rel in folder.files():
        if not rel.startswith(prefix) or "/" in rel[len(prefix):]:
            continue
        stem, dot, ext = rel[len(prefix):].rpartition(".")
        if "." + ext.lower() not in IMAGE_EXTS:
            continue
        if not stem.isdigit():
            raise InputError(f"{folder.location}/{rel}: camera {cam}: file name must be a 6-digit pose number")
        out[int(stem)] = rel
    return out


def _decode(folder, rel: str, cam: str) -> np.ndarray:
    try:
        return decode_image(folder.read_bytes(rel), "." + rel.rpartition(".")[2], f"{folder.location}/{rel}")
    except InputError as exc:
        raise InputError(f"camera {cam}: unreadable image: {exc}") from None


def _bgr8(lin: np.ndarray) -> np.ndarray:
    """Linear float32 ``(H, W, 3)`` -> 8-bit sRGB in OpenCV's B, G, R order (rounded half up),
    for the chart detector."""
    return np.ascontiguousarray((srgb_encode(lin) * 255 + 0.5).astype(np.uint8)[..., ::-1])


# ---------------------------------------------------------------- the stage

def detect_session(folder, session: dict, config: Config, failed: dict | None = None):
    """Detect the board in every image.  Returns dets[cam_index][pose] = (ids, px),
    the rejected list [(cam, pose, reason)] and per-camera image counts.

    A camera that never sees the board, or in fewer than ``min_views`` images, raises
    InputError naming it, unless ``failed`` (a dict) is given: then its one-line reason
    goes into ``failed[cam]`` and its ``dets`` entry is left empty (the min_cameras policy).
    When the board is not found, the error says whether it is there inverted (a
    white-on-black print: board.inverted) or mirrored (seen from behind: board.two_sided)."""
    spec: BoardSpec = session["board_spec"]
    cams = session["cameras"]
    W, H = session["resolution"]
    dets, rejected, counts = {}, [], {}
    jobs = []
    for ci, cam in enumerate(cams):
        files = _images_of(folder, "charuco", cam)
        counts[cam] = len(files)
        dets[ci] = {}
        if not files:
            why = f"camera {cam}: never sees the board (no images under charuco/{cam}/ in {folder.location})"
            if failed is None:
                raise InputError(why)
            failed[cam] = why
            continue
        jobs += [(ci, cam, pose, rel) for pose, rel in sorted(files.items())]
    w = session.get("world")
    if w is not None and jobs and not any(j[2] == w["board_pose"] for j in jobs):
        # before detecting anything: world_transform would say so only after the solve
        k = w["board_pose"]
        raise InputError(f"session.json world.board_pose: pose {k} has no image in any camera (no "
                         f"charuco/<camera>/{k:06d}.* in {folder.location}); the world frame cannot be tied to it")

    def load(rel, cam):
        img = _decode(folder, rel, cam)
        if img.shape[1] != W or img.shape[0] != H:
            raise InputError(f"camera {cam}: {rel} is {img.shape[1]}x{img.shape[0]}, session.json says {W}x{H}")
        if img.ndim == 3:
            img = np.ascontiguousarray(img[..., :3][..., ::-1])  # RGB -> BGR for OpenCV
        return img

    def one(job):
        ci, cam, pose, rel = job
        return detect(load(rel, cam), spec, min_corners=config.min_corners,
                      subpix_half_window=config.subpix_half_window, homography_tol=config.homography_tol,
                      marker_tol=config.marker_tol)

    # images on two threads (OpenCV releases the GIL); results and the first error are
    # taken in the serial order, so they do not depend on the thread count
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        found = list(pool.map(one, jobs))
    mirrored = {}
    for (ci, cam, pose, rel), d in zip(jobs, found):
        if d.ok:
            dets[ci][pose] = (d.ids, d.corners)
            mirrored[cam] = mirrored.get(cam, 0) + int(d.mirrored)
        else:
            rejected.append((cam, pose, d.reason))
    session["mirrored_views"] = mirrored
    # A wrong square/marker ratio fails most views' marker check, but the corners' own
    # noise lets some through (a 44 mm spec on a 40 mm board, wide lenses: 8 of 30 in one
    # camera, 0 of 27 in the other): the board is one for the whole session, so when
    # MARKER_FAIL_FRACTION of all the found boards fail the check, the spec is wrong, not
    # those views, and every view is rejected.  (The right spec fails it in 7 % of the
    # wide-lens views, and in 45 % on small squares: the demo's 1/8-scale session, 24-28 px.)
    bad = [(c, p) for c, p, why in rejected if why.startswith("marker corners disagree")]
    n_found = len(bad) + sum(len(d) for d in dets.values())
    if bad and len(bad) > MARKER_FAIL_FRACTION * n_found:
        why = (f"marker corners disagree with the board spec in {len(bad)} of the session's {n_found} found boards: "
               "check square_mm/marker_mm (this view passed, the spec did not)")
        for ci, cam in enumerate(cams):
            rejected += [(cam, p, why) for p in sorted(dets[ci])]
            dets[ci] = {}
    seen = [cams[c] for c in dets if counts[cams[c]]]
    empty = [cams[c] for c in dets if counts[cams[c]] and not dets[c]]
    board = (f"(type {spec.type}, {spec.squares_x}x{spec.squares_y} squares, {spec.dictionary}, "
             f"square {spec.square_mm} mm, marker {spec.marker_mm} mm)")

    def hint(images) -> str:
        """' the board is there inverted ...' when polarity or side is what is wrong."""
        by_cam: dict[str, list] = {}
        for cam, rel in images:
            by_cam.setdefault(cam, []).append(rel)
        order = [(cam, r[k]) for k in range(max(map(len, by_cam.values()), default=0))
                 for cam, r in by_cam.items() if k < len(r)]
        for cam, rel in order[:SQUARE_SAMPLE_IMAGES]:
            how = polarity_hint(load(rel, cam), spec)
            if how is None:
                continue
            if how == "inverted":
                return ("found the board inverted (a white-on-black print): set board.inverted = "
                        f"{str(not spec.inverted).lower()} in session.json")
            return (f"found the board {how}: the camera sees it from behind (markers read mirrored); for a "
                    "transparent or two-sided board set board.two_sided = true"
                    + (" and board.inverted = " + str(not spec.inverted).lower() if "inverted" in how else "")
                    + " in session.json, else leave the camera out (exclude_cameras)")
        return ""

    if seen and len(empty) == len(seen):
        reasons = "; ".join(sorted({r for _, _, r in rejected})[:3])
        imgs = [(cam, rel) for _, cam, _, rel in jobs]
        flip = hint(imgs)
        if flip:
            raise InputError(f"cameras {', '.join(empty)}: the board was not detected in any image: {flip} "
                             f"(board spec {board}: {reasons})")
        small, note = _square_size_note(folder, spec, (W, H), imgs, {})
        if small:
            raise InputError(f"cameras {', '.join(empty)}: the board was not detected in any image: {note}; "
                             f"board spec {board}: {reasons}")
        raise InputError(f"cameras {', '.join(empty)}: the board was not detected in any image; check the board spec "
                         f"{board}: {reasons}; {note}")
    for c in dets:
        if counts[cams[c]] and len(dets[c]) < config.min_views:
            why = sorted({r for cam, _, r in rejected if cam == cams[c]})
            mine = [(cam, rel) for ci, cam, _, rel in jobs if ci == c]
            flip = hint(mine)
            _, note = _square_size_note(folder, spec, (W, H), mine, dets[c]) if not flip else (False, flip)
            msg = (f"camera {cams[c]}: board found in {len(dets[c])} of {counts[cams[c]]} images, need "
                   f"{config.min_views} ({'; '.join(why[:3]) or 'no reason'}); {note}")
            if failed is None:
                raise InputError(msg)
            failed[cams[c]] = msg
            dets[c] = {}
    return dets, rejected, counts


#: Fraction of a session's found boards failing the marker check above which its board spec
#: is taken to be wrong and every view rejected (see detect_session: 85 % for a 44 mm spec
#: on a 40 mm board, 45 % for the right spec on small squares).
MARKER_FAIL_FRACTION = 0.7

#: Board images :func:`_square_size_note` measures (spread over the cameras): ~0.1-0.2 s
#: each at 1/16 scale with the upscaled retries, ~1 s for a 640x480 chessboard not found.
SQUARE_SAMPLE_IMAGES = 4


#: Rejections not held against a camera by the detection-fraction metric: the board not
#: found, or too little of it in frame; and a single view's marker check, whose failures
#: on the right spec are corner noise on small squares (45 % of the demo's 24-28 px
#: views): a wrong spec is judged over the whole session (MARKER_FAIL_FRACTION), and then
#: every view is rejected with a reason that does count.
NOT_COUNTED = ("no ChArUco markers found", "too few corners", "markers but no corners", "chessboard found",
               "marker corners disagree with the board spec (RMS")


def failed_check(reason: str) -> bool:
    """Whether a rejected view's ``reason`` counts against its camera: a failed check
    (homography, outlier view, disagreement with the other cameras, a session-wide wrong
    spec), not a board that was not found (:data:`NOT_COUNTED`)."""
    return not any(k in reason for k in NOT_COUNTED)


def _square_size_note(folder, spec: BoardSpec, size: tuple[int, int], images: list, found: dict
                      ) -> tuple[bool, str]:
    """``(too_small, sentence)``: how many pixels a board square spans in these images
    (from the accepted detections ``found`` {pose: (ids, corners)}, else measured by
    calib.targets.square_px on up to SQUARE_SAMPLE_IMAGES of ``images`` [(cam, rel)]) and
    what the detector needs (calib.targets.min_square_px)."""
    need = min_square_px(spec, size)
    kind = "ChArUco" if spec.type == "charuco" else "chessboard"
    sizes = [imaged_square_px(spec, ids, px) for ids, px in found.values()]
    how, sample = f"in the {len(sizes)} accepted detection(s)", []
    if not sizes:
        by_cam: dict[str, list] = {}
        for cam, rel in images:
            by_cam.setdefault(cam, []).append(rel)
        order = [rel_list[k] for k in range(max(map(len, by_cam.values()), default=0))
                 for rel_list in by_cam.values() if k < len(rel_list)]
        sample = order[:SQUARE_SAMPLE_IMAGES]
        for rel in sample:
            cam = next(c for c, r in images if r == rel)
            img = _decode(folder, rel, cam)
            if img.ndim == 3:
                img = np.ascontiguousarray(img[..., :3][..., ::-1])
            s = square_px(img, spec)
            if s is not None:
                sizes.append(s)
        how = f"measured in {len(sizes)} of {len(sample)} sampled images, upscaled where needed"
    if not sizes:
        return False, (f"the {kind} detector found no board, nor in {len(sample)} of the images upscaled up to "
                       f"{max(SQUARE_PX_UPSCALE[spec.type])}x; "
                       f"it needs squares of >= {need:.0f} px in the image")
    sq = float(np.median(sizes))
    if sq < need:
        return True, (f"its squares span about {sq:.1f} px in these images ({how}), the {kind} detector needs "
                      f">= {need:.0f} px (thresholds.CALIB_{spec.type.upper()}_MIN_SQUARE_PX): capture at a higher "
                      f"resolution or with a bigger or closer board, so that squares are {need / sq:.1f}x "
                      f"larger (for `capture-pipeline synth`: a {need / sq:.1f}x larger --scale)")
    return False, f"its squares span about {sq:.1f} px in these images ({how}; the detector needs >= {need:.0f} px)"


def _median_depth(sol: RigSolution, c: int, obj: np.ndarray) -> float:
    zs = []
    R, t = sol.ba.R[c], sol.ba.t[c]
    for p in sorted({int(p) for p in sol.ba.obs_pose[sol.ba.obs_cam == c]}):
        Rb, tb = sol.ba.board[p]
        zs.append(((obj.mean(0) @ Rb.T + tb) @ R.T + t)[2])
    return float(np.median(zs))


def select_cameras(session: dict, config: Config, where: str) -> tuple[list[str], list[tuple[str, str]]]:
    """The cameras to calibrate (session.json's order) after the config's ``cameras`` and
    ``exclude_cameras``, and those left out ``[(cam, reason)]``; ConfigError for a name
    session.json does not list."""
    cams = session["cameras"]
    for name in ("cameras", "exclude_cameras"):
        for c in getattr(config, name) or ():
            if c not in cams:
                raise ConfigError(f"calibrate config {name}: camera {c!r} is not in {where}'s cameras "
                                  f"({', '.join(cams)})")
    keep = [c for c in cams if (config.cameras is None or c in config.cameras)
            and c not in (config.exclude_cameras or ())]
    out = [(c, "left out by the config (cameras / exclude_cameras)") for c in cams if c not in keep]
    if not keep:
        raise ConfigError(f"calibrate config: cameras / exclude_cameras leave none of {where}'s cameras")
    return keep, out


#: Where a previous rig's files may sit in the folder session.json ``intrinsics`` names
#: (what ``calibrate --out`` writes, import_rig's layouts).
_RIG_FILES = (("rig.json", None), ("colmap/cameras.txt", "colmap/images.txt"), ("cameras.txt", "images.txt"),
              ("sparse/0/cameras.txt", "sparse/0/images.txt"), ("metashape/cameras.xml", None),
              ("cameras.xml", None))


def known_intrinsics(folder, session: dict, cams: list[str],
                     rig_folder=None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{cam: (K, dist)}`` from a previous rig, for the cameras of ``cams`` it holds; {}
    without one.  The rig is ``rig_folder`` (the stage's optional raw ``intrinsics`` input:
    ``capture-pipeline calibrate --intrinsics RIG``, a rig's ``intrinsics`` key in
    workspace.toml), else the folder inside the session that session.json's ``intrinsics``
    names: rig.json, a COLMAP text model, or a Metashape cameras.xml, read by
    capture_pipeline.exchange.rig.  Lenses are calibrated once, extrinsics per session: these
    intrinsics are held fixed and only the poses are solved."""
    where = f"{folder.location}/session.json"
    if rig_folder is not None:
        folder, sub, where = rig_folder, "", f"{rig_folder.location} (--intrinsics)"
    else:
        sub = session.get("intrinsics")
        if sub is None:
            return {}
        if not isinstance(sub, str) or sub.startswith("/") or ".." in sub.split("/"):
            raise InputError(f"{where} intrinsics: expected a folder inside the session holding a previous "
                             f"rig (rig.json, a COLMAP model or cameras.xml), found {sub!r}")
        sub = sub.strip("/")
    files = set(folder.files())
    rig = None
    for a, b in _RIG_FILES:
        pa, pb = (f"{sub}/{a}", f"{sub}/{b}" if b else None) if sub else (a, b)
        if pa not in files or (pb and pb not in files):
            continue
        loc = f"{folder.location}/{pa}"
        if a.endswith("rig.json"):
            rig = rigio.read_rig_json(folder.read_bytes(pa), loc)
        elif pb:
            rig = rigio.read_colmap_text(folder.read_bytes(pa), folder.read_bytes(pb), loc)
            rig["cameras"] = {k.split("/", 1)[0].rsplit(".", 1)[0]: v for k, v in rig["cameras"].items()}
        else:
            rig = rigio.read_metashape_xml(folder.read_bytes(pa), loc)
        break
    if rig is None:
        raise InputError(f"{where} intrinsics: no rig under {sub or '.'}/ (expected rig.json, a COLMAP text model "
                         "(cameras.txt + images.txt, at the top, under colmap/ or sparse/0/) or cameras.xml)")
    out = {}
    for cam in cams:
        c = rig["cameras"].get(cam)
        if c is None:
            continue
        if list(c["image_size"]) != list(session["resolution"]):
            raise InputError(f"{where} intrinsics: camera {cam}'s known intrinsics are for {c['image_size']}, "
                             f"the session's images are {session['resolution']}")
        out[cam] = (np.asarray(c["K"], np.float64), np.asarray(c["dist"], np.float64).ravel()[:5])
    if not out:
        raise InputError(f"{where} intrinsics: the rig under {sub}/ has none of the cameras {', '.join(cams)} "
                         f"(it has {', '.join(rig['cameras'])})")
    return out


def absurd_cameras(sol: RigSolution) -> dict[int, str]:
    """Cameras of a solved rig whose solution is not a calibration: a reprojection RMS over
    thresholds.CALIB_FAILED_RMS_PX, a focal length more than CALIB_FAILED_FOCAL_RATIO x (or
    under 1/that of) the median of the other cameras' (three or more cameras), or
    non-finite values.  ``{camera index: reason}``."""
    out = {}
    cams = sorted(sol.ba.K)
    f = {c: float(np.sqrt(abs(sol.ba.K[c][0, 0] * sol.ba.K[c][1, 1]))) for c in cams}
    for c in cams:
        rms = sol.ba.rms_px[c]
        if not (np.isfinite(sol.ba.K[c]).all() and np.isfinite(sol.ba.dist[c]).all() and np.isfinite(rms)):
            out[c] = "non-finite intrinsics or residuals"
            continue
        if rms > TH.CALIB_FAILED_RMS_PX:
            out[c] = (f"reprojection RMS {rms:.2f} px > {TH.CALIB_FAILED_RMS_PX:g} px "
                      "(thresholds.CALIB_FAILED_RMS_PX): the lens model does not fit its views")
            continue
        others = [f[o] for o in cams if o != c]
        if len(others) >= 2:
            ratio = f[c] / float(np.median(others))
            if not 1 / TH.CALIB_FAILED_FOCAL_RATIO <= ratio <= TH.CALIB_FAILED_FOCAL_RATIO:
                out[c] = (f"focal length {f[c]:.0f} px is {ratio:.3g} x the other cameras' median "
                          f"{np.median(others):.0f} px (thresholds.CALIB_FAILED_FOCAL_RATIO)")
    return out


def calibrate_session(folder, config: Config, intrinsics=None):
    """All the maths of the stage on a RawFolder (``intrinsics``: a previous rig's RawFolder
    whose intrinsics are held fixed); returns (rig dict, details dict, solution, extras)."""
    session = read_session(folder)
    where = f"{folder.location}/session.json"
    declared = list(session["cameras"])
    chosen, left_out = select_cameras(session, config, where)
    spec: BoardSpec = session["board_spec"]
    W, H = session["resolution"]
    session["cameras"] = chosen
    failed: dict | None = {} if config.min_cameras else None
    known = known_intrinsics(folder, session, chosen, intrinsics)
    dets, rejected, counts = detect_session(folder, session, config, failed)
    obj = spec.object_points()
    need = config.min_cameras or len(chosen)
    active = [c for c in range(len(chosen)) if dets[c]]

    def drop(cam_ix: list[int], why: list[str]) -> None:
        if failed is None:  # every chosen camera must calibrate
            raise InputError(why[0])
        for c, w in zip(cam_ix, why):
            failed[chosen[c]] = w
            active.remove(c)

    while True:
        if len(active) < need:
            raise InputError(f"{len(active)} of {len(chosen)} cameras calibrate, min_cameras is {need}: "
                             + "; ".join(failed[c] for c in chosen if c in (failed or {})))
        sub = {k: dets[c] for k, c in enumerate(active)}
        sizes = {k: (W, H) for k in sub}
        names = [chosen[c] for c in active]
        kn = {k: known[n] for k, n in enumerate(names) if n in known}
        try:
            sol = solve_rig(sub, obj, sizes, model=config.distortion_model, huber_px=config.huber_px,
                            outlier_factor=config.view_outlier_factor, outlier_px=config.outlier_px,
                            min_views=config.min_views, known=kn, cv_max_px=config.model_cv_max_px,
                            cv_fail_px=config.model_cv_fail_px)
        except DisconnectedCameras as exc:
            drop([active[k] for k in exc.cams],
                 [f"cameras {', '.join(names[k] for k in exc.cams)} share no board "
                  f"pose with the rest of the rig (connected to {names[0]}); capture poses that they and a "
                  "connected camera both see"] * len(exc.cams))
            continue
        except CameraFailed as exc:
            drop([active[exc.cam]], [f"camera {names[exc.cam]}: intrinsics failed: {exc.why}"])
            continue
        bad = absurd_cameras(sol)
        if bad:
            drop([active[k] for k in bad], [f"camera {names[k]}: calibration failed: {w}" for k, w in bad.items()])
            continue
        break
    cams = names
    dets = sub
    left_out += [(c, failed[c]) for c in chosen if failed and c in failed]
    rejected = [r for r in rejected if r[0] in cams]
    counts = {c: counts[c] for c in cams}
    session["cameras"] = cams
    session["declared_cameras"] = declared
    session["left_out"] = left_out
    session["known"] = kn
    for c, p, why in sol.rejected:
        rejected.append((cams[c], p, why))
    gx, gy = config.uncertainty_grid
    depth = {c: _median_depth(sol, c, obj) for c in dets}
    unc_maps = {c: projection_uncertainty_frames(sol.ba, c, sizes[c], depth[c], gx, gy) for c in dets}
    cross = None
    if config.cross_validate:
        cross = _cross_validate(dets, obj, sizes, sol, config, depth, gx, gy, kn)
    colour = _colour(folder, session, config, cams)
    rig = {"units": "mm", "cameras": {}}
    wt = world_transform(sol, session, f"{folder.location}/session.json")
    for c, cam in enumerate(cams):
        M = colour["matrices"].get(cam)
        R, t = np.asarray(sol.ba.R[c], np.float64), np.asarray(sol.ba.t[c], np.float64).reshape(3)
        if wt is not None:  # x_cam = R (M^T (X_w - c)) + t
            R, t = R @ wt[0].T, t - R @ wt[0].T @ wt[1]
        rig["cameras"][cam] = rigio.camera_entry(
            (W, H), sol.ba.K[c], sol.ba.dist[c], R, t, M, sol.ba.rms_px[c],
            float(np.sqrt(np.mean(unc_maps[c] ** 2))))
    rig["world"] = ("board pose %d of the session" % session["world"]["board_pose"]
                    if wt is not None else f"camera {cams[0]} (no 'world' in session.json)")
    extras = dict(session=session, dets=dets, rejected=rejected, counts=counts, unc_maps=unc_maps,
                  cross=cross, colour=colour, depth=depth, model_cv_max_px=config.model_cv_max_px)
    return rig, sol, extras


def split_poses(dets: dict) -> dict[int, int]:
    """Board pose -> half (0 or 1), balancing every camera's views between the halves:
    poses are taken in order and each goes to the half where the cameras seeing it have
    fewer views so far (an even/odd split leaves a camera with 7 views 2 / 5)."""
    seen: dict[int, list[int]] = {}
    for c, d in dets.items():
        for p in d:
            seen.setdefault(p, []).append(c)
    count = {c: [0, 0] for c in dets}
    out = {}
    for p in sorted(seen, key=lambda p: (min(len(dets[c]) for c in seen[p]), p)):
        deficit = sum(count[c][0] - count[c][1] for c in seen[p])
        h = 1 if deficit > 0 else 0
        out[p] = h
        for c in seen[p]:
            count[c][h] += 1
    return out


def _cross_validate(dets, obj, sizes, sol, config, depth, gx, gy, known=None):
    """Calibrate on two halves of the board poses (split_poses); per camera the projection
    difference map (px) between the two after the implied rotation (mrcal's
    cross-validation), or None when a half leaves a camera under-constrained."""
    halves = []
    # A half needs the 3 views Zhang's method needs per camera (the full solve needs
    # min_views); it starts from the full solution, so fewer views than that are fine.
    need = min(config.min_views, 3)
    half_of = split_poses(dets)
    for parity in (0, 1):
        sub = {c: {p: v for p, v in d.items() if half_of[p] == parity} for c, d in dets.items()}
        if any(len(v) < need for v in sub.values()):
            return None
        try:
            halves.append(solve_rig(sub, obj, sizes, model=config.distortion_model, huber_px=config.huber_px,
                                    outlier_factor=config.view_outlier_factor, outlier_px=config.outlier_px,
                                    min_views=need, init=sol, known=known))
        except (DisconnectedCameras, CameraFailed):
            return None
    a, b = halves
    return {c: projection_difference_implied((a.ba.K[c], a.ba.dist[c]), (b.ba.K[c], b.ba.dist[c]),
                                             sizes[c], depth[c], gx, gy)
            for c in dets}


def _colour(folder, session, config, cams):
    out = {"matrices": {}, "before": {}, "after": {}, "measured": {}, "de_before": {}, "de_after": {},
           "missing": []}
    chart = session.get("chart")
    if not chart:
        out["missing"] = list(cams)
        return out
    ref_name = chart.get("reference", col.REFERENCE)
    try:
        ref = col.reference_linear_srgb(ref_name)
    except KeyError:
        raise InputError(f"{folder.location}/session.json chart.reference: unknown chart {ref_name!r}") from None
    out["reference"] = ref
    transfer = session.get("transfer", "srgb")
    for cam in cams:
        files = _images_of(folder, "colorchecker", cam)
        if not files:
            out["missing"].append(cam)
            continue
        rel = files[min(files)]
        lin = to_linear(_decode(folder, rel, cam), transfer)
        quads = col.find_chart(_bgr8(lin))
        if quads is None:
            raise InputError(f"camera {cam}: no ColorChecker found in {folder.location}/{rel}")
        meas, _ = col.patch_means(lin, quads)
        valid = np.all(meas < config.colour_saturation, axis=1)
        if valid.sum() < 8:
            raise InputError(f"camera {cam}: {rel}: only {valid.sum()} of 24 chart patches unsaturated")
        M = col.fit_correction(meas, ref, affine=config.colour_affine, valid=valid)
        after = col.apply_correction(M, meas)
        out["matrices"][cam] = M
        out["measured"][cam] = meas
        out["after"][cam] = after
        out["de_before"][cam] = col.delta_e2000(np.clip(meas, 0, None), ref)
        out["de_after"][cam] = col.delta_e2000(np.clip(after, 0, None), ref)
    names = [c for c in cams if c in out["after"]]
    between = 0.0
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            between = max(between, float(np.mean(col.delta_e2000(np.clip(out["after"][a], 0, None),
                                                                 np.clip(out["after"][b], 0, None)))))
    out["between_max"] = between if len(names) > 1 else None
    return out


def run(inputs, config: Config) -> Result:
    folder = inputs["session"]
    rig, sol, ex = calibrate_session(folder, config, inputs.get("intrinsics"))
    return build_result(rig, sol, ex, config)


def build_result(rig: dict, sol: RigSolution, ex: dict, config: Config) -> Result:
    """The rig artifact: ``rig.json`` and its exports, ``calibration.json``, then the QA
    (metrics, tables, figures) from the solution ``sol`` and the session's extras ``ex``
    (session, detections, rejections, cross-validation, uncertainty maps, colour)."""
    r = Result(schema="rig")
    used = _members(r, rig, sol, ex, config)
    rms, unc, cv = _metrics(r, rig, sol, ex, used)
    _tables(r, sol, ex, used, rms, unc, cv)
    _figures(r, sol, ex)
    return r


def _members(r: Result, rig: dict, sol: RigSolution, ex: dict, config: Config) -> dict:
    """attrs, ``rig.json``, its exports and ``calibration.json``; returns the board views
    used per camera."""
    session, cams = ex["session"], ex["session"]["cameras"]
    spec: BoardSpec = session["board_spec"]
    W, H = session["resolution"]
    r.attrs = {"cameras": cams, "resolution": [W, H], "units": "mm", "board": spec.to_json(),
               "n_poses": len(sol.ba.board), "distortion_model": config.distortion_model,
               "models": {cam: sol.models.get(c, config.distortion_model) for c, cam in enumerate(cams)}}
    r.json("rig.json", rig)
    for name, (data, media) in rigio.rig_exports(rig).items():
        r.file(name, data, media)

    inl = sol.ba.inlier
    used = {cam: len(ex["dets"][c]) - sum(1 for cc, _, _ in sol.rejected if cc == c) for c, cam in enumerate(cams)}
    details = {"board": spec.to_json(), "images": ex["counts"], "used_views": used,
               "rejected": [{"camera": c, "pose": int(p), "reason": why} for c, p, why in ex["rejected"]],
               "corners_total": int(len(inl)), "corners_outliers": int((~inl).sum()),
               "spanning_tree": {cams[c]: (cams[int(p)] if p >= 0 else None) for c, p in enumerate(sol.parent)},
               "left_out": [{"camera": c, "reason": why} for c, why in session.get("left_out", [])],
               "models": {cam: {"model": sol.models.get(c, config.distortion_model), "why": sol.fits[c].why,
                                "halves_px": sol.fits[c].cv_px} for c, cam in enumerate(cams)},
               "mirrored_views": {c: n for c, n in session.get("mirrored_views", {}).items() if n and c in cams},
               "shared_poses": sol.W.tolist(), "ba_iterations": sol.ba.iterations,
               "sigma_px": float(np.sqrt(sol.ba.sigma2)),
               "intrinsics_std": {cams[c]: np.sqrt(np.maximum(np.diag(sol.ba.cov_intr[c]), 0)).tolist()
                                  for c in sol.ba.K}}
    r.json("calibration.json", details)
    return used


def _metrics(r: Result, rig: dict, sol: RigSolution, ex: dict, used: dict) -> tuple[list, list, list]:
    """Reprojection, uncertainty, cross-validation, detection and colour metrics; returns
    the per-camera RMS, uncertainty and cross-validation difference (None: skipped)."""
    cams = ex["session"]["cameras"]
    inl = sol.ba.inlier
    rms = [sol.ba.rms_px[c] for c in range(len(cams))]
    r.metric("rms_px_max", max(rms), threshold=TH.CALIB_RMS_MAX_PX, unit="px",
             label="worst camera reprojection RMS", headline=True)
    unc = [rig["cameras"][cam]["uncertainty_px"] for cam in cams]
    r.metric("uncertainty_px_max", max(unc), threshold=TH.CALIB_UNCERTAINTY_MAX_PX, unit="px",
             label="worst camera projection uncertainty (RMS over image, 1 sigma)", headline=True)
    if ex["cross"] is not None:
        cv = [float(np.sqrt(np.mean(ex["cross"][c] ** 2))) for c in range(len(cams))]
        r.metric("crossval_px_max", max(cv), threshold=TH.CALIB_CROSSVAL_MAX_PX, unit="px",
                 label="worst camera cross-validation difference (two halves of the board poses, implied "
                       "rotation fitted)", headline=True)
    else:
        cv = [None] * len(cams)
        r.metric("crossval_px_max", "n/a", label="cross-validation skipped (too few poses per half)")
    n_imgs = sum(ex["counts"].values())
    r.metric("detections_used", sum(used.values()), label="board views used")
    r.metric("detections_rejected", len(ex["rejected"]), label="board views rejected (see table)")
    frac = min(used[cam] / max(used[cam] + sum(1 for c, _, why in ex["rejected"] if c == cam and failed_check(why)),
                               1) for cam in cams)
    r.metric("detection_fraction_min", frac, threshold=TH.CALIB_MIN_DETECTION_FRACTION, compare=">=",
             label="lowest fraction of a camera's found boards that passed the checks (a wrong spec or bad "
                   "images; boards not found or mostly out of frame are not counted)")
    cvs = [f.cv_px for f in sol.fits.values() if f.cv_px is not None]
    if cvs:
        r.metric("model_halves_px_max", max(cvs), threshold=ex.get("model_cv_max_px"), unit="px",
                 label="worst camera's lens model: calibrations on two halves of its views differ by this RMS over "
                       "the whole image (a model the views do not pin down; see the cameras table's model_why)")
    left = ex["session"].get("left_out", [])
    r.metric("cameras_left_out", len(left), label="cameras left out (see the left_out table)"
             + (": " + ", ".join(c for c, _ in left) if left else ""))
    r.metric("images", n_imgs, label="board images read")
    r.timing("bundle_adjustment", sol.ba.seconds)  # event log only: wall time is not a result
    r.metric("corners", int(inl.sum()), label="corners in the final solve")
    for c, cam in enumerate(cams):
        r.metric(f"rms_px/{cam}", rms[c], threshold=TH.CALIB_RMS_MAX_PX, unit="px", label=f"{cam} RMS")
    colour = ex["colour"]
    if colour["after"]:
        da = [float(np.mean(colour["de_after"][c])) for c in colour["after"]]
        r.metric("delta_e_after_max", max(da), threshold=TH.CALIB_DE_REFERENCE_MAX,
                 label="worst camera mean CIEDE2000 to the chart after correction", headline=True)
        if colour["between_max"] is not None:
            r.metric("delta_e_between_max", colour["between_max"], threshold=TH.CALIB_DE_BETWEEN_MAX,
                     label="worst camera pair mean CIEDE2000 after correction", headline=True)
    if colour["missing"]:  # information, not a failure: the chart is optional
        r.metric("colour_missing", len(colour["missing"]),
                 label="cameras without a chart image (the chart is optional: identity colour matrix)")
    return rms, unc, cv


def _tables(r: Result, sol: RigSolution, ex: dict, used: dict, rms: list, unc: list, cv: list) -> None:
    """Per camera, rejected views and (with a chart) colour tables."""
    cams, colour = ex["session"]["cameras"], ex["colour"]
    rows = []
    for c, cam in enumerate(cams):
        K, d = sol.ba.K[c], sol.ba.dist[c]
        std = np.sqrt(np.maximum(np.diag(sol.ba.cov_intr[c]), 0))
        rows.append({"camera": cam, "images": ex["counts"][cam], "used": used[cam],
                     "rejected": ex["counts"][cam] - used[cam], "rms_px": round(rms[c], 4),
                     "fx": round(K[0, 0], 3), "fy": round(K[1, 1], 3), "cx": round(K[0, 2], 3), "cy": round(K[1, 2], 3),
                     "sd_fx": round(std[0], 4), "k1": round(d[0], 5), "k2": round(d[1], 5),
                     "uncertainty_px": round(unc[c], 4), "crossval_px": None if cv[c] is None else round(cv[c], 4),
                     "model": sol.models.get(c, ""), "model_why": sol.fits[c].why,
                     "tree_parent": None if sol.parent[c] < 0 else cams[int(sol.parent[c])]})
    r.table("cameras", rows, caption="per camera: detections, reprojection RMS, intrinsics and uncertainty")
    r.table("rejected", [{"camera": c, "pose": int(p), "reason": why} for c, p, why in ex["rejected"]],
            caption="board views rejected, with the reason")
    r.table("left_out", [{"camera": c, "reason": why} for c, why in ex["session"].get("left_out", [])],
            caption="cameras of session.json left out of the rig, with the reason (config, or failed under "
                    "min_cameras)")
    if colour["after"]:
        r.table("colour", [{"camera": cam, "de_before_mean": round(float(np.mean(colour["de_before"][cam])), 3),
                            "de_after_mean": round(float(np.mean(colour["de_after"][cam])), 3),
                            "de_after_max": round(float(np.max(colour["de_after"][cam])), 3)}
                           for cam in colour["after"]], caption="CIEDE2000 to the chart reference, per camera")


def _figures(r: Result, sol: RigSolution, ex: dict) -> None:
    """Residuals, coverage, uncertainty, the rig in 3D, the camera graph and colour patches."""
    session, cams, colour = ex["session"], ex["session"]["cameras"], ex["colour"]
    spec: BoardSpec = session["board_spec"]
    W, H = session["resolution"]
    inl = sol.ba.inlier
    names, szs = cams, [(W, H)] * len(cams)
    pxc = [sol.ba.obs_px[(sol.ba.obs_cam == c) & inl] for c in range(len(cams))]
    rsc = [sol.ba.residuals[(sol.ba.obs_cam == c) & inl] for c in range(len(cams))]
    r.figure("residual_histogram", rep.residual_histogram(sol.ba.residuals[inl], TH.CALIB_RMS_MAX_PX),
             caption="corner residuals after bundle adjustment (all cameras)")
    r.figure("residual_vectors", rep.residual_vectors(names, szs, pxc, rsc), caption="image-space residual vectors")
    r.figure("coverage", rep.coverage(names, szs, pxc), caption="where each camera saw board corners")
    r.figure("uncertainty", rep.uncertainty_maps(names, szs, [ex["unc_maps"][c] for c in range(len(cams))]),
             caption="projection uncertainty (1 sigma, worst direction; mrcal's definition: the point held "
                     "fixed relative to the observed board poses) at the board's median distance")
    obj = spec.object_points()
    nx, ny = spec.squares_x - 1, spec.squares_y - 1
    corner_idx = [0, nx - 1, nx * ny - 1, nx * (ny - 1)]
    boards = np.array([obj[corner_idx] @ Rb.T + tb for Rb, tb in sol.ba.board.values()])
    extr = [(sol.ba.R[c], sol.ba.t[c]) for c in range(len(cams))]
    r.figure("rig_3d", rep.rig_3d(names, extr, [sol.ba.K[c] for c in range(len(cams))], szs, boards),
             caption="camera frusta and board poses (world = first camera)")
    centres = np.array([-R.T @ t for R, t in extr])
    r.figure("camera_graph", rep.camera_graph(names, centres, sol.W, sol.parent),
             caption="camera graph: shared board poses and the spanning tree used for initialisation")
    if colour["after"]:
        cn = list(colour["after"])
        r.figure("colour_patches", rep.chart_patches(cn, [colour["measured"][c] for c in cn],
                                                     [colour["after"][c] for c in cn], colour["reference"]),
                 caption="chart patches per camera before / after colour correction")


STAGE = register(Stage(name="calibrate", level="rig", inputs=(Raw("session"), Raw("intrinsics", optional=True)),
                       config=Config,
                       version=VERSION, run=run, module=__name__,
                       doc="rig calibration: intrinsics, extrinsics (one bundle adjustment), colour correction"))
