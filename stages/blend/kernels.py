"""One frame's blend: the alpha, the multi-band blend across its edge, the composite.

Arrays (``R`` the texture's resolution, row 0 at the top):

- ``planes (C, R, R) float16`` with channel names: the texture stage's half floats, linear
  ``R G B`` and coverage ``A`` in [0, 1] (in the EXR's name order as decoded; read through
  a half -> float32 table, and copied as bits where the alpha is 1);
  :func:`texture_planes` makes them from a float32 ``(R, R, 4)`` RGBA texture;
- ``fm (R, R) float32``: the template's alpha mask, feathered (:func:`feathered_mask`);
- ``P (R, R, 3) float32``: the toned template albedo (linear RGB);
- result: planes ``(3, R, R) float16`` (the EXR's) and the alpha ``a (R, R) float32``.

Method: ``a = fm x A x e``, ``e`` the feathered indicator of ``A > 0``
(:func:`observed_feather`: the alpha reaches 0 smoothly where the coverage stops, e.g.
inside the mouth); in the log domain (skin colour is a product of albedo and light,
and a low band carried across the edge must not push a dark template texel below 0),
``D = log(T + eps) - log(P + eps)`` where ``a > 0`` (0 elsewhere: no captured colour, not
even the texture stage's nearest-colour fill, reaches the template side);
a Laplacian pyramid of ``D`` blended with the Gaussian pyramid of ``a`` (Burt & Adelson,
"A multiresolution spline with application to image mosaics", ACM TOG 2(4), 1983; the
pyramids of Burt & Adelson, IEEE Trans. Communications 1983, by ``cv2.pyrDown`` /
``cv2.pyrUp``): since the pyramids are linear,
``log B = sum_l G_l(a) L_l(log T) + (1 - G_l(a)) L_l(log P) = log P + collapse(G_l(a)
L_l(D))``, one pyramid instead of two.  The result is ``a T + (1 - a) B``: exactly ``T``
where ``a = 1`` (texels fully covered inside the mask keep the texture stage's half floats
bit for bit) and the same ``exp(log(P + eps)) - eps`` in every frame wherever the
pyramids' finite (5-tap) support of the mask does not reach (:func:`reach`), so the
template region is the same every frame.  The full-resolution level is fused into two
compiled passes (:func:`_prepare`, :func:`_compose`); every output element is written by
one iteration, so the bytes do not depend on the thread count.
"""

from __future__ import annotations

import cv2
import numpy as np

from capture_pipeline.imaging.half import float_table, half_bits
from capture_pipeline.jit import njit, prange


def auto_levels(R: int) -> int:
    """Pyramid levels for a texture of ``R`` texels: the coarsest band ~``R / 64`` texels
    wide (3 at 512, 4 at 1K, 7 at 8K), so the transition scales with the layout."""
    return int(np.clip(round(np.log2(R / 64)), 1, 8))


