"""Multi-view face landmarks for the track stage's frame-1 registration (issue 12):
Mediapipe FaceMesh per view, triangulated across the rig, and the FaceMesh-index ->
template-vertex correspondence that ties the triangulated points to the template.

**Detection**: :class:`stages.track.blink.FaceMeshLandmarks` (refined, 478 landmarks) through
:func:`stages.track.blink.view_landmarks`, the same detector the blink measure runs, so there
is one landmark code path in the stage.

**Triangulation** (:func:`triangulate`), per landmark over the C views that found a face:

1. *Hypotheses* (RANSAC-style, exhaustive over view pairs; M. A. Fischler and R. C. Bolles,
   "Random Sample Consensus", CACM 1981, scored as MSAC, P. H. S. Torr and A. Zisserman,
   "MLESAC", CVIU 2000): every pair of views gives the midpoint of its two undistorted rays
   (:func:`capture_pipeline.geometry.camera.pixel_rays`); pairs whose rays meet at less than
   ``min_angle_deg`` or behind a camera are skipped.  Each hypothesis is projected into all
   views (:func:`capture_pipeline.geometry.camera.project`) and scored by
   ``sum_c min(e_c^2, tau^2)``; the best one's views within ``tau`` px are the inliers.
2. *Linear DLT* on the inliers (R. Hartley and A. Zisserman, "Multiple View Geometry", 2nd
   ed., sec. 12.2), in undistorted normalised coordinates ``x_n`` of ``P = [R | t]``:
   rows ``x P_3 - P_1``, ``y P_3 - P_2``, solved inhomogeneously (``X_w = 1``).
3. *Nonlinear refinement*: Gauss-Newton on the reprojection error with the camera model's
   analytic point Jacobians (``project(..., jacobians=True).point``) and Huber weights
   (``huber_px``); then the inliers are re-evaluated against the refined point (a view the
   hypothesis missed can come back) and refined again.
4. *Checks*: fewer than two inliers, or inlier rays meeting at less than ``min_angle_deg``
   (a degenerate, depth-less triangulation) -> NaN point and a reason code.

Per landmark it returns the point (world mm), the RMS reprojection error over its inliers
(px), the number of inlier views and the inlier mask.

**Correspondence** (:func:`load_correspondence`, asset ``assets/facemesh_ict.json``): which
FaceMesh landmarks sit on which template vertex.  It is derived once, from data, by
:func:`derive_correspondence`: FaceMesh run on every view of a synthetic capture of a subject
the tests never evaluate on (seed 11, 2 frames, 12 cameras at 1024x750), each landmark
triangulated as above, and the nearest *tracked* vertex of that frame's ground-truth mesh
(the template's topology) taken; a landmark is kept when it triangulates in every frame
with a low reprojection RMS, lies near the surface, and maps to the same place on the
template's neutral in every frame (so contour landmarks that slide with the view, the iris
points on the untracked eyeballs and the inner-lip points that fall into the mouth drop
out).  The asset records the recipe, the thresholds and the per-landmark statistics; the
driver is ``tests/stages/track/test_register.py`` (``python -m
tests.stages.track.test_register --derive``), which needs the simulator, so it lives with
the tests, and a slow test re-derives it and compares.

Conventions: world millimetres, pixels in OpenCV's convention (centres at integers),
cameras with ``K``, ``dist``, ``R``, ``t`` (``x_cam = R x + t``), see docs/ARCHITECTURE.md.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.camera import camera_center, pixel_rays, project
from stages.track.blink import N_LANDMARKS, Detector, FaceMeshLandmarks, view_landmarks

ASSET = Path(__file__).resolve().parent / "assets" / "facemesh_ict.json"
#: The 10 refined iris landmarks (on the eyeballs, never a tracked vertex).
IRIS = tuple(range(468, 478))

#: :func:`triangulate` defaults: inlier threshold (px, at 1024x750 FaceMesh's scatter on
#: the simulator is ~1-2 px per landmark; a view whose landmark slipped is off by 5-50 px) ...
TAU_PX = 6.0
#: ... Huber scale of the refinement (px) ...
HUBER_PX = 2.0
#: ... smallest angle between two inlier rays for a point with depth (deg) ...
MIN_ANGLE_DEG = 3.0
#: ... Gauss-Newton iterations per refinement pass.
GN_ITERATIONS = 8

#: Reason codes of :class:`Triangulation` ``status``.
OK, FEW_VIEWS, DEGENERATE = 0, 1, 2


# ---------------------------------------------------------------- detection


def detect_landmarks(images: Mapping, cameras: Mapping, detector: Detector | None = None) -> np.ndarray:
    """FaceMesh landmarks of one frame in every view: ``images {camera id: (H, W, 3)}``
    (uint8 sRGB or float linear), ``cameras {camera id: RigCamera}`` -> ``(C, 478, 2)``
    float64 pixels in ``cameras``' order, NaN for a view without an image or a face.
    ``detector`` as :func:`stages.track.blink.view_landmarks` (default FaceMesh)."""
    ids = list(cameras)
    use = np.array([[cid in images] * 2 for cid in ids], dtype=bool)[None]      # (1, C, 2)
    seq = {cid: [images[cid]] for cid in ids if cid in images}
    own = detector is None
    det = FaceMeshLandmarks() if own else detector
    try:
        lm, _ = view_landmarks(seq, {cid: cameras[cid] for cid in ids}, use, det, mirror=False)
    finally:
        if own:
            det.close()
    return lm[0].astype(np.float64)


# ---------------------------------------------------------------- triangulation


@dataclass(frozen=True)
class Triangulation:
    """:func:`triangulate`'s result for N landmarks over C views: ``points (N, 3)`` world mm
    (NaN where not triangulated), ``rms (N,)`` px over the inliers, ``n_views (N,)`` inlier
    count, ``inliers (C, N)`` bool, ``max_angle_deg (N,)`` the widest angle between two
    inlier rays, ``status (N,)`` :data:`OK`, :data:`FEW_VIEWS` or :data:`DEGENERATE`."""

    points: np.ndarray
    rms: np.ndarray
    n_views: np.ndarray
    inliers: np.ndarray
    max_angle_deg: np.ndarray
    status: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return self.status == OK


def _errors(X: np.ndarray, pixels: np.ndarray, cameras: Sequence) -> np.ndarray:
    """Reprojection errors ``(C, ...)`` px of points ``X (..., N, 3)`` against ``pixels (C,
    N, 2)``; inf where the observation is missing or the point is behind the camera."""
    shp = X.shape[:-1]
    flat = X.reshape(-1, 3)
    out = np.empty((len(cameras),) + shp)
    for c, cam in enumerate(cameras):
        uv, z = project(flat, cam.K, cam.dist, cam.R, cam.t)
        uv = uv.reshape(shp + (2,))
        e = np.linalg.norm(uv - pixels[c], axis=-1)
        out[c] = np.where(np.isfinite(e) & (z.reshape(shp) > 0), e, np.inf)
    return out


def _normalised(pixels: np.ndarray, cameras: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted world rays of ``pixels (C, N, 2)``: ``(origins (C, 3), dirs (C, N, 3))``,
    NaN directions where the pixel is missing."""
    C, N = pixels.shape[:2]
    orig = np.stack([camera_center(cam.R, cam.t) for cam in cameras])
    dirs = np.full((C, N, 3), np.nan)
    for c, cam in enumerate(cameras):
        ok = np.isfinite(pixels[c]).all(axis=1)
        if ok.any():
            dirs[c, ok] = pixel_rays(pixels[c, ok], cam.K, cam.dist, cam.R, cam.t)[1]
    return orig, dirs


