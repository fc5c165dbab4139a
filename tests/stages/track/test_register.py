"""Frame-1 registration (stages/track/register.py, stages/track/landmarks.py) against the simulator.

Capture: ``cached_synth(frames=4, scale=0.25, cameras=12, seed=3, texture_size=512,
session=False, audio=speech_wav())`` (1024x750 px, ~40 s to render once), frame 0; the
cameras are the ground-truth rig.  FaceMesh finds the face in 6 of the 12 views (the
others look at the side or back of the head).

Tolerances, and why: FaceMesh's landmarks on a 1024x750 view scatter by ~2 px between
views (reprojection RMS median 2.3 px here), about 1 mm at the cameras' ~0.43 mm/px, and
their meaning drifts along the skin between subjects (the correspondence was derived on
another subject, seed 11); measured on this capture: triangulated points 1.0 mm median from
the true surface, 2.6 mm median from their corresponded vertex (1.2 mm normal, 2.0 mm
along the skin).  The fit cannot recover the subject's offset outside the identity basis
(gt/deformation.npz, 1.75 mm RMS): with *perfect* landmark points at the same vertices it
reaches 2.1 mm mean over the tracked region, 1.5 deg and 1.7 mm of pose error, so the
brief's 1 deg / 2 mm pose and 2.5 mm mesh targets are not met from landmarks alone (the
silhouette and photometric terms are for that); the bounds below are the measured values
with a margin.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.camera import project
from capture_pipeline.geometry.rotation import look_at, rotmat
from capture_pipeline.schemas.rig import RigCamera
from stages.track import landmarks as lmk
from stages.track import register as reg

SYNTH = dict(frames=4, scale=0.25, cameras=12, seed=3, texture_size=512, session=False)
#: The subject the correspondence asset was derived on (never evaluated on).
DERIVE = dict(frames=2, scale=0.25, cameras=12, seed=11, texture_size=512, session=False)


def _gt_cameras(root: Path) -> dict[str, RigCamera]:
    rig = json.loads((root / "gt" / "rig.json").read_text())["cameras"]
    return {cid: RigCamera(cid, np.asarray(c["K"]), np.asarray(c["dist"]), np.asarray(c["R"]),
                           np.asarray(c["t"]), tuple(c["image_size"]), np.eye(3, 4))
            for cid, c in rig.items()}


def _images(root: Path, cams, f: int) -> dict:
    from capture_pipeline.exchange.images import read_image

    return {cid: read_image(root / "capture" / "cameras" / cid / f"{f:06d}.png") for cid in cams}


def _ring(n: int = 6, radius: float = 1000.0, spread_deg: float = 60.0) -> list[RigCamera]:
    """``n`` cameras on an arc in front of the origin, looking at it."""
    cams = []
    for i, a in enumerate(np.radians(np.linspace(-spread_deg, spread_deg, n))):
        R, t = look_at(np.array([np.sin(a), 0.1 * (i % 2), np.cos(a)]) * radius, np.zeros(3))
        K = np.array([[2300.0, 0, 511.5], [0, 2300.0, 374.5], [0, 0, 1]])
        cams.append(RigCamera(f"c{i}", K, np.array([-0.05, 0.02, 0, 0, 0]), R, t, (1024, 750), np.eye(3, 4)))
    return cams


def _rot_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


# ---------------------------------------------------------------- pure functions


def test_triangulate_recovers_points_and_rejects_a_bad_view():
    """Exact projections -> exact points; 0.5 px noise plus one view off by 40 px on a third of
    the points -> that view rejected, points within 0.5 mm, RMS near the noise."""
    rng = np.random.default_rng(0)
    cams = _ring()
    X = rng.normal(0, 40, (60, 3))
    px = np.stack([project(X, c.K, c.dist, c.R, c.t)[0] for c in cams])
    t = lmk.triangulate(px, cams)
    assert t.ok.all() and np.abs(t.points - X).max() < 1e-6 and (t.n_views == 6).all()
    noisy = px + rng.normal(0, 0.5, px.shape)
    noisy[2, :20] += 40.0
    noisy[4, 50:] = np.nan
    t = lmk.triangulate(noisy, cams)
    assert t.ok.all()
    assert not t.inliers[2, :20].any() and t.inliers[2, 20:].all()
    assert np.linalg.norm(t.points - X, axis=1).max() < 0.5
    assert 0.2 < np.median(t.rms) < 1.0


def test_triangulate_flags_degenerate_and_single_views():
    """Cameras sharing one centre give no depth (DEGENERATE); a point seen once is FEW_VIEWS."""
    X = np.array([[0.0, 0, 0], [10, 5, 0]])
    cams = []
    for k, tgt in enumerate([(0, 0, 0), (30, 0, 0), (-30, 10, 0)]):
        R, t = look_at(np.array([0.0, 0, 1000]), np.array(tgt, float))
        cams.append(RigCamera(f"s{k}", np.array([[2000.0, 0, 512], [0, 2000, 375], [0, 0, 1]]), np.zeros(5),
                              R, t, (1024, 750), np.eye(3, 4)))
    px = np.stack([project(X, c.K, c.dist, c.R, c.t)[0] for c in cams])
    t = lmk.triangulate(px, cams)
    assert (t.status == lmk.DEGENERATE).all() and np.isnan(t.points).all()
    px2 = np.stack([project(X, c.K, c.dist, c.R, c.t)[0] for c in _ring(3)])
    px2[1:, 1] = np.nan
    t = lmk.triangulate(px2, _ring(3))
    assert t.status.tolist() == [lmk.OK, lmk.FEW_VIEWS]


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    a = rng.normal(0, 50, (30, 3))
    R = rotmat([0.1, -0.3, 0.2])
    b = 1.07 * a @ R.T + [5.0, -2.0, 30.0]
    s, R2, t2 = reg.umeyama(a, b)
    assert abs(s - 1.07) < 1e-9 and np.allclose(R2, R) and np.allclose(t2, [5, -2, 30])
    s, R3, _ = reg.umeyama(a, b, with_scale=False)
    assert s == 1.0 and np.allclose(R3, R)


def test_correspondence_asset_is_valid_for_the_ict_template():
    from capture_pipeline.exchange.template import default_template

    tpl = default_template()
    c = lmk.load_correspondence(n_vertices=tpl.n_vertices, tracked_mask=tpl.tracked_mask)
    assert len(c.facemesh) >= 60 and len(np.unique(c.facemesh)) == len(c.facemesh)
    assert not np.isin(c.facemesh, lmk.IRIS).any()
    assert "seed=11" in c.info["source"]["capture"]


# ---------------------------------------------------------------- bad input (no images needed)


@pytest.fixture(scope="module")
def synthetic_views():
    """The ICT neutral's corresponded vertices projected into six cameras as 478 landmarks."""
    from capture_pipeline.exchange.template import default_template

    tpl = default_template()
    corr = lmk.load_correspondence()
    cams = _ring()
    lm = np.full((len(cams), lmk.N_LANDMARKS, 2), np.nan)
    X = tpl.vertices.astype(np.float64)[corr.vertex]
    for j, c in enumerate(cams):
        lm[j, corr.facemesh] = project(X, c.K, c.dist, c.R, c.t)[0]
    return tpl, {c.id: c for c in cams}, lm, corr


