"""Texture QA maths: colour steps across UV seams and between neighbouring texels.

A UV *seam* is a mesh edge (a pair of vertex ids) whose two adjacent triangles give it
different texture coordinates, so the same 3-D points appear twice in the texture.
:func:`seam_samples` returns, for points along every seam edge, the UV of the point on
each side, moved a fraction of a texel into its own triangle; :func:`seam_ratio` compares
the texture at the two UVs with the step between texels next to each other inside the
islands at the same places.  :func:`interior_step` is the global reference: the mean
absolute difference between horizontally and vertically adjacent texels that both lie
inside islands.  Textures are ``(R, R, C)`` arrays, row 0 at the top (:mod:`capture_pipeline.geometry.uv`),
sampled bilinearly (:mod:`capture_pipeline.imaging.sampling`); steps are in the texture's
units (linear RGB).  PSNR and SSIM are in :mod:`capture_pipeline.imaging.metrics`.
"""

from __future__ import annotations

import blake3
import numpy as np

from capture_pipeline.geometry.uv import uv_to_pixel
from capture_pipeline.imaging.sampling import sample_plane

_EDGES: dict = {}


def _seam_edges(faces: np.ndarray, face_uvs: np.ndarray, keep: np.ndarray) -> tuple:
    """The seam edges of a topology (memoised per topology: the QA asks twice per frame):
    per half-edge its face, UV corners (ordered by vertex id) and opposite UV corner, and
    the two half-edges ``e1, e2`` of every 3-D edge whose sides have different UVs."""
    key = blake3.blake3(faces.tobytes() + face_uvs.tobytes() + keep.tobytes()).hexdigest()
    if key in _EDGES:
        return _EDGES[key]
    F = len(faces)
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
    key2 = lo[sel] * (faces.max() + 1) + hi[sel]
    idx = np.flatnonzero(sel)
    order = np.argsort(key2, kind="stable")
    key2, idx = key2[order], idx[order]
    pair = np.flatnonzero(key2[1:] == key2[:-1])
    e1, e2 = idx[pair], idx[pair + 1]
    seam = (tlo[e1] != tlo[e2]) | (thi[e1] != thi[e2])
    _EDGES.clear()
    _EDGES[key] = (fid, tlo, thi, opp, e1[seam], e2[seam])
    return _EDGES[key]


