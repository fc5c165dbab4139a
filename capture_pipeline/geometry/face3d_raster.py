"""face3d's ``render_colors`` on UV coordinates, bit for bit: the rasteriser TexTalker's
``scripts/gen_obj_diff.py`` draws its motion maps (``diff.npy``) with.

Shapes and units: ``uv (K, 2)`` float in the OBJ convention (origin bottom-left, ``v``
up; any float dtype, taken as float64 exactly), ``triangles (T, 3)`` int indices into
``uv``, ``colors (K, C)`` cast to float32; the image is ``(size, size, C)`` float32,
row 0 at the top.  Pixel coordinates are TexTalker's ``process_uv``: in float64
``x = u * (size - 1)``, ``y = (size - (v * (size - 1))) - 1``, then cast to float32
(face3d's ``render_colors`` casts the vertices to float32), depth ``z = 0``.

The rule, face3d ``face3d/mesh/cython/mesh_core.cpp`` ``_render_colors_core`` (Yao Feng,
https://github.com/YadiraF/face3d; compiled ``-std=c++11``, so float32 throughout and no
fused multiply-adds), reproduced operation by operation in float32:

- triangles are drawn in order; a triangle's box is ``x`` from ``max(ceil(min x), 0)`` to
  ``min(floor(max x), size - 1)`` (``y`` likewise), an empty box is skipped;
- a pixel ``(x, y)`` of the box (integer coordinates) is drawn when it lies within 2
  pixels of the image border (``x < 2``, ``x > size - 3``, ``y < 2`` or ``y > size - 3``:
  face3d draws those box pixels without the inside test) or passes ``isPointInTri``:
  with ``v0 = p2 - p0``, ``v1 = p1 - p0``, ``v2 = p - p0`` and the dot products
  ``d00, d01, d02, d11, d12``, ``inv = 0`` if ``d00*d11 - d01*d01 == 0`` else
  ``1 / (d00*d11 - d01*d01)``, ``a = (d11*d02 - d01*d12) * inv``,
  ``b = (d00*d12 - d01*d02) * inv``, inside when ``a >= 0 and b >= 0 and a + b < 1``
  (so a degenerate triangle, ``inv = 0``, claims its whole box);
- the weights are ``(1 - a - b, b, a)`` and the colour ``w0*c0 + w1*c1 + w2*c2``; the
  depth is interpolated the same way and a pixel is written only when it is greater than
  the buffer's (initially ``-999999``): every depth is 0, so the first triangle to draw
  a pixel keeps it; pixels no triangle draws stay 0.

:func:`split_quads` is gen_obj_diff's ``triangulate_faces`` ((0, 1, 2), (0, 2, 3));
:func:`uv_claims` counts, per pixel, the triangles that would draw it (for checking that
a layout has no overlapping triangles).
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.jit import njit

#: face3d's initial depth: ``np.zeros(.., float32) - 999999.``
_DEPTH0 = np.float32(-999999.0)


def split_quads(faces: np.ndarray) -> np.ndarray:
    """``(F, 3)`` triangles unchanged or ``(F, 4)`` quads -> ``(T, 3)`` int64 triangles,
    each quad ``(a, b, c, d)`` becoming ``(a, b, c), (a, c, d)`` in place (face order kept)."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] not in (3, 4) or f.dtype.kind not in "iu":
        raise InputError(f"faces: shape {f.shape} dtype {f.dtype}, expected (F, 3) or (F, 4) integer indices")
    f = f.astype(np.int64)
    if f.shape[1] == 3:
        return f.copy()
    return np.stack([f[:, [0, 1, 2]], f[:, [0, 2, 3]]], axis=1).reshape(-1, 3)


def uv_pixels(uv: np.ndarray, size: int) -> np.ndarray:
    """``(K, 2)`` float32 pixel coordinates of TexTalker's ``process_uv`` (module docstring)."""
    uv = np.asarray(uv, dtype=np.float64)
    x = uv[:, 0] * (size - 1)
    y = (size - uv[:, 1] * (size - 1)) - 1
    return np.stack([x, y], axis=1).astype(np.float32)


def _check(uv, triangles, size: int) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise InputError(f"size: {size!r}, expected a positive integer")
    uv = np.asarray(uv)
    if uv.ndim != 2 or uv.shape[1] != 2 or uv.dtype.kind != "f":
        raise InputError(f"uv: shape {uv.shape} dtype {uv.dtype}, expected (K, 2) float")
    if not np.isfinite(uv).all():
        raise InputError("uv: holds NaN or infinite values, expected finite coordinates")
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3 or tri.dtype.kind not in "iu":
        raise InputError(f"triangles: shape {tri.shape} dtype {tri.dtype}, expected (T, 3) integer indices")
    if tri.size and (tri.min() < 0 or tri.max() >= len(uv)):
        raise InputError(f"triangles: index {int(tri.min())}..{int(tri.max())}, expected 0..{len(uv) - 1}")
    return uv_pixels(uv, int(size)), np.ascontiguousarray(tri, dtype=np.int64)


@njit(cache=True, inline="always")
def _box(px, tri, i, w, h):
    """face3d's bounding box of triangle ``i`` (inclusive; empty when max < min)."""
    x0, x1, x2 = px[tri[i, 0], 0], px[tri[i, 1], 0], px[tri[i, 2], 0]
    y0, y1, y2 = px[tri[i, 0], 1], px[tri[i, 1], 1], px[tri[i, 2], 1]
    x_min = max(int(np.ceil(min(x0, min(x1, x2)))), 0)
    x_max = min(int(np.floor(max(x0, max(x1, x2)))), w - 1)
    y_min = max(int(np.ceil(min(y0, min(y1, y2)))), 0)
    y_max = min(int(np.floor(max(y0, max(y1, y2)))), h - 1)
    return x_min, x_max, y_min, y_max