def _dlt(pixels_dirs: np.ndarray, cameras: Sequence, w: np.ndarray) -> np.ndarray:
    """Weighted inhomogeneous DLT: world rays ``(C, N, 3)`` (turned into each camera's
    undistorted normalised coordinates), weights ``w (C, N)`` (0 = unused) -> ``(N, 3)``."""
    N = pixels_dirs.shape[1]
    A = np.zeros((N, 3, 3))
    b = np.zeros((N, 3))
    for c, cam in enumerate(cameras):
        dc = np.nan_to_num(pixels_dirs[c]) @ cam.R.T                           # camera-frame dirs
        with np.errstate(divide="ignore", invalid="ignore"):
            xn = dc[:, :2] / dc[:, 2:3]
        P = np.c_[cam.R, cam.t]                                                # (3, 4)
        wc = np.where(np.isfinite(xn).all(1), w[c], 0.0)
        xn = np.nan_to_num(xn)
        for k in range(2):
            rows = xn[:, k:k + 1] * P[2] - P[k]                                # (N, 4)
            A += wc[:, None, None] * rows[:, :3, None] * rows[:, None, :3]
            b -= wc[:, None] * rows[:, :3] * rows[:, 3:4]
    ok = np.linalg.det(A) > 1e-12
    X = np.full((N, 3), np.nan)
    X[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return X


def _refine(X: np.ndarray, pixels: np.ndarray, cameras: Sequence, inl: np.ndarray, huber_px: float,
            iterations: int) -> np.ndarray:
    """Gauss-Newton with Huber weights on the reprojection error of the inlier views."""
    X = X.copy()
    for _ in range(iterations):
        H = np.zeros((len(X), 3, 3))
        g = np.zeros((len(X), 3))
        for c, cam in enumerate(cameras):
            m = inl[c] & np.isfinite(X).all(1)
            if not m.any():
                continue
            uv, _, J = project(X[m], cam.K, cam.dist, cam.R, cam.t, jacobians=True)
            r = uv - pixels[c, m]
            e = np.linalg.norm(r, axis=1)
            w = np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-12))
            ok = np.isfinite(r).all(1) & np.isfinite(J.point).all((1, 2))
            w = np.where(ok, w, 0.0)
            Jp, r = np.nan_to_num(J.point), np.nan_to_num(r)
            H[m] += w[:, None, None] * np.einsum("nki,nkj->nij", Jp, Jp)
            g[m] += w[:, None] * np.einsum("nki,nk->ni", Jp, r)
        ok = np.linalg.det(H) > 1e-18
        step = np.zeros_like(X)
        step[ok] = np.linalg.solve(H[ok] + 1e-9 * np.eye(3), g[ok][..., None])[..., 0]
        X -= step
        if np.nanmax(np.abs(step), initial=0.0) < 1e-6:
            break
    return X