def seam_samples(faces: np.ndarray, face_uvs: np.ndarray, uvs: np.ndarray, resolution: int,
                 per_edge: int = 4, exclude_faces: np.ndarray | None = None,
                 owner: np.ndarray | None = None, vertices: np.ndarray | None = None,
                 max_gap_factor: float = 2.0, inset: float = 0.5, return_faces: bool = False
                 ) -> tuple[np.ndarray, ...]:
    """``(uv_a, uv_b)`` each ``(M, 2)``: the same 3-D seam points seen from both sides,
    moved ``inset`` texels into their own triangles.

    ``owner (R, R)`` optional triangle id per texel (-1 outside islands, e.g. a
    :class:`~capture_pipeline.geometry.texel_map.TexelMap`'s ``tri`` scattered), or the
    :class:`~capture_pipeline.geometry.texel_map.TexelMap` itself (looked up at the samples
    only, no ``(R, R)`` image): where UV islands
    overlap (the ICT eyeballs' UVs lie under the face tile), the texture there shows
    the winning triangle, so pairs whose sample texel is owned by a triangle that shares
    no UV corner with the seam's own triangle are dropped.

    ``vertices (V, 3)`` optional: on badly stretched UV triangles (slivers at island
    borders) one texel spans many millimetres of surface, so the texels next to the
    seam show points far from it and their colours differ for real; seam edges whose
    triangle on either side has more than ``max_gap_factor`` x the median surface
    length per UV length are dropped.
    """
    faces = np.asarray(faces, np.int64)
    face_uvs = np.asarray(face_uvs, np.int64)
    uvs = np.asarray(uvs, np.float64)
    if faces.ndim != 2 or faces.shape[1] != 3 or face_uvs.shape != faces.shape:
        raise ValueError(f"seam_samples: faces and face_uvs must both be (F, 3), got "
                         f"{faces.shape} and {face_uvs.shape}")
    if uvs.ndim != 2 or uvs.shape[1] != 2:
        raise ValueError(f"seam_samples: uvs must be (T, 2), got {uvs.shape}")
    F = len(faces)
    keep = np.ones(F, bool) if exclude_faces is None else ~np.asarray(exclude_faces, bool)
    fid, tlo, thi, opp, e1, e2 = _seam_edges(faces, face_uvs, keep)
    t = (np.arange(per_edge) + 0.5) / per_edge
    half = float(inset) / resolution

    def side(e):
        p0, p1, po = uvs[tlo[e]], uvs[thi[e]], uvs[opp[e]]
        pts = p0[:, None] + (p1 - p0)[:, None] * t[None, :, None]   # (E, n, 2)
        inward = po[:, None] - pts
        inward /= np.maximum(np.linalg.norm(inward, axis=2, keepdims=True), 1e-12)
        return (pts + half * inward).reshape(-1, 2)

    ua, ub = side(e1), side(e2)
    if vertices is not None and len(ua):
        X = np.asarray(vertices, np.float64)[faces]
        T = uvs[face_uvs]
        a3 = np.linalg.norm(np.cross(X[:, 1] - X[:, 0], X[:, 2] - X[:, 0]), axis=1)
        a2 = np.abs((T[:, 1, 0] - T[:, 0, 0]) * (T[:, 2, 1] - T[:, 0, 1])
                    - (T[:, 2, 0] - T[:, 0, 0]) * (T[:, 1, 1] - T[:, 0, 1]))
        stretch = np.sqrt(a3 / np.maximum(a2, 1e-30))          # mm per UV unit
        lim = max_gap_factor * np.median(stretch[keep & (a2 > 0)])
        ok = np.repeat((stretch[fid[e1]] <= lim) & (stretch[fid[e2]] <= lim), per_edge)
        ua, ub = ua[ok], ub[ok]
        e1, e2 = np.repeat(e1, per_edge)[ok], np.repeat(e2, per_edge)[ok]
        rep = 1
    else:
        rep = per_edge
    fa, fb = np.repeat(fid[e1], rep), np.repeat(fid[e2], rep)
    if owner is not None:
        owner = _owner_lookup(owner, resolution, "seam_samples")
        ok = _owned(ua, fa, owner, face_uvs) & _owned(ub, fb, owner, face_uvs)
        ua, ub, fa, fb = ua[ok], ub[ok], fa[ok], fb[ok]
    if return_faces:
        return ua, ub, fa, fb
    return ua, ub


def _owner_lookup(owner, resolution: int, where: str):
    """``owner`` (an ``(R, R)`` triangle-id image or a texel map) as ``(R, lookup)``,
    ``lookup(rows, cols)`` giving the triangle ids there; checks ``R == resolution``."""
    if hasattr(owner, "owner_at"):
        R, lookup = int(owner.resolution), owner.owner_at
    else:
        img = np.asarray(owner)
        square = img.ndim == 2 and img.shape[0] == img.shape[1]
        R = int(img.shape[0]) if square else -1
        lookup = lambda rows, cols: img[rows, cols]  # noqa: E731
    if R != resolution:
        raise ValueError(f"{where}: owner must be ({resolution}, {resolution}), got "
                         f"{getattr(owner, 'shape', R)}")
    return R, lookup


def _owned(u: np.ndarray, f: np.ndarray, owner, face_uvs: np.ndarray) -> np.ndarray:
    """True where the texel nearest to UV ``u`` belongs to triangle ``f`` or to a triangle
    sharing a UV corner with it (same island, not an overlapping one); ``owner`` as
    :func:`_owner_lookup` returns it."""
    R, lookup = owner
    px = np.clip(np.rint(uv_to_pixel(u, R, R)).astype(np.int64), 0, R - 1)
    own = lookup(px[:, 1], px[:, 0])
    mine = face_uvs[f]
    theirs = face_uvs[np.maximum(own, 0)]
    return (own >= 0) & (mine[:, :, None] == theirs[:, None, :]).any(axis=(1, 2))


#: Texels per strip in :func:`interior_step` (bounds its temporaries).
_STRIP_TEXELS = 1 << 22