def test_perfect_landmarks_register_the_neutral(synthetic_views):
    """Exact landmarks of the neutral -> identity pose, weights near 0, vertices within 0.5 mm."""
    tpl, cams, lm, _ = synthetic_views
    r = reg.register_frame({}, cams, tpl, landmarks=lm)
    assert _rot_deg(r.R, np.eye(3)) < 0.1 and np.linalg.norm(r.t) < 0.5
    e = np.linalg.norm(r.vertices - tpl.vertices, axis=1)
    assert e[tpl.tracked_mask].mean() < 0.5
    assert len(r.cameras_with_face) == 6


def test_fewer_than_three_views_is_an_input_error(synthetic_views):
    tpl, cams, lm, _ = synthetic_views
    lm = lm.copy()
    lm[2:] = np.nan
    with pytest.raises(InputError, match=r"^frame 7: the face was found in 2 of 6 cameras \(c0, c1\); "
                                         r"registration needs at least 3$"):
        reg.register_frame({}, cams, tpl, landmarks=lm, frame=7)


def test_landmarks_missing_in_all_views_is_an_input_error(synthetic_views):
    tpl, cams, lm, corr = synthetic_views
    lm = lm.copy()
    lm[:, corr.facemesh[5:]] = np.nan
    lm[:, 0] = 100.0  # the face is "found" (other landmarks present), the corresponded ones are not
    with pytest.raises(InputError, match=rf"^frame 0: {len(corr.facemesh) - 5} of {len(corr.facemesh)} "
                                         r"corresponded FaceMesh landmarks are missing in all views"):
        reg.register_frame({}, cams, tpl, landmarks=lm)


