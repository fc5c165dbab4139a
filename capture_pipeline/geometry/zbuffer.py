"""Compiled z-buffer (numba) for :func:`capture_pipeline.geometry.raster.depth_buffer`.

``xy (V, 2)`` float64 pixel positions and ``z (V,)`` depths (mm) of the vertices, ``faces
(F, 3)``; ``buf (H, W)`` float32 is lowered in place to the nearest perspective-correct
depth (interpolating 1/z in screen space) of every triangle whose closed interior holds a
pixel centre (barycentrics: :mod:`capture_pipeline.geometry.triangle`'s ``edge_terms`` and
``weights``, compiled here, so each pixel's weights are the rasteriser's bit for bit);
triangles with a corner behind the camera, a NaN corner or no area are skipped.
Triangles are drawn in order in one thread, so the result is deterministic.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.geometry import triangle
from capture_pipeline.jit import njit

_edge_terms = njit(cache=True, inline="always")(triangle.edge_terms)
_weights = njit(cache=True, inline="always")(triangle.weights)
_MIN_DET = triangle.MIN_DET


@njit(cache=True)
def zbuffer(xy, z, faces, buf, eps):
    H, W = buf.shape
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        z0, z1, z2 = z[i0], z[i1], z[i2]
        ax, ay, bx, by, cx, cy = xy[i0, 0], xy[i0, 1], xy[i1, 0], xy[i1, 1], xy[i2, 0], xy[i2, 1]
        if not (z0 > 0 and z1 > 0 and z2 > 0):
            continue
        if not (np.isfinite(ax) and np.isfinite(ay) and np.isfinite(bx) and np.isfinite(by)
                and np.isfinite(cx) and np.isfinite(cy)):
            continue
        det, n0, n1, n2, n3 = _edge_terms(ax, ay, bx, by, cx, cy)
        if not abs(det) > _MIN_DET:
            continue
        inv = 1.0 / det
        k0, k1, k2, k3 = n0 * inv, n1 * inv, n2 * inv, n3 * inv
        iz0, iz1, iz2 = 1.0 / z0, 1.0 / z1, 1.0 / z2
        x0 = max(int(np.ceil(min(ax, bx, cx) - eps)), 0)
        x1 = min(int(np.floor(max(ax, bx, cx) + eps)), W - 1)
        y0 = max(int(np.ceil(min(ay, by, cy) - eps)), 0)
        y1 = min(int(np.floor(max(ay, by, cy) + eps)), H - 1)
        for py in range(y0, y1 + 1):
            dy = py - cy
            for px in range(x0, x1 + 1):
                l0, l1, l2 = _weights(k0, k1, k2, k3, px - cx, dy)
                if l0 >= -eps and l1 >= -eps and l2 >= -eps:
                    d = np.float32(1.0 / (l0 * iz0 + l1 * iz1 + l2 * iz2))
                    if d < buf[py, px]:
                        buf[py, px] = d