def triangulate(pixels: np.ndarray, cameras: Sequence, *, tau_px: float = TAU_PX, huber_px: float = HUBER_PX,
                min_angle_deg: float = MIN_ANGLE_DEG, iterations: int = GN_ITERATIONS) -> Triangulation:
    """Robust multi-view triangulation of ``pixels (C, N, 2)`` (NaN = not observed) seen by
    ``cameras`` (C, in the same order): see the module doc for the four steps."""
    px = np.asarray(pixels, dtype=np.float64)
    C = len(cameras)
    if px.ndim != 3 or px.shape[0] != C or px.shape[2] != 2:
        raise ValueError(f"triangulate: pixels must have shape ({C}, N, 2), got {px.shape}")
    N = px.shape[1]
    orig, dirs = _normalised(px, cameras)
    seen = np.isfinite(dirs).all(axis=2)                                         # (C, N)
    # 1. two-view hypotheses: midpoints of ray pairs
    pairs = [(i, j) for i in range(C) for j in range(i + 1, C) if (seen[i] & seen[j]).any()]
    cos_min = np.cos(np.radians(min_angle_deg))
    best = np.full((N, 3), np.nan)
    if pairs:
        ia, ib = np.array(pairs).T
        d1, d2 = dirs[ia], dirs[ib]                                                 # (P, N, 3)
        w0 = (orig[ia] - orig[ib])[:, None, :]
        b = np.einsum("pni,pni->pn", d1, d2)
        d = np.einsum("pni,pni->pn", d1, w0)
        e = np.einsum("pni,pni->pn", d2, w0)
        den = 1.0 - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (b * e - d) / den
            u = (e - b * d) / den
            H = 0.5 * (orig[ia][:, None] + s[..., None] * d1 + orig[ib][:, None] + u[..., None] * d2)
        valid = np.isfinite(H).all(2) & (np.abs(b) < cos_min) & (s > 0) & (u > 0)
        H[~valid] = np.nan
        err = _errors(H, px, cameras)                                              # (C, P, N)
        score = np.where(valid, np.minimum(err, tau_px) ** 2, np.inf).sum(axis=0)  # truncated: MSAC
        k = np.argmin(score, axis=0)
        has = np.isfinite(score[k, np.arange(N)])
        best[has] = H[k[has], np.arange(N)[has]]
    # 2.-3. DLT on the inliers, Gauss-Newton, inliers again, Gauss-Newton
    X = best
    for _ in range(2):
        inl = _errors(X, px, cameras) < tau_px                                     # (C, N)
        Xd = _dlt(dirs, cameras, inl.astype(np.float64))
        X = np.where(np.isfinite(Xd), Xd, X)
        X = _refine(X, px, cameras, inl, huber_px, iterations)
    err = _errors(X, px, cameras)
    inl = err < tau_px
    n = inl.sum(axis=0)
    with np.errstate(invalid="ignore"):
        rms = np.sqrt(np.where(inl, err, 0.0).__pow__(2).sum(0) / np.maximum(n, 1))
    # 4. widest angle between two inlier rays (and between any two observed rays)
    def widest(mask: np.ndarray) -> np.ndarray:
        D = np.where(mask[..., None], np.nan_to_num(dirs), 0.0)
        cosang = np.einsum("cni,dni->ncd", D, D)
        pair_ok = mask.T[:, :, None] & mask.T[:, None, :]
        return np.degrees(np.arccos(np.clip(np.where(pair_ok, cosang, 1.0).min(axis=(1, 2)), -1.0, 1.0)))

    max_angle = widest(inl)
    status = np.full(N, OK, np.int8)
    status[n < 2] = FEW_VIEWS
    status[(n < 2) & (seen.sum(0) >= 2) & (widest(seen) < min_angle_deg)] = DEGENERATE
    status[(n >= 2) & (max_angle < min_angle_deg)] = DEGENERATE
    status[~np.isfinite(X).all(1) & (status == OK)] = DEGENERATE
    X = np.where((status == OK)[:, None], X, np.nan)
    rms = np.where(status == OK, rms, np.nan)
    return Triangulation(X, rms, n, inl, max_angle, status)


