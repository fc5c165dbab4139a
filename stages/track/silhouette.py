"""Frame-A shape from silhouettes (issue 12): the template's pose, identity and expression
weights fitted so that the mesh's occluding contour in every view lies on the subject's
silhouette, after the landmark registration (:mod:`stages.track.register`) gave the start.

**Silhouettes** (:func:`segment`): the capture's backdrop is uniform in chromaticity (a
grey studio wall, brighter or darker but one hue: what a LightStage gives and what the
simulator renders), so a pixel belongs to the subject where its chromaticity
``rgb / (r + g + b)`` is farther than ``chroma`` from the backdrop's, the median over the
image's top, left and right borders (the bust may touch the bottom); the largest connected
component, holes filled (eyes, mouth).  On the simulator's views the masks match the true
mesh's at IoU 0.995.

**Fit** (:func:`fit_silhouettes`; shape from silhouettes as a model fit, cf. the visual hull,
A. Laurentini, "The visual hull concept for silhouette-based image understanding", IEEE
TPAMI 16(2), 1994, and its model-based use in e.g. V. Blanz, T. Vetter, "A morphable model
for the synthesis of 3D faces", SIGGRAPH 1999): per iteration and camera, the mesh is
rasterised (:func:`capture_pipeline.geometry.raster.depth_buffer`) at ``scale`` of the
view, its *rim* vertices are those visible, within 1.5 px of the rendered silhouette's
boundary and seen at a grazing angle (|cos| < ``rim_cos``); each one's residual is the
signed distance (px, positive outside) of its projection to the subject's silhouette
boundary, Huber-weighted (2 px).  Gauss-Newton over ``p = (rotation increment (3),
translation (3), identity (K), expressions (E))`` of ``x(p) = R (n + sum c_k D_k + sum e_j
X_j) + t`` with the camera model's point Jacobians
(:func:`capture_pipeline.geometry.camera.project`), Tikhonov ``lambda_identity |c|^2 +
lambda_expression |e - e_A|^2`` (``e_A`` the landmark fit's), identity clipped to
``[-identity_bound, identity_bound]`` and expressions to [0, 1].

Measured on the seed-100 capture (12 views at 1024x750, fit at 512x375): mean vertex error
over the tracked region 8.4 mm after the landmark registration, 3.3 mm after 15
iterations (~0.2 s each); the remainder is mostly tangential (1.2 mm along the normals).
Adding the triangulated landmarks to this fit made it worse (3.5 mm at weight 10, 5.7 at
50): the FaceMesh -> ICT correspondence carries a semantic bias the silhouettes do not.

Images ``(H, W, 3)`` linear float RGB; cameras :class:`capture_pipeline.schemas.rig.RigCamera`;
mm.  No random choices are made here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from capture_pipeline.geometry.camera import project, project32, scale_intrinsics
from capture_pipeline.geometry.mesh import vertex_normals
from capture_pipeline.geometry.raster import depth_buffer
from capture_pipeline.geometry.rotation import rotmat
from capture_pipeline.imaging.sampling import sample
from capture_pipeline.schemas.template import Template


@dataclass(frozen=True)
class SilhouetteConfig:
    """``scale`` of the views the fit works at; ``iterations``; ``chroma`` the segmentation's
    chromaticity distance; ``rim_cos``; ``lambda_identity``, ``lambda_expression`` (px^2 per
    unit weight^2); ``identity_bound``; ``min_area``, ``max_area`` the share of a view a
    usable silhouette covers (else the view is left out); ``fit_expressions``: False holds
    the start's expression weights (the outline says little of the mouth's shape: fitting
    the 53 weights to it moved the lips 9 mm up on the seed-100 capture, lips 6.1 -> 10.2 mm
    mean, against 4.5 mm held)."""

    scale: float = 0.5
    iterations: int = 15
    chroma: float = 0.03
    rim_cos: float = 0.35
    lambda_identity: float = 5.0
    lambda_expression: float = 5.0
    identity_bound: float = 4.0
    min_area: float = 0.01
    max_area: float = 0.9
    fit_expressions: bool = False


def segment(image: np.ndarray, chroma: float = 0.03) -> np.ndarray:
    """``(H, W)`` bool subject mask of ``image (H, W, 3)`` linear RGB (module doc)."""
    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"segment: image must have shape (H, W, 3), got {img.shape}")
    h, w = img.shape[:2]
    c = img / np.maximum(img.sum(axis=2, keepdims=True), 1e-6)
    border = np.concatenate([c[:4].reshape(-1, 3), c[:, :4].reshape(-1, 3), c[:, -4:].reshape(-1, 3)])
    m = (np.linalg.norm(c - np.median(border, axis=0), axis=2) > chroma).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m)
    if n > 1:
        m = (lab == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))).astype(np.uint8)
    flood = m.copy()
    cv2.floodFill(flood, np.zeros((h + 2, w + 2), np.uint8), (0, 0), 1)
    return (m | (1 - flood)).astype(bool)


@dataclass(frozen=True)
class SilhouetteFit:
    """``R, t`` template-to-world, ``identity (K,)``, ``expressions (E,)``, ``vertices (V,
    3)``; per iteration the rim count and the median |residual| (px); ``masks`` the views'
    silhouettes at the fit's scale (None: left out) for the QA."""

    R: np.ndarray
    t: np.ndarray
    identity: np.ndarray
    expressions: np.ndarray
    vertices: np.ndarray
    history: tuple[tuple[int, float], ...]
    masks: tuple


