"""Compiled per-texel kernels of the texture stage (numba): the full-resolution compose.

The texture of one frame is computed on two grids (docs/texture.md): view weights,
pixel positions and the low band on a *geometry* grid ``G x G``, and the final texture
on the *full* grid ``R x R`` (``R = G * s``, ``s >= 1``).  :func:`compose` makes every
full-resolution texel in one pass, texel-major, from arrays that are all in memory:

* ``texel (N,) int32``: flat full-grid index of each inside texel (row-major, row 0 top);
* ``glut (G*G,) int32``: geometry-grid flat index -> compact geometry texel (-1 none);
* ``low (G, G, 3) float32``: the low band (weighted mean of every view's Gaussian level
  ``L``), unobserved texels already filled; ``cover (G, G) float32`` coverage;
* ``topi (K, Ng) int16``: the ``K`` best views of each geometry texel, best first,
  -1 past the last seeing view;
* ``pxd (V, G, G, 2) float32`` each view's full-resolution pixel position of every
  geometry texel and ``wd (V, G, G) float32`` its weight (0: not seen);
* ``images (V, H, W, 3)`` uint8 or uint16 encoded camera frames and ``lut`` the
  transfer function's decoding table (float32, linear), ``lowg (V, G, G, 3) float32``
  each view's linear Gaussian level ``L`` sampled at the geometry texels it sees (what
  :func:`low_band` samples for the low band, kept per view);
* ``colour (V, 3, 4) float32`` the per-camera colour matrices (only the linear part acts
  on the band-pass).

Per full texel at geometry position ``(gx, gy) = ((c + .5) / s - .5, (r + .5) / s - .5)``
(coverage bilinear, but 0 where the nearest geometry texel's is: a texel is unobserved
exactly where the per-texel view count, taken at the nearest geometry texel, is 0):
``rgb = bilinear(low) + sum_k w_k M_k (cubic(image_k, p_k) - l_k) / sum_k w_k`` over the
``K`` best views of the nearest geometry texel, where ``w_k`` is bilinear in that view's
weights and ``p_k``, ``l_k`` are its positions and level-``L`` samples averaged over the
geometry corners the view sees (so a view's edge never drags a position off the image):
the band each view contributes is its image minus the same low band the geometry grid
blends, interpolated the same way.  Bilinear and cubic samples are
:func:`capture_pipeline.imaging.sampling.bilinear3` / :func:`~capture_pipeline.imaging.sampling.cubic3`
(Keys' cubic convolution, ``a = -0.75``: OpenCV's INTER_CUBIC), inlined, border
replicated; the taps are decoded through ``lut`` before interpolation (linear
light).  Every texel is written by exactly one loop iteration, so results do not depend
on the thread count.
"""

from __future__ import annotations

import numpy as np
from numba import types
from numba.extending import overload

from capture_pipeline.imaging.half import half_bits
from capture_pipeline.imaging.sampling import bilinear3, clampi, cubic3
from capture_pipeline.jit import njit, prange

#: Texels per side of the square tiles the compose kernel walks (cache blocking).
_TILE = 32


def _put(out, ch, r, c, value):  # out[ch, r, c] = value (its half bits for uint16 out)
    raise NotImplementedError


@overload(_put, inline="always")
def _put_impl(out, ch, r, c, value):
    if isinstance(out.dtype, types.Integer):
        def put_half(out, ch, r, c, value):
            out[ch, r, c] = half_bits(value)
        return put_half

    def put(out, ch, r, c, value):
        out[ch, r, c] = value
    return put


