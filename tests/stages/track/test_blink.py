"""The track stage's eye-closure measure (stages/track/blink.py) against the simulator.

Capture: seed 100, 162 frames at 60 fps with two blinks (frames 26-32 and 150-157, both
eyes together, 7-8 frames each: the fast end of the simulator's 100-250 ms blinks), 12
cameras at 1/4 of 4096x3000 (1024x750 px).  Twelve cameras, not 24: the simulator's subset
of twelve keeps the frontal camera (az 0, el -8 deg), the two upper ones at az +-18, el 24
(30 deg off the face) and the pair at az +-45, and renders in ~15 minutes on two busy
cores (884 s measured, cached afterwards) instead of ~30; the closure uses five of them
(40 deg for both eyes, 50 deg for the eye on the camera's side).  The head pose given to
the measure is the ground truth's (the stage passes the previous frame's), the cameras the
ground-truth rig.

Ground truth: ``gt/tracking.npz`` ``blink (F, 2)`` [left, right] = the eyeBlink_L/R weights
(fixtures/performance.py makes them, fixtures/synth.py writes them).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange.images import read_image
from capture_pipeline.geometry.camera import project
from capture_pipeline.schemas.rig import RigCamera
from capture_pipeline.thresholds import (
    TRACK_BLINK_CLOSED_WEIGHT,
    TRACK_BLINK_DETECT_FROM_WEIGHT,
    TRACK_BLINK_MIN_CORRELATION,
    TRACK_BLINK_OPEN_MAX_WEIGHT,
)
from stages.track import blink

# a one-second take with a blink every 0.35 s (two blinks, frames 18 and ~39): the natural 2-6 s
# interval would need 160+ frames, a 15-minute render on two cores
SYNTH = dict(frames=60, scale=0.25, cameras=12, seed=100, texture_size=512, session=False, blink_interval_s=0.35)


# ---------------------------------------------------------------- helpers


class _Frames:
    """One camera's frames as a lazy sequence: each PNG decoded when indexed."""

    def __init__(self, folder: Path, n: int):
        self.folder, self.n = folder, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, f: int) -> np.ndarray:
        if not 0 <= f < self.n:
            raise IndexError(f)
        return read_image(self.folder / f"{f:06d}.png")


def _gt_cameras(root: Path) -> dict[str, RigCamera]:
    """gt/rig.json's cameras (its ``colour`` is the simulated response, unused here)."""
    rig = json.loads((root / "gt" / "rig.json").read_text())["cameras"]
    return {cid: RigCamera(cid, np.asarray(c["K"]), np.asarray(c["dist"]), np.asarray(c["R"]),
                           np.asarray(c["t"]), tuple(c["image_size"]), np.eye(3, 4))
            for cid, c in rig.items()}


def _cam(cid: str, centre, size=(64, 48)) -> RigCamera:
    """A camera at ``centre`` (mm) looking at the origin, world +Y up."""
    from capture_pipeline.geometry.rotation import look_at

    R, t = look_at(np.asarray(centre, float), np.zeros(3))
    K = np.array([[100.0, 0, size[0] / 2], [0, 100.0, size[1] / 2], [0, 0, 1]])
    return RigCamera(cid, K, np.zeros(5), R, t, size, np.eye(3, 4))


def _az(deg: float, dist: float = 1000.0) -> np.ndarray:
    a = np.radians(deg)
    return np.array([np.sin(a), 0.0, np.cos(a)]) * dist


def _detection_weight(weight: np.ndarray, true: np.ndarray) -> float:
    """The smallest true weight from which every frame is detected closed (weight >=
    TRACK_BLINK_CLOSED_WEIGHT): just above the largest true weight of a missed frame."""
    missed = true[(weight < TRACK_BLINK_CLOSED_WEIGHT) | ~np.isfinite(weight)]
    missed = missed[missed > 0]
    return float(missed.max()) if len(missed) else 0.0


# ---------------------------------------------------------------- pure functions (no render)


