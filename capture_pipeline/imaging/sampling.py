"""Image sampling at fractional pixel positions: bilinear and bicubic, border replicated.

Positions are ``(x, y)`` in continuous image-array coordinates, pixel centres at integers
(OpenCV's convention: ``(0, 0)`` is the centre of the top-left pixel, ``x`` the column).
Outside the image the border pixels are replicated (``cv2.BORDER_REPLICATE``): callers
zero the weights of such samples.  Bicubic is Keys' cubic convolution with ``a = -0.75``
(R. Keys, "Cubic convolution interpolation for digital image processing", IEEE TASSP
1981), OpenCV's ``INTER_CUBIC``.

Three evaluations, each kept for its callers' arithmetic (the tests hold all three to
``cv2.remap``):

* :func:`sample`: ``cv2.remap`` of compact sample lists ``(N, 2)`` -> ``(N, C)`` float32
  (OpenCV quantises the fractions to 1/32 pixel);
* :func:`sample_plane`: one plane ``(H, W)`` of any dtype (half floats without a float32
  copy of the plane) -> ``(N,)`` float32, exact fractions;
* :func:`bilinear3`, :func:`cubic3`: compiled per-element samples of ``(H, W, 3)`` images
  for numba kernels (inlined), exact float32 fractions, integer images decoded through a
  table ``lut`` before interpolation (linear light).
"""

from __future__ import annotations

import cv2
import numpy as np
from numba import types
from numba.extending import overload

from capture_pipeline.jit import njit

#: Width of the 2-D maps handed to ``cv2.remap`` for compact sample lists (its maps
#: must stay below 32767 on each side).
_REMAP_COLS = 4096


