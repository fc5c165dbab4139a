"""View weights, image sampling and band-split blending of per-view texel colours.

Compact per-texel arrays: ``(N,)`` weights, ``(N, 2)`` float32 pixel positions, ``(N, 3)``
float32 linear RGB.  Images are ``(H, W, 3)`` float32 linear RGB.

Weight of a view at a texel (see docs/texture.md):
``w = cos(theta)^k * (f / z / ref)^(2 p) * cos(theta) * fade(edge) * [theta < limit]``
where ``theta`` is the angle between the surface normal and the direction to the camera,
``(f / z)^2 cos(theta)`` is the image-space area of a texel up to a constant (its
footprint), and ``fade`` ramps from 0 at a silhouette / depth discontinuity / image
border to 1 at ``fade_px`` pixels away (smoothstep).

Band-split blending (the two-band variant of Burt & Adelson, "A multiresolution spline
with application to image mosaics", ACM TOG 1983, as used for texture atlases by
Metashape's "mosaic" mode and AliceVision's multi-band texturing): the low band is the
weighted mean of every view's low-passed image, the high band (image minus low-pass)
comes from the best one or two views.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Width of the 2-D maps handed to ``cv2.remap`` for compact sample lists (its maps
#: must stay below 32767 on each side).
_REMAP_COLS = 4096


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def view_weight(cos_theta: np.ndarray, z: np.ndarray, focal: float, edge_dist: np.ndarray,
                visible: np.ndarray, *, cos_power: float, footprint_power: float,
                ref_scale: float, fade_px: float, cos_limit: float) -> np.ndarray:
    """Blend weight ``(N,)`` float32 of one view (formula in the module docstring)."""
    c = np.clip(cos_theta, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(z > 0, (focal / z) / ref_scale, 0.0)
    w = np.power(c, cos_power + 1.0) * np.power(scale, 2.0 * footprint_power)
    w *= smoothstep(edge_dist / max(fade_px, 1e-6))
    ok = visible & (cos_theta > cos_limit)
    return np.where(ok, w, 0.0).astype(np.float32)


def sample(img: np.ndarray, px: np.ndarray, cubic: bool = False) -> np.ndarray:
    """Bilinear (or, with ``cubic``, bicubic: OpenCV's a = -0.75 kernel) samples of
    ``img (H, W, C)`` at ``px (N, 2)`` (x, y pixel-centre coords).

    Out-of-image positions replicate the border (callers zero their weights).
    """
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


def colour_correct(rgb: np.ndarray, M: np.ndarray, offset: bool = True) -> np.ndarray:
    """``(N, 3)`` linear camera RGB -> common linear RGB, ``M[:, :3] @ rgb + M[:, 3]``.

    ``offset=False`` applies only the linear part (for band-pass differences)."""
    M = np.asarray(M, dtype=np.float32)
    if M.shape != (3, 4) or rgb.ndim != 2 or rgb.shape[1] != 3:
        raise ValueError(f"colour_correct: expected rgb (N, 3) and M (3, 4), got {rgb.shape} and {M.shape}")
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    out = np.empty_like(rgb, dtype=np.float32)
    for i in range(3):  # per output channel (a (N,3)@(3,3) matmul is slow in numpy)
        out[:, i] = M[i, 0] * r + M[i, 1] * g + M[i, 2] * b + (M[i, 3] if offset else 0)
    return out


def lowpass_pyramid(img: np.ndarray, level: int) -> np.ndarray:
    """Gaussian pyramid level ``level`` (each level a 5-tap binomial blur + 2x decimation,
    Burt & Adelson 1983); sample it at ``px / 2**level``: ``cv2.pyrDown`` blurs and keeps
    the even pixels, so level pixel ``i`` is centred on full-resolution pixel ``2**level i``."""
    out = img
    for _ in range(level):
        out = cv2.pyrDown(out)
    return out


def to_level(px: np.ndarray, level: int) -> np.ndarray:
    """Full-resolution pixel positions -> positions in pyramid level ``level`` (see
    :func:`lowpass_pyramid`)."""
    return px * np.float32(0.5 ** level)


def top_k(weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(N, k)`` and weights ``(N, k)`` of the ``k`` largest of ``(N, V)``, best
    first (ties broken by the lower view index)."""
    V = weights.shape[1]
    k = min(k, V)
    # stable ordering: sort by (-w, view) via argsort of a stable sort on -w
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    return order.astype(np.int16), np.take_along_axis(weights, order, axis=1)


def fill_nearest(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Dense ``(H, W, C)`` image: copy each unknown pixel from its nearest known one
    (so later bilinear filtering never mixes in undefined values)."""
    if known.all() or not known.any():
        return values
    _, labels = cv2.distanceTransformWithLabels((~known).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    flat_known = np.flatnonzero(known)
    lab = labels.reshape(-1)
    lab2flat = np.zeros(int(lab.max()) + 1, dtype=np.int64)
    lab2flat[lab[flat_known]] = flat_known
    src = lab2flat[lab]
    H, W = known.shape
    return values.reshape(H * W, -1)[src].reshape(values.shape)