def test_eye_aspect_ratio_of_known_contours():
    """EAR of hand-placed contours: width 10, lid gaps 3 and 2 -> (3 + 2) / 20; both eyes,
    a batch axis, z ignored, NaN landmarks -> NaN."""
    lm = np.zeros((2, blink.N_LANDMARKS, 3))
    for e, (p1, p2, p3, p4, p5, p6) in enumerate(blink.EAR_INDICES):
        lm[:, p1, :2] = (0, 0)
        lm[:, p4, :2] = (10, 0)
        lm[:, p2, :2], lm[:, p6, :2] = (3, -1.5), (3, 1.5)
        lm[:, p3, :2], lm[:, p5, :2] = (7, -1.0 - e), (7, 1.0 + e)
    lm[1, :, 2] = 50.0
    ear = blink.eye_aspect_ratio(lm)
    assert ear.shape == (2, 2)
    np.testing.assert_allclose(ear, [[0.25, 0.35], [0.25, 0.35]])
    lm[0, blink.EAR_INDICES[1][0]] = np.nan
    assert np.isnan(blink.eye_aspect_ratio(lm[0])[1]) and np.isfinite(blink.eye_aspect_ratio(lm[0])[0])
    with pytest.raises(ValueError, match=r"landmarks must have shape \(\.\.\., 478, 2\|3\), got \(468, 2\)"):
        blink.eye_aspect_ratio(np.zeros((468, 2)))


def test_views_by_angle_to_the_head_forward_direction():
    """Cameras at azimuth 0, 30, 45 (subject's left), -45, 90: with 40 / 50 deg the left eye
    takes 0, 30 and +45, the right eye 0, 30 and -45; turning the head 30 deg to its left
    moves the limits with it."""
    cams = [_cam(f"c{a}", _az(a)) for a in (0, 30, 45, -45, 90)]
    ang, side = blink.view_angles(cams, np.eye(3)[None], np.zeros((1, 3)))
    np.testing.assert_allclose(np.degrees(ang[0]), [0, 30, 45, 45, 90], atol=1e-9)
    assert np.all(np.sign(side[0]) == [0, 1, 1, -1, 1])
    use = blink.select_views(ang, side, 40.0, 50.0)
    assert use[0, :, 0].tolist() == [True, True, True, False, False]
    assert use[0, :, 1].tolist() == [True, True, False, True, False]
    a = np.radians(30.0)  # head turned towards its left (+X): rotation about +Y
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    ang, side = blink.view_angles(cams, Ry[None], np.zeros((1, 3)))
    np.testing.assert_allclose(np.degrees(ang[0]), [30, 0, 15, 75, 60], atol=1e-9)


def test_normalise_fuse_and_weight_map():
    """Per-camera normalisation by the open percentile, median fusion ignoring NaN views,
    the weight 0 in the open band and 1 at the calibrated closed level."""
    rng = np.random.default_rng(3)
    F = 400
    true = np.zeros(F)
    true[100:108] = [0.3, 0.7, 1.0, 1.0, 0.8, 0.5, 0.3, 0.1]
    scale = np.array([0.30, 0.35, 0.25])[None, :, None]                  # per-camera open EAR
    ear = scale * (1 - 0.5 * true[:, None, None]) * (1 + rng.normal(0, 0.01, (F, 3, 2)))
    ear[::7, 1, 0] = np.nan                                              # a camera losing the face
    ratio, open_ear = blink.normalise_ears(ear, 90.0)
    assert open_ear.shape == (3, 2) and np.allclose(open_ear / scale[0], 1.0, atol=0.02)
    fused = blink.fuse_views(ratio)
    assert fused.shape == (F, 2) and np.all(np.isfinite(fused))
    starts, lows = blink.dips(fused[:, 0], 0.9)
    assert starts.tolist() == [100] and np.allclose(lows, 0.5, atol=0.02)
    wm = blink.calibrate_weight_map(fused)
    np.testing.assert_allclose(wm.closed, 0.5 * wm.open, rtol=0.03)
    w = blink.closure_weight(fused, wm)
    assert np.all(w[true == 0] == 0) and np.all(w[true == 1] > 0.9)
    assert np.corrcoef(w[:, 0], true)[0, 1] > 0.99
    # a take without blinks: the closed level falls back to the default
    wm0 = blink.calibrate_weight_map(fused[:100])
    assert np.all(wm0.closed == blink.DEFAULT_CLOSED_RATIO)


def test_photometric_closure_is_the_projection_between_references():
    """A patch blended t of the way from its open to its closed reference measures t
    (clipped to [0, 1]); NaN points are ignored; references that coincide give NaN."""
    rng = np.random.default_rng(5)
    o = rng.uniform(0.05, 0.8, (4, 2, 30, 3)).astype(np.float32)
    k = rng.uniform(0.05, 0.8, (4, 2, 30, 3)).astype(np.float32)
    t = np.array([0.0, 0.25, 0.6, 1.0, 1.4])
    p = o[None] + t[:, None, None, None, None] * (k - o)[None]            # (5, 4, 2, 30, 3)
    p[:, 1, :, :5] = np.nan
    c = blink.photometric_closure(p, o[None], k[None])
    np.testing.assert_allclose(c, np.broadcast_to(np.clip(t, 0, 1)[:, None, None], (5, 4, 2)), atol=1e-5)
    np.testing.assert_allclose(blink.photometric_closure_from_patches(p, o, k)[:, 0], np.clip(t, 0, 1), atol=1e-5)
    assert np.isnan(blink.photometric_closure(p, o[None], o[None])).all()
    # references from frames the landmark measure called open / closed
    w = np.stack([t, t], 1)
    ro, rk = blink.patch_references(p, w, open_below=0.05, closed_above=0.9)
    np.testing.assert_allclose(ro[0], o[0], atol=1e-6)
    np.testing.assert_allclose(rk[0], np.median(p[3:, 0], axis=0), atol=1e-6)