# ---------------------------------------------------------------- correspondence


@dataclass(frozen=True)
class Correspondence:
    """FaceMesh landmark ``facemesh (M,)`` sits on template vertex ``vertex (M,)``;
    ``info`` the asset's recipe and statistics (JSON)."""

    facemesh: np.ndarray
    vertex: np.ndarray
    info: dict


def load_correspondence(path: Path | str = ASSET, n_vertices: int | None = None,
                        tracked_mask: np.ndarray | None = None) -> Correspondence:
    """The correspondence asset (module doc), checked against a template's vertex count and
    tracked mask when given (InputError naming the file otherwise)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
        fm = np.asarray(doc["facemesh"], dtype=np.int64)
        vx = np.asarray(doc["vertex"], dtype=np.int64)
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"landmark correspondence {p}: unreadable ({e}); expected JSON with "
                         "'facemesh' and 'vertex' index lists") from None
    if fm.shape != vx.shape or fm.ndim != 1 or not len(fm):
        raise InputError(f"landmark correspondence {p}: 'facemesh' {fm.shape} and 'vertex' {vx.shape} "
                         "must be equal non-empty lists")
    if fm.min() < 0 or fm.max() >= N_LANDMARKS:
        raise InputError(f"landmark correspondence {p}: FaceMesh ids span {fm.min()}..{fm.max()}, "
                         f"expected 0..{N_LANDMARKS - 1}")
    if n_vertices is not None and (vx.min() < 0 or vx.max() >= n_vertices):
        raise InputError(f"landmark correspondence {p}: vertex ids span {vx.min()}..{vx.max()}, "
                         f"the template has {n_vertices} vertices (was it made for another template?)")
    if tracked_mask is not None and not np.asarray(tracked_mask)[vx].all():
        raise InputError(f"landmark correspondence {p}: {int((~np.asarray(tracked_mask)[vx]).sum())} vertex "
                         "ids are not tracked vertices of the template")
    info = {k: v for k, v in doc.items() if k not in ("facemesh", "vertex")}
    return Correspondence(fm, vx, info)


def derive_correspondence(points: np.ndarray, rms: np.ndarray, vertices: np.ndarray, rest: np.ndarray,
                          tracked_mask: np.ndarray, *, max_rms_px: float = 3.0, max_surface_mm: float = 2.0,
                          max_spread_mm: float = 2.0, exclude: Sequence[int] = IRIS) -> dict:
    """FaceMesh -> template vertex from landmarks triangulated on F frames of a subject whose
    mesh is known (module doc, "Correspondence").

    ``points (F, 478, 3)`` world mm and ``rms (F, 478)`` px (:func:`triangulate`, NaN where
    not triangulated); ``vertices (F, V, 3)`` the frames' true meshes in the template's
    topology; ``rest (V, 3)`` the template's neutral; ``tracked_mask (V,)``.  Per frame each
    point's nearest tracked vertex; a landmark is kept when every frame triangulated it with
    ``rms <= max_rms_px``, within ``max_surface_mm`` of its vertex, and the frames' vertices
    lie within ``max_spread_mm`` of their mean on ``rest`` (then the tracked vertex nearest
    that mean is taken).  Returns ``{"facemesh", "vertex", "stats"}`` (JSON-able lists)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, np.float64)
    F = P.shape[0]
    tracked = np.flatnonzero(tracked_mask)
    vid = np.zeros((F, N_LANDMARKS), np.int64)
    dist = np.full((F, N_LANDMARKS), np.inf)
    for f in range(F):
        tree = cKDTree(np.asarray(vertices[f], np.float64)[tracked])
        ok = np.isfinite(P[f]).all(1)
        dd, ii = tree.query(P[f, ok])
        vid[f, ok], dist[f, ok] = tracked[ii], dd
    mean = rest[vid].mean(axis=0)                                                # (478, 3)
    spread = np.linalg.norm(rest[vid] - mean, axis=2).max(axis=0)
    r = np.nan_to_num(np.asarray(rms, np.float64), nan=np.inf)
    keep = (r <= max_rms_px).all(0) & (dist <= max_surface_mm).all(0) & (spread <= max_spread_mm)
    keep[list(exclude)] = False
    rest_tree = cKDTree(np.asarray(rest, np.float64)[tracked])
    _, jj = rest_tree.query(mean[keep])
    fm = np.flatnonzero(keep)
    return {"facemesh": fm.tolist(), "vertex": tracked[jj].tolist(),
            "stats": {"rms_px_max": np.round(r[:, keep].max(0), 3).tolist(),
                      "surface_mm_max": np.round(dist[:, keep].max(0), 3).tolist(),
                      "spread_mm": np.round(spread[keep], 3).tolist(),
                      "thresholds": {"max_rms_px": max_rms_px, "max_surface_mm": max_surface_mm,
                                     "max_spread_mm": max_spread_mm, "excluded": list(exclude)}}}