@njit(cache=True, inline="always")
def _bary(fx, fy, p0x, p0y, p1x, p1y, p2x, p2y):
    """face3d's ``(u, v)`` of ``isPointInTri`` / ``get_point_weight``, in float32."""
    v0x = p2x - p0x
    v0y = p2y - p0y
    v1x = p1x - p0x
    v1y = p1y - p0y
    v2x = fx - p0x
    v2y = fy - p0y
    dot00 = v0x * v0x + v0y * v0y
    dot01 = v0x * v1x + v0y * v1y
    dot02 = v0x * v2x + v0y * v2y
    dot11 = v1x * v1x + v1y * v1y
    dot12 = v1x * v2x + v1y * v2y
    den = dot00 * dot11 - dot01 * dot01
    if den == np.float32(0.0):
        inv = np.float32(0.0)
    else:
        inv = np.float32(1.0) / den
    u = (dot11 * dot02 - dot01 * dot12) * inv
    v = (dot00 * dot12 - dot01 * dot02) * inv
    return u, v


@njit(cache=True, inline="always")
def _drawn(x, y, fx, fy, u, v, w, h):
    """face3d's draw test: the 2-pixel border band, or inside the triangle."""
    if x < 2 or x > w - 3 or y < 2 or y > h - 3:
        return True
    return u >= np.float32(0.0) and v >= np.float32(0.0) and u + v < np.float32(1.0)


@njit(cache=True)
def _render(px, tri, colors, image, depth):
    h, w, c = image.shape
    zero = np.float32(0.0)
    one = np.float32(1.0)
    for i in range(tri.shape[0]):
        x_min, x_max, y_min, y_max = _box(px, tri, i, w, h)
        if x_max < x_min or y_max < y_min:
            continue
        a, b, d = tri[i, 0], tri[i, 1], tri[i, 2]
        p0x, p0y, p1x, p1y, p2x, p2y = px[a, 0], px[a, 1], px[b, 0], px[b, 1], px[d, 0], px[d, 1]
        for y in range(y_min, y_max + 1):
            fy = np.float32(y)
            for x in range(x_min, x_max + 1):
                fx = np.float32(x)
                u, v = _bary(fx, fy, p0x, p0y, p1x, p1y, p2x, p2y)
                if not _drawn(x, y, fx, fy, u, v, w, h):
                    continue
                w0 = (one - u) - v
                w1 = v
                w2 = u
                p_depth = (w0 * zero + w1 * zero) + w2 * zero
                if p_depth > depth[y, x]:
                    for k in range(c):
                        image[y, x, k] = (w0 * colors[a, k] + w1 * colors[b, k]) + w2 * colors[d, k]
                    depth[y, x] = p_depth


@njit(cache=True)
def _claims(px, tri, count):
    h, w = count.shape
    for i in range(tri.shape[0]):
        x_min, x_max, y_min, y_max = _box(px, tri, i, w, h)
        if x_max < x_min or y_max < y_min:
            continue
        a, b, d = tri[i, 0], tri[i, 1], tri[i, 2]
        p0x, p0y, p1x, p1y, p2x, p2y = px[a, 0], px[a, 1], px[b, 0], px[b, 1], px[d, 0], px[d, 1]
        for y in range(y_min, y_max + 1):
            fy = np.float32(y)
            for x in range(x_min, x_max + 1):
                fx = np.float32(x)
                u, v = _bary(fx, fy, p0x, p0y, p1x, p1y, p2x, p2y)
                if _drawn(x, y, fx, fy, u, v, w, h):
                    count[y, x] += 1


def render_colors_uv(uv: np.ndarray, triangles: np.ndarray, colors: np.ndarray, size: int = 512) -> np.ndarray:
    """``(size, size, C)`` float32: ``colors (K, C)`` of the UV points ``uv (K, 2)``
    interpolated over ``triangles (T, 3)`` by face3d's ``render_colors`` rule (module
    docstring), bit for bit."""
    px, tri = _check(uv, triangles, size)
    col = np.asarray(colors)
    if col.ndim != 2 or col.shape[0] != len(px) or col.shape[1] < 1 or col.dtype.kind not in "fiu":
        raise InputError(f"colors: shape {col.shape} dtype {col.dtype}, expected ({len(px)}, C) numbers")
    col = np.ascontiguousarray(col, dtype=np.float32)
    image = np.zeros((size, size, col.shape[1]), dtype=np.float32)
    depth = np.full((size, size), _DEPTH0, dtype=np.float32)
    _render(px, tri, col, image, depth)
    return image


def uv_claims(uv: np.ndarray, triangles: np.ndarray, size: int = 512) -> np.ndarray:
    """``(size, size)`` int32: how many of ``triangles`` would draw each pixel under
    face3d's rule (0 = background; more than 1 = overlapping triangles there, the first
    one wins in :func:`render_colors_uv`).  The rule's edges ``p0 p1`` and ``p0 p2`` are
    closed, so a pixel exactly on an edge two triangles share counts for both."""
    px, tri = _check(uv, triangles, size)
    count = np.zeros((size, size), dtype=np.int32)
    _claims(px, tri, count)
    return count