def sample(img: np.ndarray, px: np.ndarray, cubic: bool = False) -> np.ndarray:
    """Bilinear (or, with ``cubic``, bicubic) samples ``(N,)+img.shape[2:]`` float32 of
    ``img (H, W[, C])`` float32 at ``px (N, 2)`` (NaN positions sample pixel 0)."""
    px = np.asarray(px)
    if px.ndim != 2 or px.shape[1] != 2:
        raise ValueError(f"sample: positions must have shape (N, 2), got {px.shape}")
    if img.ndim not in (2, 3):
        raise ValueError(f"sample: image must be (H, W) or (H, W, C), got {img.shape}")
    n = len(px)
    if n == 0:
        return np.zeros((0,) + img.shape[2:], dtype=np.float32)
    rows = -(-n // _REMAP_COLS)
    pad = rows * _REMAP_COLS - n
    mx = np.pad(px[:, 0].astype(np.float32), (0, pad)).reshape(rows, _REMAP_COLS)
    my = np.pad(px[:, 1].astype(np.float32), (0, pad)).reshape(rows, _REMAP_COLS)
    np.nan_to_num(mx, copy=False)
    np.nan_to_num(my, copy=False)
    out = cv2.remap(img, mx, my, cv2.INTER_CUBIC if cubic else cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape((rows * _REMAP_COLS,) + img.shape[2:])[:n]


def sample_plane(plane: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bilinear samples ``(N,)`` float32 of one plane ``(H, W)`` at ``px (N, 2)``: float32
    planes through :func:`sample`; others (half floats) by gathering the four neighbours
    and weighting them in float32, ``(v00 (1-fx) + v01 fx) (1-fy) + (v10 (1-fx) + v11 fx) fy``
    (no full-plane float32 copy)."""
    if plane.ndim != 2:
        raise ValueError(f"sample_plane: plane must be (H, W), got {plane.shape}")
    if plane.dtype == np.float32:
        return sample(np.ascontiguousarray(plane), px).reshape(-1)
    H, W = plane.shape
    x0 = np.floor(px[:, 0])
    y0 = np.floor(px[:, 1])
    fx = (px[:, 0] - x0).astype(np.float32)
    fy = (px[:, 1] - y0).astype(np.float32)
    xa = np.clip(x0, 0, W - 1).astype(np.int64)
    xb = np.clip(x0 + 1, 0, W - 1).astype(np.int64)
    ya = np.clip(y0, 0, H - 1).astype(np.int64)
    yb = np.clip(y0 + 1, 0, H - 1).astype(np.int64)
    v = lambda y, x: plane[y, x].astype(np.float32)  # noqa: E731
    return ((v(ya, xa) * (1 - fx) + v(ya, xb) * fx) * (1 - fy)
            + (v(yb, xa) * (1 - fx) + v(yb, xb) * fx) * fy)


# ---------------------------------------------------------------- compiled, per element

def tap(img, lut, y, x, ch):
    """One decoded sample inside compiled code: ``lut[img[y, x, ch]]`` for integer
    images, ``img[y, x, ch]`` for float ones (numba only)."""
    raise NotImplementedError("tap is compiled only (numba)")


@overload(tap, inline="always")
def _tap_impl(img, lut, y, x, ch):
    if isinstance(img.dtype, types.Integer):
        return lambda img, lut, y, x, ch: lut[img[y, x, ch]]
    return lambda img, lut, y, x, ch: img[y, x, ch]


@njit(cache=True, inline="always")
def clampi(i, n):
    """``i`` clamped to ``[0, n - 1]`` as an unsigned index (array indexing then skips
    its negative-index wraparound branch)."""
    return np.uintp(0 if i < 0 else (n - 1 if i >= n else i))


@njit(cache=True, inline="always")
def cubic_weights(t):
    """Keys (1981) weights, ``a = -0.75``, of the four taps at offsets -1, 0, 1, 2 of a
    float32 fraction ``t`` in [0, 1)."""
    a = np.float32(-0.75)
    one = np.float32(1)
    x0 = one + t
    x1 = t
    x2 = one - t
    x3 = np.float32(2) - t
    w0 = ((a * x0 - np.float32(5) * a) * x0 + np.float32(8) * a) * x0 - np.float32(4) * a
    w1 = ((a + np.float32(2)) * x1 - (a + np.float32(3))) * x1 * x1 + one
    w2 = ((a + np.float32(2)) * x2 - (a + np.float32(3))) * x2 * x2 + one
    w3 = ((a * x3 - np.float32(5) * a) * x3 + np.float32(8) * a) * x3 - np.float32(4) * a
    return w0, w1, w2, w3


@njit(cache=True, inline="always")
def bilinear3(img, lut, x, y):
    """Bilinear sample ``(r, g, b)`` float32 of ``img (H, W, 3)`` at float32 ``(x, y)``,
    border replicated: ``sum v_ij w_ij`` with ``w00 = (1-fx)(1-fy)``, ``w01 = fx (1-fy)``,
    ``w10 = (1-fx) fy``, ``w11 = fx fy``; integer images decoded through ``lut``."""
    H, W = img.shape[0], img.shape[1]
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = np.float32(x - x0)
    fy = np.float32(y - y0)
    xi, yi = int(x0), int(y0)
    xa, xb = clampi(xi, W), clampi(xi + 1, W)
    ya, yb = clampi(yi, H), clampi(yi + 1, H)
    w00 = (np.float32(1) - fx) * (np.float32(1) - fy)
    w01 = fx * (np.float32(1) - fy)
    w10 = (np.float32(1) - fx) * fy
    w11 = fx * fy
    r = (tap(img, lut, ya, xa, 0) * w00 + tap(img, lut, ya, xb, 0) * w01
         + tap(img, lut, yb, xa, 0) * w10 + tap(img, lut, yb, xb, 0) * w11)
    g = (tap(img, lut, ya, xa, 1) * w00 + tap(img, lut, ya, xb, 1) * w01
         + tap(img, lut, yb, xa, 1) * w10 + tap(img, lut, yb, xb, 1) * w11)
    b = (tap(img, lut, ya, xa, 2) * w00 + tap(img, lut, ya, xb, 2) * w01
         + tap(img, lut, yb, xa, 2) * w10 + tap(img, lut, yb, xb, 2) * w11)
    return r, g, b


@njit(cache=True, inline="always")
def cubic3(img, lut, x, y):
    """Bicubic sample ``(r, g, b)`` float32 (Keys, ``a = -0.75``) of ``img (H, W, 3)`` at
    float32 ``(x, y)``, border replicated: rows weighted by :func:`cubic_weights` of
    ``fy`` and summed top to bottom, each row the ``fx``-weighted sum of its four taps."""
    H, W = img.shape[0], img.shape[1]
    x0 = np.floor(x)
    y0 = np.floor(y)
    xi, yi = int(x0), int(y0)
    wx0, wx1, wx2, wx3 = cubic_weights(np.float32(x - x0))
    wy0, wy1, wy2, wy3 = cubic_weights(np.float32(y - y0))
    c0, c1, c2, c3 = (clampi(xi - 1, W), clampi(xi, W), clampi(xi + 1, W),
                      clampi(xi + 2, W))
    r = np.float32(0)
    g = np.float32(0)
    b = np.float32(0)
    for j in range(4):
        yy = clampi(yi - 1 + j, H)
        wy = wy0 if j == 0 else (wy1 if j == 1 else (wy2 if j == 2 else wy3))
        r += wy * (tap(img, lut, yy, c0, 0) * wx0 + tap(img, lut, yy, c1, 0) * wx1
                   + tap(img, lut, yy, c2, 0) * wx2 + tap(img, lut, yy, c3, 0) * wx3)
        g += wy * (tap(img, lut, yy, c0, 1) * wx0 + tap(img, lut, yy, c1, 1) * wx1
                   + tap(img, lut, yy, c2, 1) * wx2 + tap(img, lut, yy, c3, 1) * wx3)
        b += wy * (tap(img, lut, yy, c0, 2) * wx0 + tap(img, lut, yy, c1, 2) * wx1
                   + tap(img, lut, yy, c2, 2) * wx2 + tap(img, lut, yy, c3, 2) * wx3)
    return r, g, b