def test_degenerate_triangulation_is_an_input_error(synthetic_views):
    """Three cameras at one centre (a rig whose extrinsics collapsed): no baseline."""
    tpl, _, _, corr = synthetic_views
    cams = {}
    lm = np.full((3, lmk.N_LANDMARKS, 2), np.nan)
    X = tpl.vertices.astype(np.float64)[corr.vertex]
    for k, tgt in enumerate([(0, 0, 0), (20, 0, 0), (-20, 10, 0)]):
        R, t = look_at(np.array([0.0, 0, 1000]), np.array(tgt, float))
        c = RigCamera(f"d{k}", np.array([[2000.0, 0, 512], [0, 2000, 375], [0, 0, 1]]), np.zeros(5), R, t,
                      (1024, 750), np.eye(3, 4))
        cams[c.id] = c
        lm[k, corr.facemesh] = project(X, c.K, c.dist, c.R, c.t)[0]
    with pytest.raises(InputError, match=r"^frame 0: degenerate triangulation: \d+ of \d+ landmarks' rays "
                                         r"from d0, d1, d2 meet at less than 3 deg"):
        reg.register_frame({}, cams, tpl, landmarks=lm)


# ---------------------------------------------------------------- on the simulator


@pytest.fixture(scope="module")
def capture() -> Path:
    pytest.importorskip("mediapipe")
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**SYNTH, audio=speech_wav())


@pytest.fixture(scope="module")
def registered(capture):
    from capture_pipeline.exchange.template import default_template

    tpl = default_template()
    cams = _gt_cameras(capture)
    r = reg.register_frame(_images(capture, cams, 0), cams, tpl)
    return tpl, r, np.load(capture / "gt" / "tracking.npz")


def _surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    o3d = pytest.importorskip("open3d")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), faces.astype(np.uint32))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_triangulated_landmarks_against_the_true_surface(registered):
    tpl, r, gt = registered
    V = gt["vertices"][0].astype(np.float64)
    ok = np.isfinite(r.points).all(1)
    assert ok.sum() >= 0.9 * len(ok)
    d_surf = _surface_distance(r.points[ok], V, tpl.faces)
    d_vert = np.linalg.norm(r.points[ok] - V[r.landmark_vertices[ok]], axis=1)
    print(f"\ntriangulated {ok.sum()}/{len(ok)}: surface median {np.median(d_surf):.2f} mm p90 "
          f"{np.percentile(d_surf, 90):.2f}; corresponded vertex median {np.median(d_vert):.2f} mm; "
          f"reprojection RMS median {np.nanmedian(r.rms_px):.2f} px; views {r.cameras_with_face}")
    assert np.median(d_surf) <= 1.5
    assert np.median(d_vert) <= 3.0
    assert np.nanmedian(r.rms_px) <= 3.0


