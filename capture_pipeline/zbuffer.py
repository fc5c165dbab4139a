"""Compiled z-buffer (numba) for :func:`capture_pipeline.raster.depth_buffer`.

``tri_xy (F, 3, 2)`` float64 pixel positions of each triangle's corners, ``coef (F, 6)``
their edge-function coefficients (:func:`capture_pipeline.raster._edge_coefficients`,
NaN for degenerate triangles), ``inv_z (F, 3)`` the corners' 1 / depth; ``buf (H, W)``
float32 is lowered in place to the nearest perspective-correct depth (interpolating
1/z in screen space) of every triangle whose closed interior holds a pixel centre.
Triangles are drawn in order in one thread, so the result is deterministic.
"""

from __future__ import annotations

import numpy as np
from .jit import njit


@njit(cache=True)
def zbuffer(tri_xy, coef, inv_z, buf, eps):
    H, W = buf.shape
    for f in range(tri_xy.shape[0]):
        k0, k1, k2, k3, cx, cy = (coef[f, 0], coef[f, 1], coef[f, 2], coef[f, 3],
                                  coef[f, 4], coef[f, 5])
        if not (np.isfinite(k0) and np.isfinite(k1) and np.isfinite(k2) and np.isfinite(k3)):
            continue
        xmin = min(tri_xy[f, 0, 0], tri_xy[f, 1, 0], tri_xy[f, 2, 0])
        xmax = max(tri_xy[f, 0, 0], tri_xy[f, 1, 0], tri_xy[f, 2, 0])
        ymin = min(tri_xy[f, 0, 1], tri_xy[f, 1, 1], tri_xy[f, 2, 1])
        ymax = max(tri_xy[f, 0, 1], tri_xy[f, 1, 1], tri_xy[f, 2, 1])
        x0 = max(int(np.ceil(xmin - eps)), 0)
        x1 = min(int(np.floor(xmax + eps)), W - 1)
        y0 = max(int(np.ceil(ymin - eps)), 0)
        y1 = min(int(np.floor(ymax + eps)), H - 1)
        for py in range(y0, y1 + 1):
            dy = py - cy
            for px in range(x0, x1 + 1):
                dx = px - cx
                l0 = k0 * dx + k1 * dy
                l1 = k2 * dx + k3 * dy
                l2 = 1.0 - l0 - l1
                if l0 >= -eps and l1 >= -eps and l2 >= -eps:
                    d = np.float32(1.0 / (l0 * inv_z[f, 0] + l1 * inv_z[f, 1] + l2 * inv_z[f, 2]))
                    if d < buf[py, px]:
                        buf[py, px] = d