@njit(cache=True, parallel=True)
def _compose(inside, G, low, cover, topi, pxd, wd, images, lut, lowg,
             colour, cubic, detail_power, min_ratio, out):
    R = inside.shape[0]
    K = topi.shape[0]
    s = np.float32(G) / np.float32(R)
    half = np.float32(0.5)
    one = np.float32(1)
    zero = np.float32(0)
    use_power = detail_power != one  # (decided once: in the loop LLVM called powf anyway)
    # square tiles of texels: a tile's footprint in each view stays in the caches
    nt = (R + _TILE - 1) // _TILE
    # loop 1 (parallel): tiles; loops 2-3: the tile's rows and columns of full-grid texels
    for tile in prange(nt * nt):
      r0 = (tile // nt) * _TILE
      c0 = (tile % nt) * _TILE
      wk = np.empty(max(K, 1), dtype=np.float32)  # the K views' weights at one texel
      for r in range(r0, min(R, r0 + _TILE)):
        gy = (np.float32(r) + half) * s - half
        y0 = np.floor(gy)
        fy = np.float32(gy - y0)
        ya, yb = clampi(int(y0), G), clampi(int(y0) + 1, G)
        gyn = clampi(int(np.rint(gy)), G)
        grow = gyn * G
        for c in range(c0, min(R, c0 + _TILE)):
            if not inside[r, c]:
                continue
            # the texel's geometry-grid position: low band and coverage bilinear there
            gx = (np.float32(c) + half) * s - half
            b0, b1, b2 = bilinear3(low, lut, gx, gy)
            x0 = np.floor(gx)
            fx = np.float32(gx - x0)
            xa, xb = clampi(int(x0), G), clampi(int(x0) + 1, G)
            w00 = (one - fx) * (one - fy)
            w01 = fx * (one - fy)
            w10 = (one - fx) * fy
            w11 = fx * fy
            cov = (cover[ya, xa] * w00 + cover[ya, xb] * w01 + cover[yb, xa] * w10
                   + cover[yb, xb] * w11)
            gxn = clampi(int(np.rint(gx)), G)
            g = grow + gxn
            if cover[gyn, gxn] == zero:
                cov = zero  # the nearest grid texel is unseen: so is this texel
            hn0 = zero
            hn1 = zero
            hn2 = zero
            hd = zero
            wmax = zero
            nk = 0
            # loop 4: the nearest geometry texel's K best views, their weights bilinear here
            for k in range(K):
                vs = topi[k, g]
                if vs < 0:
                    break
                v = np.uintp(vs)
                w = (wd[v, ya, xa] * w00 + wd[v, ya, xb] * w01 + wd[v, yb, xa] * w10
                     + wd[v, yb, xb] * w11)
                wk[k] = w
                nk += 1
                wmax = max(wmax, w)
            wmin = max(wmax * min_ratio, np.float32(1e-30))
            # loop 5: each kept view's band-pass sample (image minus its own low band),
            # colour-corrected and weighted into the high band
            for k in range(nk):
                w = wk[k]
                if w < wmin:
                    continue
                v = np.uintp(topi[k, g])
                a00 = wd[v, ya, xa]
                a01 = wd[v, ya, xb]
                a10 = wd[v, yb, xa]
                a11 = wd[v, yb, xb]
                # position and low band: bilinear over the corners this view sees
                sw = zero
                px = zero
                py = zero
                l0 = zero
                l1 = zero
                l2 = zero
                if a00 > zero:
                    sw += w00
                    px += w00 * pxd[v, ya, xa, 0]
                    py += w00 * pxd[v, ya, xa, 1]
                    l0 += w00 * lowg[v, ya, xa, 0]
                    l1 += w00 * lowg[v, ya, xa, 1]
                    l2 += w00 * lowg[v, ya, xa, 2]
                if a01 > zero:
                    sw += w01
                    px += w01 * pxd[v, ya, xb, 0]
                    py += w01 * pxd[v, ya, xb, 1]
                    l0 += w01 * lowg[v, ya, xb, 0]
                    l1 += w01 * lowg[v, ya, xb, 1]
                    l2 += w01 * lowg[v, ya, xb, 2]
                if a10 > zero:
                    sw += w10
                    px += w10 * pxd[v, yb, xa, 0]
                    py += w10 * pxd[v, yb, xa, 1]
                    l0 += w10 * lowg[v, yb, xa, 0]
                    l1 += w10 * lowg[v, yb, xa, 1]
                    l2 += w10 * lowg[v, yb, xa, 2]
                if a11 > zero:
                    sw += w11
                    px += w11 * pxd[v, yb, xb, 0]
                    py += w11 * pxd[v, yb, xb, 1]
                    l0 += w11 * lowg[v, yb, xb, 0]
                    l1 += w11 * lowg[v, yb, xb, 1]
                    l2 += w11 * lowg[v, yb, xb, 2]
                if sw != one:  # a corner unseen: renormalise (one reciprocal, not five divisions)
                    isw = one / sw
                    px *= isw
                    py *= isw
                    l0 *= isw
                    l1 *= isw
                    l2 *= isw
                if use_power:
                    w = w ** detail_power
                if cubic:
                    s0, s1, s2 = cubic3(images[v], lut, px, py)
                else:
                    s0, s1, s2 = bilinear3(images[v], lut, px, py)
                d0 = s0 - l0
                d1 = s1 - l1
                d2 = s2 - l2
                hn0 += w * (colour[v, 0, 0] * d0 + colour[v, 0, 1] * d1 + colour[v, 0, 2] * d2)
                hn1 += w * (colour[v, 1, 0] * d0 + colour[v, 1, 1] * d1 + colour[v, 1, 2] * d2)
                hn2 += w * (colour[v, 2, 0] * d0 + colour[v, 2, 1] * d1 + colour[v, 2, 2] * d2)
                hd += w
            if hd > zero:
                ihd = one / hd
                b0 += hn0 * ihd
                b1 += hn1 * ihd
                b2 += hn2 * ihd
            _put(out, 0, r, c, b0)
            _put(out, 1, r, c, b1)
            _put(out, 2, r, c, b2)
            _put(out, 3, r, c, cov)


@njit(cache=True, parallel=True)
def _low_band(wd, pxd, img, lut, M, level_scale, cubic, lnum, lden, keep, lsamp):
    # one view: per geometry texel it sees (wd (N,) > 0), its Gaussian level ``img`` sampled at
    # the texel's pixel pxd (N, 2) scaled to the level, colour-corrected by M (3, 4) and added
    # with weight w to the sums lnum (N, 3) / lden (N,); with ``keep`` the raw sample goes to lsamp
    for i in prange(wd.shape[0]):
        w = wd[i]
        if not w > 0:
            continue
        x = pxd[i, 0] * level_scale
        y = pxd[i, 1] * level_scale
        if cubic:
            r, g, b = cubic3(img, lut, x, y)
        else:
            r, g, b = bilinear3(img, lut, x, y)
        if keep:
            lsamp[i, 0] = r
            lsamp[i, 1] = g
            lsamp[i, 2] = b
        for ch in range(3):
            lnum[i, ch] += w * (M[ch, 0] * r + M[ch, 1] * g + M[ch, 2] * b + M[ch, 3])
        lden[i] += w


@njit(cache=True, parallel=True)
def _copy_gutter(texel, src_texel, R, out):
    # gutter texels (flat index texel[t]) take the planes out (C, R, R) of their source texel
    n = texel.size
    for t in prange(n):
        d = texel[t]
        s_ = src_texel[t]
        if d != s_:
            dr, dc = d // R, d % R
            sr, sc = s_ // R, s_ % R
            for ch in range(out.shape[0]):
                out[ch, dr, dc] = out[ch, sr, sc]


def compose(inside: np.ndarray, low: np.ndarray,
            cover: np.ndarray, topi: np.ndarray, pxd: np.ndarray, wd: np.ndarray,
            images: np.ndarray, lut: np.ndarray, lowg: np.ndarray, colour: np.ndarray,
            cubic: bool, detail_power: float, out: np.ndarray,
            min_ratio: float = 0.0) -> np.ndarray:
    """Fill the planes ``out (4, R, R)`` float32, or float16 (rounded as numpy's
    ``astype(np.float16)``: the EXR's half floats without a float32 copy), (R, G, B,
    coverage) where the mask ``inside (R, R)`` (bool or uint8) is set (module
    docstring); other texels of ``out`` are left as they are.  Integer
    ``images`` are decoded through ``lut``, float32 ones are linear already."""
    R = inside.shape[0]
    G = low.shape[0]
    if inside.shape != (R, R):
        raise ValueError(f"compose: inside must be square (R, R), got {inside.shape}")
    V = images.shape[0]
    if low.shape != (G, G, 3) or cover.shape != (G, G) or topi.shape[1:] != (G * G,):
        raise ValueError(f"compose: low {low.shape}, cover {cover.shape}, topi {topi.shape} "
                         f"must be ({G}, {G}, 3), ({G}, {G}), (K, {G * G})")
    if pxd.shape != (V, G, G, 2) or wd.shape != (V, G, G) or colour.shape != (V, 3, 4):
        raise ValueError(f"compose: pxd {pxd.shape}, wd {wd.shape}, colour {colour.shape} "
                         f"must be ({V}, {G}, {G}, 2), ({V}, {G}, {G}), ({V}, 3, 4)")
    if images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"compose: images must be (V, H, W, 3), got {images.shape}")
    K = topi.shape[0]
    if K > 0 and lowg.shape != (V, G, G, 3):
        raise ValueError(f"compose: lowg must be ({V}, {G}, {G}, 3), got {lowg.shape}")
    if K == 0:
        lowg = np.zeros((V, 1, 1, 3), np.float32)  # no high band: never read
    need = {np.dtype(np.uint8): 256, np.dtype(np.uint16): 65536, np.dtype(np.float32): 0}
    if images.dtype not in need or lut.size < need[images.dtype]:
        raise ValueError(f"compose: images must be uint8/uint16 (with a full decoding lut) or "
                         f"float32, got {images.dtype} and a lut of {lut.size}")
    if out.shape != (4, R, R) or out.dtype not in (np.float32, np.float16):
        raise ValueError(f"compose: out must be (4, {R}, {R}) float32 or float16, got "
                         f"{out.shape} {out.dtype}")
    if lut.size == 0:
        lut = np.zeros(1, np.float32)
    _compose(np.ascontiguousarray(inside).view(np.uint8), G,
                 np.ascontiguousarray(low, np.float32), np.ascontiguousarray(cover, np.float32),
                 np.ascontiguousarray(topi, np.int16), pxd, wd, images,
                 np.ascontiguousarray(lut, np.float32), np.ascontiguousarray(lowg, np.float32),
                 np.ascontiguousarray(colour, np.float32), bool(cubic),
                 np.float32(detail_power), np.float32(min_ratio),
                 out.view(np.uint16) if out.dtype == np.float16 else out)
    return out