def test_pose_and_fitted_vertices_against_ground_truth(registered):
    tpl, r, gt = registered
    V = gt["vertices"][0].astype(np.float64)
    m = gt["tracked_mask"]
    face = m & ~tpl.region_mask("scalp_neck") & ~tpl.region_mask("scalp")
    rot = _rot_deg(r.R, gt["head_R"][0])
    dt = float(np.linalg.norm(r.t - gt["head_t"][0]))
    e = np.linalg.norm(r.vertices - V, axis=1)
    e0 = np.linalg.norm(tpl.vertices - V, axis=1)
    print(f"\npose: {rot:.2f} deg, {dt:.2f} mm; tracked mean {e[m].mean():.2f} mm (template {e0[m].mean():.2f}), "
          f"face mean {e[face].mean():.2f} p95 {np.percentile(e[face], 95):.2f}; identity "
          f"{np.round(r.identity[:5], 2)}; expressions max {r.expressions.max():.2f}")
    assert rot <= 2.0 and dt <= 3.5
    assert e[m].mean() <= 3.6 and e[m].mean() <= 0.6 * e0[m].mean()
    assert r.vertices.shape == tpl.vertices.shape and r.vertices.dtype == np.float32


# ---------------------------------------------------------------- the correspondence asset


def derive_asset() -> dict:
    """Re-derive assets/facemesh_ict.json (landmarks.py's module doc) from :data:`DERIVE`."""
    from capture_pipeline.exchange.template import default_template
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    root = cached_synth(**DERIVE, audio=speech_wav())
    tpl = default_template()
    cams = _gt_cameras(root)
    gt = np.load(root / "gt" / "tracking.npz")
    pts, rms = [], []
    for f in range(DERIVE["frames"]):
        lm = lmk.detect_landmarks(_images(root, cams, f), cams)
        sel = np.isfinite(lm).all(2).any(1)
        t = lmk.triangulate(lm[sel], [c for c, s in zip(cams.values(), sel) if s])
        pts.append(t.points)
        rms.append(t.rms)
    r = lmk.derive_correspondence(np.stack(pts), np.stack(rms), gt["vertices"][:DERIVE["frames"]],
                                  tpl.vertices.astype(np.float64), tpl.tracked_mask)
    return {"facemesh": r["facemesh"], "vertex": r["vertex"], "template": tpl.name, "n_vertices": tpl.n_vertices,
            "made_by": "stages.track.landmarks.derive_correspondence via "
                       "python -m tests.stages.track.test_register --derive",
            "source": {"capture": "fixtures.cache.cached_synth(frames=2, scale=0.25, cameras=12, seed=11, "
                                  "texture_size=512, session=False, audio=speech_wav())",
                       "frames": list(range(DERIVE["frames"]))},
            "stats": r["stats"]}


@pytest.mark.slow
def test_correspondence_asset_reproduces():
    """The recipe, run on today's simulator, finds the same places on the template: for the
    FaceMesh landmarks both keep (at least 30), the template vertices agree within 5 mm at
    the 90th percentile.  Not the same vertex ids: the asset was derived on the simulator
    before its shape offset became normal (commit 7ebbb46); re-derived after it, 37 of 104
    landmarks are kept by both, their vertices 1.0 mm apart at the median, 3.9 at the 90th
    percentile, and the landmark registration of seed 3 got worse (3.0 -> 3.8 mm mean), so
    the asset was kept.  A broken recipe (a wrong index map, another template) is tens of
    mm off."""
    pytest.importorskip("mediapipe")
    from capture_pipeline.exchange.template import default_template

    new = derive_asset()
    old = lmk.load_correspondence()
    V = default_template().vertices.astype(np.float64)
    a = dict(zip(old.facemesh.tolist(), old.vertex.tolist()))
    b = dict(zip(new["facemesh"], new["vertex"]))
    common = sorted(set(a) & set(b))
    assert len(common) >= 30, len(common)
    d = np.array([np.linalg.norm(V[a[k]] - V[b[k]]) for k in common])
    assert np.percentile(d, 90) <= 5.0, np.percentile(d, 90)


if __name__ == "__main__" and "--derive" in sys.argv:
    lmk.ASSET.write_text(json.dumps(derive_asset()) + "\n")
    print(f"wrote {lmk.ASSET}")