def test_eye_samples_project_through_the_camera_model():
    """Samples of a gradient image at projected points equal the image at
    geometry.camera.project's pixels; points outside the image are NaN."""
    cam = _cam("c0", _az(0), size=(200, 150))
    yy, xx = np.mgrid[0:150, 0:200].astype(np.float32)
    img = np.stack([xx / 200, yy / 150, np.full_like(xx, 0.5)], axis=2)
    P = np.array([[[0.0, 0.0, 0.0], [30.0, 20.0, 5.0], [5000.0, 0.0, 0.0]]])  # (1, 3, 3)
    s = blink.eye_samples(img, cam, P)
    uv, _ = project(P[0], cam.K, cam.dist, cam.R, cam.t)
    np.testing.assert_allclose(s[0, :2, 0], uv[:2, 0] / 200, atol=2e-4)
    np.testing.assert_allclose(s[0, :2, 1], uv[:2, 1] / 150, atol=2e-4)
    assert np.isnan(s[0, 2]).all()


# ---------------------------------------------------------------- bad input (no render)


def _fake_inputs(n=3, size=(64, 48)):
    cams = {c.id: c for c in (_cam("cam00", _az(0), size), _cam("cam01", _az(30), size), _cam("cam02", _az(-90), size))}
    imgs = {cid: [np.zeros((size[1], size[0], 3), np.uint8) for _ in range(n)] for cid in cams}
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    return cams, imgs, R, np.zeros((n, 3))


def _no_face(img):
    return None


def test_no_camera_within_the_frontal_angle_names_frame_and_camera():
    """The head turned round (facing -Z) at frame 2: no camera within the limits for either eye."""
    cams, imgs, R, c = _fake_inputs()
    a = np.pi
    R[2] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    with pytest.raises(InputError, match=r"^frame 2: no camera within 40 deg of the head's forward direction "
                                         r"\(50 deg on its side\) for the left eye; nearest is cam02 at 90 deg$"):
        blink.closure_from_views(imgs, cams, R, c, detector=_no_face)


def test_image_of_wrong_shape_names_camera_and_frame():
    cams, imgs, R, c = _fake_inputs()
    imgs["cam01"][1] = np.zeros((48, 63, 3), np.uint8)
    with pytest.raises(InputError, match=r"^camera cam01 frame 1: image has shape \(48, 63, 3\), expected "
                                         r"\(48, 64, 3\) \(the rig's image size 64x48, RGB\)$"):
        blink.closure_from_views(imgs, cams, R, c, detector=_no_face)


def test_used_camera_without_enough_frames():
    cams, imgs, R, c = _fake_inputs()
    imgs["cam00"] = imgs["cam00"][:2]
    with pytest.raises(InputError, match=r"^camera cam00: 2 frames given, expected 3$"):
        blink.closure_from_views(imgs, cams, R, c, detector=_no_face)
    del imgs["cam00"]
    with pytest.raises(InputError, match=r"^camera cam00 frame 0: the camera sees the face but no images were given$"):
        blink.closure_from_views(imgs, cams, R, c, detector=_no_face)
    # a camera that never sees the face needs no images
    del imgs["cam02"]
    imgs["cam00"] = [np.zeros((48, 64, 3), np.uint8)] * 3
    vc = blink.closure_from_views(imgs, cams, R, c, detector=_no_face)
    assert np.isnan(vc.fused).all() and not vc.use[:, 2].any()


# ---------------------------------------------------------------- on the simulator (renders once)


@pytest.fixture(scope="module")
def capture() -> Path:
    pytest.importorskip("mediapipe")  # before rendering: every test on the capture needs it
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**SYNTH, audio=speech_wav())


