"""Compiled per-texel kernel of :func:`capture_pipeline.geometry.texel_map.interpolate` (numba).

``tri (N,)`` int32 triangle per texel, ``bary (N, 2)`` float32 barycentrics (of the
triangle's first two corners), ``faces (F, 3)`` int64 vertex indices, ``vals (V, C)``
float32 per-vertex values -> ``out (N, C)`` float32.  Its own module so that importing the
texel map (every stage) does not import numba.  Every texel is written by one iteration:
results do not depend on the thread count.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.jit import njit, prange


@njit(cache=True, parallel=True)
def interpolate_texels(tri, bary, faces, vals, out, normalise):
    # one texel per iteration: its triangle's three corner values blended by the texel's
    # barycentrics (b0, b1, 1 - b0 - b1), optionally scaled to unit length (normals)
    for i in prange(tri.shape[0]):
        f = tri[i]
        b0, b1 = bary[i, 0], bary[i, 1]
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        nn = np.float32(0)
        for ch in range(vals.shape[1]):
            v2 = vals[c, ch]
            x = v2 + b0 * (vals[a, ch] - v2) + b1 * (vals[b, ch] - v2)
            out[i, ch] = x
            nn += x * x
        if normalise:
            inv = np.float32(1) / max(np.sqrt(nn), np.float32(1e-12))
            for ch in range(vals.shape[1]):
                out[i, ch] *= inv
