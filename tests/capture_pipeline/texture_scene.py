"""A small self-rendered scene for the texture maths: ICT head, a few cameras, a known texture.

Independent of the texture code paths it checks: images are rendered by ray casting
(open3d RaycastingScene, one ray per pixel through the distorted camera model via
``capture_pipeline.geometry.camera.pixel_rays``) and the texture is looked up by interpolated UV,
so visibility, projection and blending are all compared against an independent truth.

The ground-truth texture is a solid texture of the generic rest-pose position (so it is
continuous across UV seams) evaluated at every texel centre of the packed layout.
Cameras map scene linear RGB to camera RGB by ``A @ rgb + b`` (a per-camera colour mix and
black level); the rig's ``colour_matrix`` is its inverse ``[A^-1 | -A^-1 b]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture_pipeline.geometry.camera import pixel_rays, scale_intrinsics
from capture_pipeline.geometry.texel_map import build_texel_map, interpolate
from capture_pipeline.geometry.uv import uv_to_pixel
from capture_pipeline.imaging.sampling import sample
from capture_pipeline.schemas.rig import RigCamera


@dataclass
class Scene:
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    face_uvs: np.ndarray
    cams: list
    gt: np.ndarray          # (S, S, 3) float32 scene linear RGB, gutters filled
    gt_valid: np.ndarray    # (S, S) bool: texels on non-eyeball UV triangles
    A: dict                 # cam id -> (3, 3) scene -> camera RGB
    b: dict                 # cam id -> (3,)


def solid_texture(P: np.ndarray, detail: float) -> np.ndarray:
    """Smooth colour field of rest positions ``P (N, 3)`` mm in [0.05, 0.8]; ``detail``
    scales a fine component (wavelength ~2.5 mm)."""
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    base = np.stack([0.45 + 0.12 * np.sin(x / 23.0) * np.cos(y / 31.0),
                     0.30 + 0.10 * np.sin(y / 17.0 + z / 29.0),
                     0.22 + 0.08 * np.cos(x / 13.0 - z / 19.0)], axis=1)
    fine = detail * (np.sin(x / 0.4) * np.sin(y / 0.41) + np.sin(z / 0.39 + y / 0.6))
    return np.clip(base + 0.06 * fine[:, None] * np.array([1.0, 0.8, 0.7]), 0.05, 0.8
                   ).astype(np.float32)


def make_scene(n_cams: int = 8, image_scale: float = 0.2, tex_size: int = 1024, seed: int = 0,
               detail: float = 0.0) -> Scene:
    from fixtures.head import load_ict
    from fixtures.rig import make_rig

    rng = np.random.default_rng(seed)
    d = load_ict()
    verts = np.asarray(d["vertices"], np.float32)
    faces = np.asarray(d["faces"], np.int32)
    uvs = np.asarray(d["uvs"], np.float32)
    face_uvs = np.asarray(d["face_uvs"], np.int32)
    tm = build_texel_map(uvs, face_uvs, tex_size, gutter=6)
    P = interpolate(tm, verts, faces)
    gt = tm.scatter(solid_texture(P, detail), dtype=np.float32)
    eyes = np.isin(np.asarray(d["part"])[faces[:, 0]], [5, 6])
    valid = tm.scatter(tm.inside & ~eyes[tm.tri], fill=False)
    cams, A, b = [], {}, {}
    for sc in make_rig(n_cams, rng):
        W, H = sc.size
        w, h = int(round(W * image_scale)), int(round(H * image_scale))
        K = scale_intrinsics(sc.K, w / W)
        Ai = np.diag(sc.gains) @ np.asarray(sc.colour_matrix)
        bi = np.full(3, sc.black_level)
        Minv = np.linalg.inv(Ai)
        cams.append(RigCamera(sc.id, K, np.asarray(sc.dist), np.asarray(sc.R), np.asarray(sc.t),
                              (w, h), np.hstack([Minv, (-Minv @ bi)[:, None]])))
        A[sc.id], b[sc.id] = Ai, bi
    return Scene(verts, faces, uvs, face_uvs, cams, gt, valid, A, b)


def render(scene: Scene, cam: RigCamera, noise_sigma: float = 0.0,
           rng: np.random.Generator | None = None) -> np.ndarray:
    """``(H, W, 3)`` float32 linear camera RGB of the scene seen by ``cam``."""
    import open3d as o3d

    W, H = cam.size
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(scene.vertices), o3d.core.Tensor(scene.faces.astype(np.uint32)))
    xx, yy = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    o, dirs = pixel_rays(np.stack([xx.ravel(), yy.ravel()], 1), cam.K, cam.dist, cam.R, cam.t)
    rays = np.concatenate([np.broadcast_to(o, dirs.shape), dirs], 1).astype(np.float32)
    hit = rs.cast_rays(o3d.core.Tensor(rays))
    ok = np.isfinite(hit["t_hit"].numpy())
    tri = hit["primitive_ids"].numpy().astype(np.int64)[ok]
    bu = hit["primitive_uvs"].numpy()[ok]
    fu = scene.face_uvs[tri]
    uv = (scene.uvs[fu[:, 0]] * (1 - bu[:, :1] - bu[:, 1:]) + scene.uvs[fu[:, 1]] * bu[:, :1]
          + scene.uvs[fu[:, 2]] * bu[:, 1:])
    S = scene.gt.shape[0]
    p = uv_to_pixel(uv, S, S).astype(np.float32)
    col = sample(scene.gt, p)
    img = np.full((H * W, 3), 0.02, np.float32)
    img[ok] = col
    img = img @ scene.A[cam.id].T.astype(np.float32) + scene.b[cam.id].astype(np.float32)
    if noise_sigma > 0:
        img += (rng or np.random.default_rng(0)).normal(0, noise_sigma, img.shape).astype(np.float32)
    return img.reshape(H, W, 3).astype(np.float32)