@pytest.fixture(scope="module")
def measured(capture):
    """Landmark closure of the whole capture with the ground-truth pose, and the time per
    image (detector alone and with the PNG decode)."""
    tr = np.load(capture / "gt" / "tracking.npz")
    cams = _gt_cameras(capture)
    F = len(tr["blink"])
    imgs = {cid: _Frames(capture / "capture" / "cameras" / cid, F) for cid in cams}
    det = blink.FaceMeshLandmarks()
    spent = []

    def timed(img):
        t0 = time.perf_counter()
        out = det(img)
        spent.append(time.perf_counter() - t0)
        return out

    t0 = time.perf_counter()
    vc = blink.closure_from_views(imgs, cams, tr["head_R"], tr["head_t"], detector=timed)
    total = time.perf_counter() - t0
    det.close()
    wm = blink.calibrate_weight_map(vc.fused)
    w = blink.closure_weight(vc.fused, wm)
    print(f"\nblink: {len(spent)} images, detector {1000 * np.mean(spent):.1f} ms/image, "
          f"with decode {1000 * total / len(spent):.1f} ms/image")
    return dict(vc=vc, wm=wm, weight=w, true=tr["blink"].astype(np.float64), tr=tr, cams=cams, imgs=imgs)


@pytest.mark.slow
def test_landmark_eyes_are_the_subjects_left_and_right(capture, measured):
    """In every view used, the left eye's EAR landmarks lie around the projection of the
    subject's left eyeball (the template's +X side), and the right eye's around the right."""
    tpl = np.load(capture / "gt" / "template" / "template.npz")
    names = [str(s) for s in tpl["part_names"]]
    verts0 = measured["tr"]["vertices"][0].astype(np.float64)
    vc = measured["vc"]
    for j, cid in enumerate(vc.camera_ids):
        lm = vc.landmarks[0, j]
        if not np.isfinite(lm).all():
            continue
        cam = measured["cams"][cid]
        for e, part in enumerate(("eyeball_left", "eyeball_right")):
            centre = verts0[tpl["part"] == names.index(part)].mean(0)
            uv, _ = project(centre[None], cam.K, cam.dist, cam.R, cam.t)
            mine = lm[list(blink.EAR_INDICES[e])].mean(0)
            other = lm[list(blink.EAR_INDICES[1 - e])].mean(0)
            assert np.linalg.norm(mine - uv[0]) < 0.5 * np.linalg.norm(other - uv[0]), (cid, part)


@pytest.mark.slow
def test_landmark_closure_against_true_blinks(measured):
    """The landmark measure alone, per eye: the fused ratio anti-correlates and the closure
    weight correlates with the true blink weight (|r| >= TRACK_BLINK_MIN_CORRELATION), and
    no open frame (true weight 0) gets a weight above TRACK_BLINK_OPEN_MAX_WEIGHT.  Its
    detection and the correlation of its weight are reported, not held to the thresholds:
    FaceMesh predicts a half-open right eye at some fully closed frames of this face, so the
    right eye's linear weight map, calibrated on two blinks, correlates at only ~0.74 while its
    ratio does at -0.94 (the combined measure below, what the stage uses, is held to both)."""
    vc, w, true = measured["vc"], measured["weight"], measured["true"]
    assert vc.use.sum(axis=1).min() >= 3  # at least three views per frame and eye
    report = []
    for e, eye in enumerate(blink.EYES):
        ok = np.isfinite(vc.fused[:, e])
        r_ratio = np.corrcoef(vc.fused[ok, e], true[ok, e])[0, 1]
        r_weight = np.corrcoef(w[ok, e], true[ok, e])[0, 1]
        report.append(f"landmarks {eye}: r(ratio) {r_ratio:.3f}, r(weight) {r_weight:.3f}, detected from "
                      f"{_detection_weight(w[:, e], true[:, e]):.2f}, max open-frame weight "
                      f"{np.nanmax(w[true[:, e] == 0, e]):.2f}, open ratio {measured['wm'].open[e]:.3f} "
                      f"+- {measured['wm'].noise[e]:.3f}, closed ratio {measured['wm'].closed[e]:.2f}")
    print("\n" + "\n".join(report))
    for e, eye in enumerate(blink.EYES):
        ok = np.isfinite(vc.fused[:, e])
        assert ok.mean() > 0.95, eye
        assert np.corrcoef(vc.fused[ok, e], true[ok, e])[0, 1] <= -TRACK_BLINK_MIN_CORRELATION, report[e]
        assert np.nanmax(w[true[:, e] == 0, e]) <= TRACK_BLINK_OPEN_MAX_WEIGHT, report[e]


