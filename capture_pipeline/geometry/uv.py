"""UV layout conventions and the UDIM packing rule.

UVs are ``(T, 2)`` float arrays in the OBJ convention: origin bottom-left, ``u`` to the
right, ``v`` up.  A ``W x H`` texture's texel ``(i, j)`` (column ``i``, row ``j`` counted
from the *bottom*) has its centre at ``((i + 0.5) / W, (j + 0.5) / H)``; in an image
array (row 0 at the top) that texel is ``img[H - 1 - j, i]``.

Packing rule (documented in docs/ARCHITECTURE.md): a template whose UVs span
``n_u x n_v`` unit tiles (UDIM-style, tile ``(a, b)`` holds ``u in [a, a+1)``,
``v in [b, b+1)``) is packed into one square texture by placing the tiles side by side:
``u' = (u - u0) / n_u``, ``v' = (v - v0) / n_v`` with ``(u0, v0)`` the lowest tile's
corner.  For the ICT head (face in tile 0, head/neck/eyes/mouth in tile 1) that is
``u' = u / 2``.
"""

from __future__ import annotations

import numpy as np


def udim_tiles(uvs: np.ndarray) -> tuple[int, int, int, int]:
    """``(u0, v0, n_u, n_v)``: the lowest tile corner and the tile counts spanned."""
    uvs = np.asarray(uvs, dtype=np.float64)
    if uvs.ndim != 2 or uvs.shape[1] != 2:
        raise ValueError(f"uvs: expected shape (T, 2), got {uvs.shape}")
    eps = 1e-6  # a coordinate exactly on a tile's upper edge belongs to that tile
    lo = np.floor(uvs.min(axis=0) + eps).astype(int)
    hi = np.floor(uvs.max(axis=0) - eps).astype(int)
    n = hi - lo + 1
    return int(lo[0]), int(lo[1]), int(n[0]), int(n[1])


def pack_udim(uvs: np.ndarray) -> np.ndarray:
    """Pack multi-tile UVs into ``[0, 1]^2`` by the side-by-side rule above."""
    u0, v0, nu, nv = udim_tiles(uvs)
    out = np.asarray(uvs, dtype=np.float64).copy()
    out[:, 0] = (out[:, 0] - u0) / nu
    out[:, 1] = (out[:, 1] - v0) / nv
    return out.astype(np.float32)


def texel_centers(width: int, height: int) -> np.ndarray:
    """``(H, W, 2)`` UV of every texel centre, in image-array order (row 0 = top, v high)."""
    u = (np.arange(width) + 0.5) / width
    v = 1.0 - (np.arange(height) + 0.5) / height
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


def uv_to_pixel(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """UV -> continuous image-array coordinates ``(x, y)`` (pixel centres at integers)."""
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[..., 0] * width - 0.5, (1.0 - uv[..., 1]) * height - 0.5], axis=-1)