def interior_step(texture: np.ndarray, inside: np.ndarray, channels_first: bool = False,
                  row_stride: int = 1) -> float:
    """Mean absolute difference (per channel) of 4-neighbour texel pairs inside islands.

    ``texture (R, R, C)``, or planes ``(C, R, R)`` with ``channels_first``; evaluated a
    strip of rows at a time (bounded memory at 8K).  ``row_stride`` > 1 estimates it from
    every ``row_stride``-th row (its horizontal pairs and its pairs with the next row)."""
    t = np.asarray(texture)
    if t.ndim == 2:
        t = t[None] if channels_first else t[:, :, None]
    planes = t if channels_first else np.moveaxis(t, 2, 0)
    inside = np.asarray(inside, bool)
    C, H, W = planes.shape
    rows = np.arange(0, H, max(1, int(row_stride)))  # each with its horizontal pairs and the one below
    total, count = 0.0, 0
    per = max(1, _STRIP_TEXELS // max(W, 1))
    for i in range(0, len(rows), per):
        r = rows[i:i + per]
        below = np.minimum(r + 1, H - 1)
        a, b = planes[:, r].astype(np.float32), planes[:, below].astype(np.float32)
        ma = inside[r]
        mh = ma[:, 1:] & ma[:, :-1]
        mv = ma & inside[below] & (r < H - 1)[:, None]
        dh = sum(np.abs(np.diff(a[c], axis=1)) for c in range(C)) / C
        dv = sum(np.abs(a[c] - b[c]) for c in range(C)) / C
        total += float(dh[mh].sum(dtype=np.float64)) + float(dv[mv].sum(dtype=np.float64))
        count += int(mh.sum()) + int(mv.sum())
    return total / count if count else float("nan")


def seam_ratio(texture: np.ndarray, faces: np.ndarray, face_uvs: np.ndarray, uvs: np.ndarray,
               owner=None, vertices: np.ndarray | None = None,
               weight: np.ndarray | None = None, per_edge: int = 4,
               channels_first: bool = False) -> dict:
    """Seam visibility of a texture ``(R, R, C)`` (row 0 at the top; planes ``(C, R, R)``
    with ``channels_first``).

    ``seam``: mean absolute step between the two sides of every seam, each sampled half a
    texel inside its island (so the pair is one texel apart on the surface).  ``near``:
    the step between neighbouring texels inside the islands *at the same places*: half
    a texel vs one and a half texels inside, on each side.  A seamless texture has
    ``seam / near`` about 1 whatever its content (the ICT hairline runs along a seam, so
    the global :func:`interior_step` would call a sharp hairline a seam).  ``weight``
    (R, R) drops samples whose weight is below 0.999 (e.g. coverage).  Returns
    ``{"seam", "near", "ratio", "n"}``.
    """
    R = texture.shape[1] if channels_first else texture.shape[0]
    planes = (texture if channels_first else
              np.moveaxis(np.asarray(texture).reshape(R, R, -1), 2, 0))
    kw = dict(per_edge=per_edge, vertices=vertices, return_faces=True)
    a0, b0, fa, fb = seam_samples(faces, face_uvs, uvs, R, inset=0.5, **kw)
    a1, b1, _, _ = seam_samples(faces, face_uvs, uvs, R, inset=1.5, **kw)
    if owner is not None:
        owner = _owner_lookup(owner, R, "seam_ratio")
        fu = np.asarray(face_uvs, np.int64)
        keep = (_owned(a0, fa, owner, fu) & _owned(b0, fb, owner, fu)
                & _owned(a1, fa, owner, fu) & _owned(b1, fb, owner, fu))
        a0, b0, a1, b1 = a0[keep], b0[keep], a1[keep], b1[keep]

    def at(u):
        px = uv_to_pixel(u, R, R).astype(np.float32)
        return np.stack([sample_plane(p, px) for p in planes], axis=1)

    ca0, cb0, ca1, cb1 = at(a0), at(b0), at(a1), at(b1)
    ok = np.ones(len(a0), bool)
    if weight is not None:
        for u in (a0, b0, a1, b1):
            ok &= sample_plane(weight, uv_to_pixel(u, R, R).astype(np.float32)) > 0.999
    if not ok.any():
        return {"seam": float("nan"), "near": float("nan"), "ratio": float("nan"), "n": 0}
    seam = float(np.abs(ca0 - cb0)[ok].mean())
    near = float(0.5 * (np.abs(ca0 - ca1)[ok].mean() + np.abs(cb0 - cb1)[ok].mean()))
    return {"seam": seam, "near": near, "ratio": seam / near if near > 0 else float("nan"),
            "n": int(ok.sum())}
