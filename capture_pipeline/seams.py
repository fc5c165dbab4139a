"""Texture QA maths: colour steps across UV seams and between neighbouring texels, PSNR.

A UV *seam* is a mesh edge (a pair of vertex ids) whose two adjacent triangles give it
different texture coordinates, so the same 3-D points appear twice in the texture.
:func:`seam_samples` returns, for points along every seam edge, the UV of the point on
each side, moved half a texel into its own triangle; :func:`seam_step` compares the
texture at the two UVs.  :func:`interior_step` is the reference: the mean absolute
difference between horizontally and vertically adjacent texels that both lie inside
islands.  Textures are ``(R, R, C)`` arrays, row 0 at the top (:mod:`capture_pipeline.uv`).
"""

from __future__ import annotations

import numpy as np

from .blend import sample
from .uv import uv_to_pixel


def seam_samples(faces: np.ndarray, face_uvs: np.ndarray, uvs: np.ndarray, resolution: int,
                 per_edge: int = 4, exclude_faces: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(uv_a, uv_b)`` each ``(M, 2)``: the same 3-D seam points seen from both sides."""
    faces = np.asarray(faces, np.int64)
    face_uvs = np.asarray(face_uvs, np.int64)
    uvs = np.asarray(uvs, np.float64)
    F = len(faces)
    keep = np.ones(F, bool) if exclude_faces is None else ~np.asarray(exclude_faces, bool)
    fid = np.repeat(np.arange(F), 3)
    k = np.tile(np.arange(3), F)
    a, b = faces[fid, k], faces[fid, (k + 1) % 3]
    ta, tb = face_uvs[fid, k], face_uvs[fid, (k + 1) % 3]
    opp = face_uvs[fid, (k + 2) % 3]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    flip = a > b
    tlo = np.where(flip, tb, ta)
    thi = np.where(flip, ta, tb)
    sel = keep[fid]
    key = lo[sel] * (faces.max() + 1) + hi[sel]
    idx = np.flatnonzero(sel)
    order = np.argsort(key, kind="stable")
    key, idx = key[order], idx[order]
    pair = np.flatnonzero(key[1:] == key[:-1])
    e1, e2 = idx[pair], idx[pair + 1]
    seam = (tlo[e1] != tlo[e2]) | (thi[e1] != thi[e2])
    e1, e2 = e1[seam], e2[seam]
    t = (np.arange(per_edge) + 0.5) / per_edge
    half = 0.5 / resolution

    def side(e):
        p0, p1, po = uvs[tlo[e]], uvs[thi[e]], uvs[opp[e]]
        pts = p0[:, None] + (p1 - p0)[:, None] * t[None, :, None]   # (E, n, 2)
        inward = po[:, None] - pts
        inward /= np.maximum(np.linalg.norm(inward, axis=2, keepdims=True), 1e-12)
        return (pts + half * inward).reshape(-1, 2)

    return side(e1), side(e2)


def seam_step(texture: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray,
              weight: np.ndarray | None = None) -> float:
    """Mean absolute colour difference (per channel) between the two sides of the seams.

    ``weight (R, R)`` optional mask/alpha: pairs where either side has weight 0 are skipped."""
    R = texture.shape[0]
    img = np.ascontiguousarray(texture, dtype=np.float32)
    pa, pb = uv_to_pixel(uv_a, R, R).astype(np.float32), uv_to_pixel(uv_b, R, R).astype(np.float32)
    ca, cb = sample(img, pa), sample(img, pb)
    d = np.abs(ca - cb).reshape(len(pa), -1).mean(axis=1)
    if weight is not None:
        w = np.ascontiguousarray(weight, dtype=np.float32)
        ok = (sample(w, pa) > 0.999) & (sample(w, pb) > 0.999)
        d = d[ok.reshape(-1)]
    return float(d.mean()) if d.size else float("nan")


def interior_step(texture: np.ndarray, inside: np.ndarray) -> float:
    """Mean absolute difference (per channel) of 4-neighbour texel pairs inside islands."""
    t = np.asarray(texture, dtype=np.float32)
    if t.ndim == 2:
        t = t[:, :, None]
    dh = np.abs(t[:, 1:] - t[:, :-1]).mean(axis=2)[inside[:, 1:] & inside[:, :-1]]
    dv = np.abs(t[1:] - t[:-1]).mean(axis=2)[inside[1:] & inside[:-1]]
    return float(np.concatenate([dh, dv]).mean())


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)