def low_band(wd: np.ndarray, pxd: np.ndarray, img: np.ndarray, lut: np.ndarray, colour: np.ndarray,
             level: int, cubic: bool, lnum: np.ndarray, lden: np.ndarray,
             samples: np.ndarray | None = None) -> None:
    """Add one view to the low band: where its weight ``wd (M,)`` is positive,
    ``lnum += w * (M[:, :3] @ sample(img, pxd / 2^level) + M[:, 3])`` and ``lden += w``;
    ``pxd (M, 2)`` full-resolution pixels, ``img`` the view's level-``level`` linear
    float32 image (or, at level 0, the image as read with its decoding ``lut``),
    sampled bilinearly (bicubically with ``cubic``), ``lnum (M, 3)``, ``lden (M,)``.
    ``samples (M, 3)`` float32, optional, receives the samples themselves (camera RGB)
    where ``w > 0`` (:func:`compose`'s ``lowg``)."""
    if lut.size == 0:
        lut = np.zeros(1, np.float32)
    keep = samples is not None
    if keep and (samples.shape != (wd.shape[0], 3) or samples.dtype != np.float32):
        raise ValueError(f"low_band: samples must be ({wd.shape[0]}, 3) float32, got "
                         f"{samples.shape} {samples.dtype}")
    _low_band(wd, pxd, img, np.ascontiguousarray(lut, np.float32),
              np.ascontiguousarray(colour, np.float32), np.float32(0.5 ** level), bool(cubic),
              lnum, lden, keep, samples if keep else np.zeros((1, 3), np.float32))


def copy_gutter(texel: np.ndarray, src_texel: np.ndarray, resolution: int, out: np.ndarray) -> None:
    """``out[texel[t]] = out[src_texel[t]]`` for every listed texel (gutter texels take
    their nearest inside texel's values; inside texels have ``src_texel == texel``);
    ``out (C, R, R)`` float32 or float16."""
    _copy_gutter(np.ascontiguousarray(texel, np.int32),
                 np.ascontiguousarray(src_texel, np.int32), int(resolution),
                 out.view(np.uint16) if out.dtype == np.float16 else out)
