"""Per-camera visibility of surface points: depth buffers and distance-to-edge maps.

For one camera and one frame, :func:`camera_maps` rasterises the whole mesh (every part,
so eyeballs and the mouth interior occlude correctly) into a depth buffer at
``scale`` x the camera's resolution (``(h, w)`` float32 mm, ``inf`` = background), and
derives an *edge distance* map: for every depth-buffer pixel, the distance in
full-resolution pixels to the nearest silhouette (background), depth discontinuity or
image border.  :func:`point_visibility` tests points (their full-resolution pixel
positions and depths) against those maps: visible when the point's depth is within a
relative epsilon of the buffer's, plus its edge distance for fading weights.

Depth test against a rasterised z-buffer instead of a ray per texel (shadow-mapping,
Williams, "Casting curved shadows on curved surfaces", SIGGRAPH 1978).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from capture_pipeline.geometry.camera import project32, scale_intrinsics
from capture_pipeline.geometry.raster import depth_buffer


@dataclass(frozen=True)
class CameraMaps:
    scale: float
    depth: np.ndarray       # (h, w) float32 mm, inf = background
    edge_dist: np.ndarray   # (h, w) float32, full-resolution pixels to the nearest edge


def camera_maps(vertices: np.ndarray, faces: np.ndarray, cam, scale: float = 0.25,
                discontinuity_rel: float = 0.02) -> CameraMaps:
    """Depth buffer and edge-distance map of a mesh ``vertices (V, 3)`` mm, ``faces (F, 3)``
    seen by ``cam`` (a :class:`capture_pipeline.schemas.rig.RigCamera`: ``K``, ``dist``,
    ``R``, ``t``, ``size``).

    A depth discontinuity is a jump between 4-neighbour pixels larger than
    ``discontinuity_rel`` x depth.
    """
    W, H = cam.size
    w, h = max(1, int(round(W * scale))), max(1, int(round(H * scale)))
    s = w / W
    xy, z = project32(vertices, scale_intrinsics(cam.K, s), cam.dist, cam.R, cam.t, (w, h))
    depth = depth_buffer(xy, z, faces, w, h)
    fg = np.isfinite(depth)
    d = np.where(fg, depth, 0).astype(np.float32)
    edge = ~fg
    thr = discontinuity_rel * d
    for axis in (0, 1):
        jump = np.abs(np.diff(d, axis=axis))
        both = fg & np.roll(fg, -1, axis=axis)
        both = both[:-1] if axis == 0 else both[:, :-1]
        big = both & (jump > (thr[:-1] if axis == 0 else thr[:, :-1]))
        if axis == 0:
            edge[:-1] |= big
            edge[1:] |= big
        else:
            edge[:, :-1] |= big
            edge[:, 1:] |= big
    # image border counts as an edge: pad with a frame of edge pixels
    src = np.ones((h + 2, w + 2), dtype=np.uint8)
    src[1:-1, 1:-1] = (~edge).astype(np.uint8)
    src[0, :] = src[-1, :] = src[:, 0] = src[:, -1] = 0
    dist = cv2.distanceTransform(src, cv2.DIST_L2, 5)[1:-1, 1:-1]
    return CameraMaps(s, depth, (dist / s).astype(np.float32))


def _to_small(px: np.ndarray, s: float) -> np.ndarray:
    return (px + 0.5) * s - 0.5


def point_visibility(maps: CameraMaps, px: np.ndarray, z: np.ndarray, eps_rel: float = 0.005
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``px (N, 2)`` full-resolution pixels and ``z (N,)`` mm -> ``(visible (N,) bool,
    edge_dist (N,) float32 full-res px)``.

    The depth buffer is read at the nearest pixel ``d``; the point passes when
    ``z <= d * (1 + eps_rel)``.  Points off the image are invisible with edge distance 0.
    """
    h, w = maps.depth.shape
    q = _to_small(px.astype(np.float32), maps.scale)
    with np.errstate(invalid="ignore"):
        xi = np.rint(q[:, 0])
        yi = np.rint(q[:, 1])
        on = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h) & (z > 0)
    xi = np.where(on, xi, 0).astype(np.int64)
    yi = np.where(on, yi, 0).astype(np.int64)
    d = maps.depth[yi, xi]
    vis = on & (z <= d * (1.0 + eps_rel))
    ed = np.where(on, maps.edge_dist[yi, xi], 0.0).astype(np.float32)
    return vis, ed