def _sdf(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    m = mask.astype(np.uint8)
    d = (cv2.distanceTransform(1 - m, cv2.DIST_L2, 5) - cv2.distanceTransform(m, cv2.DIST_L2, 5)).astype(np.float32)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return d, gx, gy


def fit_silhouettes(template: Template, cameras: Sequence, images: Sequence[np.ndarray], R: np.ndarray,
                    t: np.ndarray, identity: np.ndarray, expressions: np.ndarray,
                    config: SilhouetteConfig = SilhouetteConfig()) -> SilhouetteFit:
    """Fit pose, identity and expressions to the views' silhouettes from the given start
    (module doc).  Views whose silhouette covers less than ``min_area`` or more than
    ``max_area`` of the image are left out; with fewer than three usable views the start is
    returned unchanged (``history`` empty)."""
    N = np.asarray(template.vertices, np.float64)
    ID = np.asarray(template.identity_deltas, np.float64)
    EX = (np.asarray(template.expression_deltas, np.float64) if template.expression_deltas is not None
          else np.zeros((0,) + N.shape))
    K, E = len(ID), len(EX)
    Ef = E if config.fit_expressions else 0      # expression weights in the fit
    P = 6 + K + Ef
    faces = np.asarray(template.faces)
    R, t = np.asarray(R, np.float64).copy(), np.asarray(t, np.float64).copy()
    c = np.asarray(identity, np.float64).copy()
    e = np.asarray(expressions, np.float64).copy() if E else np.zeros(0)
    e0 = e.copy()

    def model() -> np.ndarray:
        S = N + np.tensordot(c, ID, 1) + (np.tensordot(e, EX, 1) if E else 0.0)
        return S @ R.T + t

    views, masks = [], []
    for cam, img in zip(cameras, images):
        w, h = max(1, int(round(cam.size[0] * config.scale))), max(1, int(round(cam.size[1] * config.scale)))
        small = cv2.resize(np.asarray(img, np.float32), (w, h), interpolation=cv2.INTER_AREA)
        m = segment(small, config.chroma)
        if not config.min_area <= m.mean() <= config.max_area:
            masks.append(None)
            continue
        masks.append(m)
        views.append((cam, scale_intrinsics(cam.K, w / cam.size[0]), (w, h)) + _sdf(m))
    history: list[tuple[int, float]] = []
    if len(views) < 3:
        return SilhouetteFit(R, t, c, e, model(), (), tuple(masks))
    prior = np.r_[np.zeros(6), np.full(K, config.lambda_identity), np.full(Ef, config.lambda_expression)]
    for _ in range(config.iterations):
        V = model()
        nrm = vertex_normals(V, faces)
        H = np.zeros((P, P))
        g = np.zeros(P)
        n_rim, absr = 0, []
        for cam, Ks, (w, h), sdf, gx, gy in views:
            xy, z = project32(V, Ks, cam.dist, cam.R, cam.t, (w, h))
            db = depth_buffer(xy, z, faces, w, h)
            inside = cv2.distanceTransform(np.isfinite(db).astype(np.uint8), cv2.DIST_L2, 3)
            ok = np.isfinite(xy).all(1) & (xy[:, 0] >= 1) & (xy[:, 1] >= 1) & (xy[:, 0] < w - 2) & (xy[:, 1] < h - 2)
            idx = np.flatnonzero(ok)
            xi = np.round(xy[idx]).astype(np.int64)
            near = inside[xi[:, 1], xi[:, 0]] <= 1.5
            vis = z[idx] <= db[xi[:, 1], xi[:, 0]] * 1.01 + 0.5
            view = (-cam.R.T @ cam.t)[None] - V[idx]
            cos = np.einsum("ij,ij->i", nrm[idx], view) / np.linalg.norm(view, axis=1)
            rim = idx[near & vis & (np.abs(cos) < config.rim_cos)]
            if len(rim) < 10:
                continue
            q = xy[rim].astype(np.float32)
            r = sample(sdf[..., None], q)[:, 0].astype(np.float64)
            gr = np.stack([sample(gx[..., None], q)[:, 0], sample(gy[..., None], q)[:, 0]], axis=1).astype(np.float64)
            _, _, jac = project(V[rim], Ks, cam.dist, cam.R, cam.t, jacobians=True)
            a = np.einsum("ni,nij->nj", gr, jac.point)                 # d residual / d x  (n, 3)
            B = np.empty((len(rim), P))
            B[:, 0:3] = np.cross(V[rim] - t, a)                         # a . (w x (x - t))
            B[:, 3:6] = a
            aR = a @ R
            B[:, 6:6 + K] = np.einsum("nj,knj->nk", aR, ID[:, rim])
            if Ef:
                B[:, 6 + K:] = np.einsum("nj,knj->nk", aR, EX[:, rim])
            hub = np.where(np.abs(r) < 2.0, 1.0, 2.0 / np.maximum(np.abs(r), 1e-9))
            H += (B * hub[:, None]).T @ B
            g += B.T @ (hub * r)
            n_rim += len(rim)
            absr.append(np.abs(r))
        if not n_rim:
            break
        H += np.diag(prior)
        g += prior * np.r_[np.zeros(6), c, (e - e0)[:Ef]]
        H += 1e-3 * np.diag(np.diag(H)) + 1e-9 * np.eye(P)
        step = -np.linalg.solve(H, g)
        R = rotmat(step[:3]) @ R
        t = t + step[3:6]
        c = np.clip(c + step[6:6 + K], -config.identity_bound, config.identity_bound)
        if Ef:
            e = np.clip(e + step[6 + K:], 0.0, 1.0)
        history.append((n_rim, float(np.median(np.concatenate(absr)))))
    return SilhouetteFit(R, t, c, e, model(), tuple(history), tuple(masks))
