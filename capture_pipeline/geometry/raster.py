"""Vectorised triangle rasterisation: UV-space texel maps and camera depth buffers.

Inputs are 2-D vertex positions in continuous image-array coordinates ``(N, 2)`` float
(``x`` column, ``y`` row, pixel centres at integers, as OpenCV) and triangles ``(F, 3)``
int.  A pixel belongs to a triangle when its centre lies inside it (closed edges; a
pixel on an edge shared by two triangles goes to one of them).

Rasterisation is done without a Python loop over pixels or triangles: each chunk of
triangles expands to the pixel centres of its bounding boxes (``np.repeat`` + offsets),
barycentrics (:mod:`capture_pipeline.geometry.triangle`) are evaluated for all candidates
at once, and the inside ones are kept.
UV maps resolve overlaps with a scatter-min (``torch.Tensor.scatter_reduce_``, ``amin``)
of the triangle index; depth buffers are drawn by a compiled loop over the triangles
(:mod:`capture_pipeline.geometry.zbuffer`) keeping the smaller perspective-correct depth.

Reference: Pineda, "A Parallel Algorithm for Polygon Rasterization", SIGGRAPH 1988 (edge
functions); perspective-correct depth by interpolating ``1/z`` in screen space.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.geometry.triangle import barycentric, edge_coefficients

#: Candidate pixels evaluated per batch; bounds temporary memory (~40 bytes each).
_BATCH = 1 << 22
#: Barycentric tolerance so that pixel centres exactly on a shared edge are not lost.
_EDGE_EPS = 1e-6


def _candidates(coef: np.ndarray, tri_xy: np.ndarray, width: int, height: int):
    """Yield ``(tri_index, px, py)`` candidate pixel centres, batch by batch.

    Scanline spans: every triangle is cut by the rows of its bounding box, each row's
    ``x`` interval is intersected with the three edge half-planes, and only the pixel
    centres in those spans are produced (about the triangle's area, not its box's).
    """
    ylo = np.maximum(np.ceil(tri_xy[:, :, 1].min(axis=1) - _EDGE_EPS), 0)
    yhi = np.minimum(np.floor(tri_xy[:, :, 1].max(axis=1) + _EDGE_EPS), height - 1)
    ok = np.isfinite(coef).all(axis=1) & (yhi >= ylo)
    tris = np.nonzero(ok)[0]
    nrows = (yhi[tris] - ylo[tris] + 1).astype(np.int64)
    rt = np.repeat(tris, nrows)  # one entry per (triangle, row)
    ry = ylo[rt] + (np.arange(int(nrows.sum())) - np.repeat(np.cumsum(nrows) - nrows, nrows))
    k = coef[rt]
    dy = ry - k[:, 5]
    # l_i(x) = a_i * (x - cx) + b_i(y) >= -eps for the three barycentrics
    a = np.stack([k[:, 0], k[:, 2], -(k[:, 0] + k[:, 2])], axis=1)
    bconst = np.stack([k[:, 1] * dy, k[:, 3] * dy, 1.0 - (k[:, 1] + k[:, 3]) * dy], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        root = k[:, 4:5] - (bconst + _EDGE_EPS) / a  # where l_i crosses -eps
    lower = np.where(a > 0, root, -np.inf)
    upper = np.where(a < 0, root, np.inf)
    empty = ((a == 0) & (bconst < -_EDGE_EPS)).any(axis=1)
    xl = np.maximum(np.ceil(lower.max(axis=1) - 1e-9), 0)
    xr = np.minimum(np.floor(upper.min(axis=1) + 1e-9), width - 1)
    cnt = np.where(empty | ~(xr >= xl), 0, xr - xl + 1).astype(np.int64)
    keep = cnt > 0
    rt, ry, xl, cnt = rt[keep], ry[keep].astype(np.int64), xl[keep].astype(np.int64), cnt[keep]
    csum = np.cumsum(cnt)
    start = 0
    while start < len(rt):
        base = csum[start - 1] if start else 0
        stop = max(int(np.searchsorted(csum, base + _BATCH, side="right")), start + 1)
        c = cnt[start:stop]
        span = np.repeat(np.arange(start, stop), c)
        offs = np.arange(int(c.sum()), dtype=np.int64) - np.repeat(np.cumsum(c) - c, c)
        yield rt[span], xl[span] + offs, ry[span]
        start = stop


def _inside(l0: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """Closed-interior test of barycentric weights (``-_EDGE_EPS`` tolerance; NaN: out)."""
    with np.errstate(invalid="ignore"):
        return (l0 >= -_EDGE_EPS) & (l1 >= -_EDGE_EPS) & (l2 >= -_EDGE_EPS)


def _check(xy: np.ndarray, faces: np.ndarray, width: int, height: int, what: str) -> None:
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"{what}: xy must have shape (N, 2), got {xy.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{what}: faces must have shape (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(xy)):
        raise ValueError(f"{what}: faces index vertices outside 0..{len(xy) - 1}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"{what}: width and height must be >= 1, got {width}x{height}")


def rasterize_ids(xy: np.ndarray, faces: np.ndarray, width: int, height: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise a non-overlapping 2-D triangulation (a UV layout).

    Returns ``tri (H, W) int32`` (-1 where no triangle covers the pixel centre) and
    ``bary (H, W, 2) float32``: the weights of the triangle's first two corners (the
    third is ``1 - b0 - b1``).  Where triangles overlap (e.g. the ICT eyeballs' UVs lie
    over the face tile), the one with the lowest index wins (deterministic).
    """
    import torch

    xy = np.asarray(xy, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    _check(xy, faces, width, height, "rasterize_ids")
    tri_xy = xy[faces]
    coef = edge_coefficients(tri_xy)
    big = np.iinfo(np.int32).max
    tri = torch.full((height * width,), big, dtype=torch.int32)
    bary = np.zeros((height * width, 2), dtype=np.float32)
    # batches come in increasing triangle order, so the winner (scatter-min of the
    # index) of a pixel is final after the first batch covering it: write its weights then
    for tid, px, py in _candidates(coef, tri_xy, width, height):
        l0, l1, l2 = barycentric(coef[tid], px, py)
        inside = _inside(l0, l1, l2)
        flat = (py * width + px)[inside]
        t = tid[inside].astype(np.int32)
        tri.scatter_reduce_(0, torch.from_numpy(flat), torch.from_numpy(t), reduce="amin",
                            include_self=True)
        win = tri.numpy()[flat] == t
        flat = flat[win]  # (pixels won in an earlier batch are rewritten identically)
        bary[flat, 0] = l0[inside][win]
        bary[flat, 1] = l1[inside][win]
    tri = tri.numpy()
    tri[tri == big] = -1
    return tri.reshape(height, width), bary.reshape(height, width, 2)


def depth_buffer(xy: np.ndarray, z: np.ndarray, faces: np.ndarray, width: int, height: int
                 ) -> np.ndarray:
    """Z-buffer of a triangle mesh already projected to pixels.

    ``xy (V, 2)`` pixel positions of the vertices, ``z (V,)`` their camera depths (mm,
    > 0 in front of the camera).  Triangles with any vertex behind the camera (z <= 0 or
    NaN pixel) are dropped.  Returns ``(H, W) float32`` depth with ``inf`` where the
    mesh does not cover the pixel centre.  Compiled (:mod:`capture_pipeline.geometry.zbuffer`):
    one pass over the triangles in order, each testing the pixel centres of its bounding
    box with the edge functions of :mod:`capture_pipeline.geometry.triangle` and keeping the smaller
    perspective-correct depth.
    """
    xy = np.asarray(xy, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    _check(xy, faces, width, height, "depth_buffer")
    if z.shape != (len(xy),):
        raise ValueError(f"depth_buffer: z must have shape ({len(xy)},), got {z.shape}")
    from capture_pipeline.geometry.zbuffer import zbuffer  # numba: imported only when a depth buffer is drawn

    buf = np.full((int(height), int(width)), np.inf, dtype=np.float32)
    zbuffer(np.ascontiguousarray(xy), np.ascontiguousarray(z), np.ascontiguousarray(faces), buf,
            _EDGE_EPS)
    return buf