def _feather(m: np.ndarray, sigma: float) -> np.ndarray:
    """``min(m, clip(2 blur(m) - 1, 0, 1))``: 0 at the edge of ``m``'s support, 1 about two
    ``sigma`` inside, never above ``m``; the blur on a grid of at most 1024 texels (area
    means down, bilinear up: a feather of a few texels at 1K is smooth at 8K too)."""
    R = m.shape[0]
    if sigma <= 0:
        return m
    d = max(1, R // 1024)
    small = m if d == 1 else cv2.resize(m, (R // d, R // d), interpolation=cv2.INTER_AREA)
    b = cv2.GaussianBlur(small, (0, 0), sigma / d, borderType=cv2.BORDER_REFLECT)
    if d > 1:
        b = cv2.resize(b, (R, R), interpolation=cv2.INTER_LINEAR)
    e = np.minimum(m, np.clip(2.0 * b - 1.0, 0.0, 1.0))
    return np.ascontiguousarray(_snap(e), dtype=np.float32)


def _snap(e: np.ndarray) -> np.ndarray:
    e[e > np.float32(1.0 - 1e-4)] = 1.0
    e[e < np.float32(1e-6)] = 0.0
    return e


@njit(cache=True, parallel=True)
def _observed_blocks(cov, bits, d, out):
    """``out (R / d, R / d)``: the fraction of each ``d x d`` block's texels with coverage
    > 0 (``cov`` float32, or with ``bits`` half-float bits ``uint16``: > 0 is 1..0x7C00,
    +inf included)."""
    S = out.shape[0]
    inv = np.float32(1.0) / np.float32(d * d)
    for i in prange(S):
        for j in range(S):
            n = 0
            for y in range(i * d, i * d + d):
                for x in range(j * d, j * d + d):
                    v = cov[y, x]
                    if (v >= 1 and v <= 0x7C00) if bits else v > 0:
                        n += 1
            out[i, j] = np.float32(n) * inv


def observed_blur(coverage: np.ndarray, feather: float, out: np.ndarray | None = None) -> np.ndarray:
    """``(R, R) float32``: the observed texels' indicator (coverage > 0) blurred by a Gaussian
    of sigma ``feather x R`` texels, on a grid of at most 1024 (block fractions down,
    bilinear up, into ``out`` when given); ``coverage`` float32 or float16."""
    R = coverage.shape[0]
    d = max(1, R // 1024)
    if d == 1:
        small = (coverage > 0).astype(np.float32)
    else:
        small = np.empty((R // d, R // d), np.float32)
        half = coverage.dtype == np.float16
        _observed_blocks(coverage.view(np.uint16) if half else np.asarray(coverage, np.float32), half, d, small)
    sigma = float(feather) * R / d
    b = cv2.GaussianBlur(small, (0, 0), sigma, borderType=cv2.BORDER_REFLECT) if sigma > 0 else small
    if d == 1:
        if out is None:
            return b
        out[...] = b
        return out
    return cv2.resize(b, (R, R), dst=out, interpolation=cv2.INTER_LINEAR)


def observed_feather(coverage: np.ndarray, feather: float) -> np.ndarray:
    """``(R, R) float32``: the feathered indicator of the observed texels, ``clip(2 b - 1, 0,
    1)`` of :func:`observed_blur` where the coverage is > 0, else 0 (values within 1e-4 of 1
    set to 1): the alpha falls to 0 smoothly where the capture's coverage stops.  The
    compiled pass computes the same values in place."""
    b = observed_blur(coverage, feather)
    e = np.where(coverage > 0, np.clip(np.float32(2) * b - np.float32(1), np.float32(0), np.float32(1)),
                 np.float32(0)).astype(np.float32)
    return _snap(e)


def feathered_mask(alpha: np.ndarray, R: int, feather: float) -> np.ndarray:
    """The template's alpha ``(S', S')`` in [0, 1] at ``R``, feathered inwards:
    ``min(m, clip(2 blur(m) - 1, 0, 1))`` with a Gaussian of sigma ``feather x R`` texels
    (0 at the mask's edge, 1 about two sigmas inside; never above the mask itself), values
    within 1e-4 of 1 set to 1."""
    m = alpha.astype(np.float32)
    if m.shape[0] != R:
        interp = cv2.INTER_AREA if R < m.shape[0] else cv2.INTER_LINEAR
        m = cv2.resize(m, (R, R), interpolation=interp)
    return _feather(np.ascontiguousarray(np.clip(m, 0.0, 1.0), dtype=np.float32), float(feather) * R)


def reach(fm: np.ndarray, levels: int) -> np.ndarray:
    """``(R, R)`` bool: texels the blend of any frame can change (the support of the
    mask ``fm > 0`` through the pyramids of :func:`blend_frame`); elsewhere the result is
    the toned template exactly."""
    s = [(fm > 0).astype(np.float32)]
    for _ in range(levels):
        s.append((cv2.pyrDown(s[-1]) > 0).astype(np.float32))
    acc = s[-1]
    for lv in range(levels - 1, -1, -1):
        h, w = s[lv].shape
        up = cv2.pyrUp(acc, dstsize=(w, h))
        # the detail term at this level reaches where the weights and pyrUp(D_{l+1}) do
        acc = ((up > 0) | (s[lv] > 0)).astype(np.float32)
    return acc > 0


#: Offset (linear) under the logarithm of the blend: far below any skin or hair value
#: (8-bit sRGB code 1 is 3e-4) and keeps ``log`` finite on black texels.
LOG_EPS = 1e-4


def log_template(P: np.ndarray) -> np.ndarray:
    """``log(P + LOG_EPS)`` (float32), the template side of :func:`blend_frame`."""
    return np.log(np.maximum(P, 0.0) + np.float32(LOG_EPS)).astype(np.float32)


@njit(cache=True, parallel=True)
def _prepare(tb, ch, ft, fm, blur, logP, a, d):
    """``tb (C, R, R)`` the texture's half-float bits (channel ``ch[k]`` holds R, G, B, A
    for ``k`` = 0..3; ``ft`` their float32 values): the alpha into ``a`` and ``D`` into ``d``."""
    R = tb.shape[1]
    eps = np.float32(LOG_EPS)
    cA = ch[3]
    for i in prange(R):
        for j in range(R):
            cov = ft[tb[cA, i, j]]
            c = min(max(cov, np.float32(0)), np.float32(1))
            # observed_feather's value, in place
            e = np.float32(0)
            if cov > np.float32(0):
                e = min(max(np.float32(2) * blur[i, j] - np.float32(1), np.float32(0)), np.float32(1))
                if e > np.float32(1.0 - 1e-4):
                    e = np.float32(1)
                elif e < np.float32(1e-6):
                    e = np.float32(0)
            w = fm[i, j] * c * e
            if fm[i, j] >= np.float32(1) and c >= np.float32(1) and e >= np.float32(1):
                w = np.float32(1)
            a[i, j] = w
            for k in range(3):
                if w > np.float32(0):
                    d[i, j, k] = np.log(max(ft[tb[ch[k], i, j]], np.float32(0)) + eps) - logP[i, j, k]
                else:
                    d[i, j, k] = np.float32(0)


@njit(cache=True, parallel=True)
def _template_bits(logP, supp, out):
    """``out (3, R, R)``: the half bits of the toned template, ``exp(logP) - eps`` clipped
    at 0, outside the blend's reach ``supp`` (0 inside): what :func:`_compose`'s blend
    gives there, where ``w = 0`` and every pyramid term is 0, computed once per chunk."""
    R = logP.shape[0]
    eps = np.float32(LOG_EPS)
    for i in prange(R):
        for j in range(R):
            for k in range(3):
                v = np.float32(0)
                if not supp[i, j]:
                    v = max(np.exp(logP[i, j, k]) - eps, np.float32(0))
                out[k, i, j] = half_bits(v)


@njit(cache=True, inline="always")
def _taps(y, m):
    """pyrUp's taps along one axis for output index ``y`` of a level ``m`` wide: coarse
    indices ``(i0, i1, i2)`` and weights (``[1 6 1] / 8`` at even ``y``, ``[1 1] / 2`` at
    odd), indices clamped to ``[0, m)``."""
    y = np.int64(y)  # a prange index may be unsigned: max(i - 1, 0) would be a float
    i = y >> 1
    if y & 1:
        return i, min(i + 1, m - 1), i, np.float32(0.5), np.float32(0.5), np.float32(0)
    return max(i - 1, 0), i, min(i + 1, m - 1), np.float32(0.125), np.float32(0.75), np.float32(0.125)


@njit(cache=True, parallel=True)
def _compose(tb, ch, ft, logP, a, acc1, d0, d1, pyramid, supp, tpl, out):
    """The composite, ``out (3, R, R)`` half bits.  Inside the blend's reach ``supp`` and
    where ``w = a < 1``: ``exp(logP + up(acc1) + w (d0 - up(d1))) - eps`` blended with
    the texture, ``up`` the 2x upsampling of ``cv2.pyrUp`` (the ``[1 4 6 4 1] / 8``
    kernel on the zero-interleaved level; edges clamped, where ``cv2.pyrUp`` reflects)
    evaluated here for the texels that need it instead of two full-resolution arrays;
    ``acc1 (m, m, 3)`` the collapsed pyramid at level 1, ``d1`` its ``D``; without a
    ``pyramid`` (0 levels) both terms are 0."""
    R = tb.shape[1]
    m = acc1.shape[0]
    eps = np.float32(LOG_EPS)
    for i in prange(R):
        r0, r1, r2, u0, u1, u2 = _taps(i, m)
        for j in range(R):
            w = a[i, j]
            if not supp[i, j]:  # the toned template, the same bits every frame
                for k in range(3):
                    out[k, i, j] = tpl[k, i, j]
                continue
            if w >= np.float32(1):
                for k in range(3):
                    out[k, i, j] = tb[ch[k], i, j]  # the texture stage's half bits, as they are
                continue
            q0, q1, q2, v0, v1, v2 = _taps(j, m)
            for k in range(3):
                up_a = np.float32(0)
                up_d = np.float32(0)
                if pyramid:
                    up_a = (u0 * (v0 * acc1[r0, q0, k] + v1 * acc1[r0, q1, k] + v2 * acc1[r0, q2, k])
                            + u1 * (v0 * acc1[r1, q0, k] + v1 * acc1[r1, q1, k] + v2 * acc1[r1, q2, k])
                            + u2 * (v0 * acc1[r2, q0, k] + v1 * acc1[r2, q1, k] + v2 * acc1[r2, q2, k]))
                    if w > np.float32(0):
                        up_d = (u0 * (v0 * d1[r0, q0, k] + v1 * d1[r0, q1, k] + v2 * d1[r0, q2, k])
                                + u1 * (v0 * d1[r1, q0, k] + v1 * d1[r1, q1, k] + v2 * d1[r1, q2, k])
                                + u2 * (v0 * d1[r2, q0, k] + v1 * d1[r2, q1, k] + v2 * d1[r2, q2, k]))
                t = ft[tb[ch[k], i, j]]
                b = np.exp(logP[i, j, k] + up_a + w * (d0[i, j, k] - up_d)) - eps
                # w t + (1 - w) b: exactly b where w = 0 (0 t = 0), whatever t is
                out[k, i, j] = half_bits(max(w * t + (np.float32(1) - w) * b, np.float32(0)))


def texture_planes(tex: np.ndarray) -> tuple[np.ndarray, tuple]:
    """A float32 ``(R, R, 4)`` RGBA texture -> half planes ``(4, R, R)`` (R, G, B, A) and
    their channel order, as :class:`Blender` takes them (the texture stage writes half
    floats; the stage decodes them straight into planes)."""
    from capture_pipeline.imaging.half import to_half

    if tex.ndim != 3 or tex.shape[2] != 4:
        raise ValueError(f"texture_planes: expected (R, R, 4), got {tex.shape}")
    return to_half(np.moveaxis(tex, 2, 0)), ("R", "G", "B", "A")


class Blender:
    """:func:`blend_frame` with its work arrays kept from frame to frame (a chunk's frames
    share one resolution): fresh gigabyte arrays per 8K frame cost more in page faults than
    the arithmetic.  Made once per chunk with its template side (``fm``, ``logP``: the
    blend's reach and the toned template's bits outside it are computed once);
    ``__call__`` returns planes that the next call overwrites."""

    def __init__(self, R: int, levels: int, feather: float, fm: np.ndarray, logP: np.ndarray):
        self.R, self.levels, self.feather = R, max(0, int(levels)), float(feather)
        if fm.shape != (R, R) or logP.shape != (R, R, 3):
            raise ValueError(f"Blender: fm {fm.shape} and logP {logP.shape}, expected ({R}, {R}) and ({R}, {R}, 3)")
        self.fm = np.ascontiguousarray(fm, np.float32)
        self.logP = np.ascontiguousarray(logP, np.float32)
        self.supp = np.ascontiguousarray(reach(self.fm, self.levels))
        self.tpl = np.empty((3, R, R), np.uint16)
        _template_bits(self.logP, self.supp, self.tpl)
        self._needed_table()
        f32 = np.float32
        self.a = np.empty((R, R), f32)
        self.blur = np.empty((R, R), f32)
        self.d0 = np.empty((R, R, 3), f32)
        self.out = np.empty((3, R, R), np.float16)
        sizes = [R]
        for _ in range(self.levels):
            sizes.append((sizes[-1] + 1) // 2)
        self.sizes = sizes
        self.D = [self.d0] + [np.empty((n, n, 3), f32) for n in sizes[1:]]
        self.A = [self.a] + [np.empty((n, n), f32) for n in sizes[1:]]
        # per level 1..L-1: pyrUp of the level below, and the accumulated blend
        self.U = {lv: np.empty((sizes[lv], sizes[lv], 3), f32) for lv in range(1, self.levels)}
        self.ACC = {lv: np.empty((sizes[lv], sizes[lv], 3), f32) for lv in range(1, self.levels)}

    def _needed_table(self) -> None:
        """Which texels of the input a frame's result depends on: the coverage within the
        observed blur's reach (:func:`observed_blur`: ``4 sigma`` on its grid, plus its
        bilinear step) of the template mask ``fm > 0``, and the colour where ``fm > 0``;
        elsewhere ``w = 0`` and ``D = 0`` whatever the texture holds.  Kept as a summed
        table on the blur's grid (``d`` texels a cell) for :meth:`needed`."""
        R, fm = self.R, self.fm
        d = max(1, R // 1024)
        self._d, self._ii = d, None
        if R % d:
            return  # observed_blur's grid does not tile the texture: every chunk is needed
        S = R // d
        cells = (fm > 0).reshape(S, d, S, d).any(axis=(1, 3)).astype(np.uint8)
        rad = int(np.ceil(4.0 * self.feather * R / d)) + 3
        near = cv2.dilate(cells, np.ones((2 * rad + 1, 2 * rad + 1), np.uint8)) > 0
        self._ii = np.pad(near.astype(np.int64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))

    def needed(self, rects: np.ndarray) -> np.ndarray:
        """``(n,) bool``: which of the texture's chunks (rectangles ``(n, 4)`` ``r0, r1, x0,
        x1``, half-open) hold texels the result depends on (``exr.decode``'s ``select``:
        the rest may hold anything, e.g. another frame's values)."""
        rects = np.asarray(rects, np.int64).reshape(-1, 4)
        if self._ii is None:
            return np.ones(len(rects), bool)
        d, S = self._d, self._ii.shape[0] - 1
        a0, a1 = np.clip(rects[:, 0] // d, 0, S), np.clip(-(-rects[:, 1] // d), 0, S)
        b0, b1 = np.clip(rects[:, 2] // d, 0, S), np.clip(-(-rects[:, 3] // d), 0, S)
        ii = self._ii
        return (ii[a1, b1] - ii[a0, b1] - ii[a1, b0] + ii[a0, b0]) > 0

    def reaches(self, rects: np.ndarray) -> np.ndarray:
        """``(n,) bool``: which chunks of a grid (rectangles ``(n, 4)`` ``r0, r1, x0, x1``, as
        ``exr.chunk_rects`` lists them) the blend can change; the others hold the toned
        template's bits (:attr:`tpl`) in every frame."""
        rects = np.asarray(rects, np.int64).reshape(-1, 4)
        rs, cs = np.unique(rects[:, 0]), np.unique(rects[:, 2])
        blocks = np.logical_or.reduceat(np.logical_or.reduceat(self.supp, rs, axis=0), cs, axis=1)
        return blocks[np.searchsorted(rs, rects[:, 0]), np.searchsorted(cs, rects[:, 2])]

    def template_chunks(self, tile: int, level: int) -> dict:
        """The output EXR's chunks beyond the blend's reach (:meth:`reaches`), deflated once
        from :attr:`tpl` (``exr.encode``'s ``reuse``: their bytes are every frame's)."""
        from capture_pipeline.exchange import exr

        static = np.flatnonzero(~self.reaches(exr.chunk_rects((3, self.R, self.R), tile)))
        return exr.encode_chunks(self.tpl.view(np.float16), ("R", "G", "B"), tile, level, static)

    def __call__(self, planes: np.ndarray, names) -> tuple[np.ndarray, np.ndarray]:
        """``planes (C, R, R) float16`` the texture's channels named ``names`` (R, G, B, A
        among them, in any order: the EXR's name order A, B, G, R as decoded)."""
        R, L = self.R, self.levels
        if planes.shape[1:] != (R, R) or planes.dtype != np.float16 or not {"R", "G", "B", "A"} <= set(names):
            raise ValueError(f"Blender: texture planes {planes.shape} {planes.dtype} {list(names)}, expected "
                             f"(C, {R}, {R}) float16 with R, G, B, A")
        tb = np.ascontiguousarray(planes).view(np.uint16)
        ch = np.array([list(names).index(c) for c in "RGBA"], np.int64)
        ft = float_table()
        observed_blur(planes[ch[3]], self.feather, out=self.blur)
        fm, logP = self.fm, self.logP
        _prepare(tb, ch, ft, fm, self.blur, logP, self.a, self.d0)
        if L > 0:
            D, A = self.D, self.A
            for lv in range(L):
                cv2.pyrDown(D[lv], dst=D[lv + 1])
                cv2.pyrDown(A[lv], dst=A[lv + 1])
            acc = D[L] * A[L][:, :, None]
            for lv in range(L - 1, 0, -1):
                n = self.sizes[lv]
                up, out = self.U[lv], self.ACC[lv]
                cv2.pyrUp(D[lv + 1], dst=up, dstsize=(n, n))
                np.subtract(D[lv], up, out=up)
                np.multiply(up, A[lv][:, :, None], out=up)
                cv2.pyrUp(acc, dst=out, dstsize=(n, n))
                np.add(out, up, out=out)
                acc = out
            acc1, d1 = acc, D[1]
        else:
            acc1 = d1 = np.zeros((1, 1, 3), np.float32)
        _compose(tb, ch, ft, logP, self.a, np.ascontiguousarray(acc1), self.d0, d1, L > 0, self.supp, self.tpl,
                 self.out.view(np.uint16))
        return self.out, self.a


def blend_frame(tex: np.ndarray, fm: np.ndarray, logP: np.ndarray, levels: int, feather: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """One frame of a float32 ``(R, R, 4)`` texture (rounded to half floats first, as the
    texture stage stores it; module doc; ``logP`` = :func:`log_template` of the toned
    template): ``(planes (3, R, R) float16, a (R, R) float32)``, new arrays
    (:class:`Blender` keeps them across frames and takes the decoded planes)."""
    planes, names = texture_planes(tex)
    out, a = Blender(tex.shape[0], levels, feather, fm, logP)(planes, names)
    return out, a
