"""Encoding one frame's planes: the EXR, the previews, the stats grid and the flicker
means, all from the half-float planes ``(4, R, R)`` that
:func:`stages.texture.frame.texture_frame` makes."""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

if TYPE_CHECKING:
    from stages.texture.frame import FrameTexture


#: Colour of unobserved island texels in previews (linear magenta).
UNSEEN_RGB = (1.0, 0.0, 1.0)


def downsample(planes: np.ndarray, size: int) -> np.ndarray:
    """Area-average square planes ``(C, R, R)`` float32 or float16 to a float32 image
    ``(size, size, C)``."""
    if planes.dtype == np.float16 and planes.shape[1] % size == 0:
        from capture_pipeline.imaging.half import block_means

        return block_means(planes, size)  # (also the conversion alone, size = R)
    if planes.shape[1] == size:
        return np.ascontiguousarray(np.moveaxis(planes, 0, 2), dtype=np.float32)
    return np.stack([cv2.resize(p.astype(np.float32, copy=False), (size, size),
                                interpolation=cv2.INTER_AREA) for p in planes], axis=2)


def _preview(srgb: np.ndarray, alpha: np.ndarray, island: np.ndarray) -> bytes:
    # unobserved island texels magenta, background black (marked on the 8-bit codes:
    # linear 0 and 1 are codes 0 and 255), libdeflate level 1: a preview, speed over size
    from capture_pipeline.exchange.png import encode_png_up

    srgb[island & (alpha < 1e-3)] = np.rint(np.asarray(UNSEEN_RGB) * 255).astype(np.uint8)
    srgb[~island] = 0
    return encode_png_up(srgb)


def preview_png_full(planes: np.ndarray, island: np.ndarray) -> bytes:
    """:func:`preview_png` of half-float planes ``(4, R, R)`` at their own size: each
    value's sRGB code by one table lookup of its bits (exact, no float32 copy)."""
    from capture_pipeline.imaging.colour import srgb8_of_half

    srgb = np.ascontiguousarray(np.moveaxis(srgb8_of_half()[planes[:3].view(np.uint16)], 0, 2))
    return _preview(srgb, planes[3], island)


def preview_png(small: np.ndarray, island: np.ndarray) -> bytes:
    """8-bit sRGB preview of a downsampled RGBA texture ``(S, S, 4)`` and its island mask
    ``(S, S)``; unobserved texels of the islands magenta, background black."""
    from capture_pipeline.imaging.colour import to_srgb8_fast

    return _preview(to_srgb8_fast(small[:, :, :3]), small[:, :, 3], island)


def encode_exr(planes: np.ndarray) -> bytes:
    """Half-float RGBA EXR of the planes ``(4, R, R)``."""
    from capture_pipeline.exchange.images import encode_exr_planes

    return encode_exr_planes(planes, ("R", "G", "B", "A"), pixel_type="half")


def stats_rgb(planes: np.ndarray, preview: np.ndarray | None, S: int) -> np.ndarray:
    """``(S, S, 3)`` float64 block means of the planes' RGB for the flicker sums: from the
    ``(2S, 2S, 4)`` preview's block means when there is one (2 x 2 means of means, the
    same up to float32 rounding; the default 1024 preview and 512 stats), else direct."""
    if preview is not None and preview.shape[0] == 2 * S:
        v = preview[:, :, :3]
        return ((v[0::2, 0::2] + v[1::2, 0::2]) + (v[0::2, 1::2] + v[1::2, 1::2])
                ).astype(np.float64) * 0.25
    return downsample(planes[:3], S).astype(np.float64)


def grid_stats(ft: FrameTexture, S: int) -> tuple[np.ndarray, np.ndarray]:
    """``(S, S, 3)`` float16 (view count, weight sum, coverage) and ``(S, S)`` int8 dominant
    camera on the stats grid (nearest sampling of the geometry grid)."""
    gm = ft.geo
    G = gm.resolution
    st = np.stack([ft.view_count.astype(np.float32), ft.weight_sum, ft.coverage_g], axis=1)
    dense = gm.scatter(st, dtype=np.float32)
    dom = gm.scatter(ft.dominant.astype(np.int8), fill=-1)
    idx = ((np.arange(S) + 0.5) * G / S).astype(np.int64)
    return dense[idx][:, idx].astype(np.float16), dom[idx][:, idx]