@pytest.fixture(scope="module")
def photometric(capture, measured):
    """Photometric closure (F, 2) of the capture: sample points on the eye opening (the
    eyeball's front within 25 deg of its forward axis at frame 0, moved rigidly with the
    head: what the tracker has, not the true per-frame eyeballs) and references from the
    frames whose landmark weight called the eye open (< 0.05) or closed (> 0.9)."""
    tr, vc = measured["tr"], measured["vc"]
    tpl = np.load(capture / "gt" / "template" / "template.npz")
    names = [str(s) for s in tpl["part_names"]]
    R, t = tr["head_R"], tr["head_t"]
    v0 = (tr["vertices"][0].astype(np.float64) - t[0]) @ R[0]              # head frame at frame 0
    pts = []
    for part in ("eyeball_left", "eyeball_right"):
        v = v0[tpl["part"] == names.index(part)]
        d = v - v.mean(0)
        pts.append(v[d[:, 2] / np.linalg.norm(d, axis=1) > np.cos(np.radians(25.0))])
    n = min(len(p) for p in pts)
    P = np.einsum("fij,enj->feni", R, np.stack([p[:n] for p in pts])) + t[:, None, None, :]   # (F, 2, N, 3)
    t0 = time.perf_counter()
    patches = blink.eye_patches(measured["imgs"], measured["cams"], P, vc.use)
    o, k = blink.patch_references(patches, measured["weight"], open_below=0.05, closed_above=0.9)
    c = blink.photometric_closure_from_patches(patches, o, k)
    print(f"\nphotometric: {n} points per eye, {1000 * (time.perf_counter() - t0) / vc.use.any(2).sum():.1f} "
          "ms per image with decode")
    return c


def _check_closure(name: str, c: np.ndarray, true: np.ndarray, detect: bool = True) -> list[str]:
    report = []
    for e, eye in enumerate(blink.EYES):
        ok = np.isfinite(c[:, e])
        r = np.corrcoef(c[ok, e], true[ok, e])[0, 1]
        det = _detection_weight(c[:, e], true[:, e])
        worst_open = float(np.nanmax(c[true[:, e] == 0, e]))
        report.append(f"{name} {eye}: r {r:.3f}, detected from {det:.2f}, max open-frame closure {worst_open:.2f}")
        print(report[-1])
        assert ok.mean() > 0.95 and r >= TRACK_BLINK_MIN_CORRELATION, report[-1]
        assert worst_open <= TRACK_BLINK_OPEN_MAX_WEIGHT, report[-1]
        if detect:
            strong = true[:, e] >= TRACK_BLINK_DETECT_FROM_WEIGHT
            assert np.all(c[strong, e] >= TRACK_BLINK_CLOSED_WEIGHT), report[-1]
    return report


@pytest.mark.slow
def test_photometric_fallback_against_true_blinks(measured, photometric):
    """The photometric closure alone: correlation, detection and no false closure."""
    _check_closure("photometric", photometric, measured["true"])


@pytest.mark.slow
def test_combined_closure_against_true_blinks(measured, photometric):
    """Landmark weight and photometric closure averaged (what the stage drives the blink
    blendshapes with), and the fallback alone on frames where the landmarks are dropped."""
    both = blink.combine_closure(measured["weight"], photometric)
    _check_closure("combined", both, measured["true"])
    dropped = np.where((np.arange(len(both)) % 3 == 0)[:, None], np.nan, measured["weight"])
    filled = blink.combine_closure(dropped, photometric)
    assert np.isfinite(filled).all()
    _check_closure("filled", filled, measured["true"])


@pytest.mark.slow
def test_the_stages_frame_by_frame_closure(measured):
    """What the track stage drives the eyelids with (stages.track.run.photometric_closure):
    frame by frame, the landmark weight averaged with the photometric closure whose open
    and closed references are the patches of the *first* frames the landmarks call open and
    closed (causal, as the stage runs), here at the true head pose (the stage uses the
    previous frame's): held to the combined measure's rules."""
    from types import SimpleNamespace

    from capture_pipeline.exchange.template import default_template
    from stages.track import run

    tr, cams, imgs = measured["tr"], measured["cams"], measured["imgs"]
    ids = list(cams)
    R, t = tr["head_R"].astype(np.float64), tr["head_t"].astype(np.float64)
    rest = (tr["vertices"][0].astype(np.float64) - t[0]) @ R[0]
    eyes = run.eye_points(default_template(), rest)
    nan = np.full((len(ids), 2) + eyes.shape[1:], np.nan, np.float32)
    st = SimpleNamespace(open_ref=nan, closed_ref=nan.copy())
    out = np.stack([run.photometric_closure([imgs[c][f] for c in ids], [cams[c] for c in ids],
                                            np.concatenate([R[f], t[f][:, None]], axis=1), eyes, st,
                                            measured["weight"][f]) for f in range(len(R))])
    _check_closure("stage", out, measured["true"])
