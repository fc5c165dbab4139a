"""The per-frame texturing: the texel maps and their layout, the frame's images read
ahead (:func:`frame_views`), and :func:`texture_frame` (geometry grid, per-view weights,
low band, full-resolution compose).  Method: docs/texture.md."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.camera import project32
from capture_pipeline.geometry.mesh import vertex_normals
from capture_pipeline.geometry.texel_map import TexelMap, get_texel_map, interpolate
from capture_pipeline.geometry.visibility import camera_maps
from capture_pipeline.imaging.fill import fill_nearest
from capture_pipeline.imaging.pyramid import lowpass_pyramid
from capture_pipeline.schemas.rig import RigCamera

if TYPE_CHECKING:
    from stages.texture import Config


@dataclass
class FrameTexture:
    """One frame's texture: dense full-resolution planes and geometry-grid statistics."""

    planes: np.ndarray       # (4, R, R) float16: common linear R, G, B and coverage
    geo: TexelMap            # the geometry-grid map the stats live on
    view_count: np.ndarray   # (Ng,) uint8
    weight_sum: np.ndarray   # (Ng,) float32
    dominant: np.ndarray     # (Ng,) int16, -1 = unseen
    coverage_g: np.ndarray   # (Ng,) float32 coverage on the geometry grid
    timings: dict


#: The automatic geometry grid: half the texture, at most this.  Measured on the GT test
#: (512 texture, 12 cameras): grid 256 gave 42.2-42.4 dB, 512 (= texture) 41.8-41.9 dB,
#: 128 40.5 dB; on the peer bench (1024): 512 gave 44.71 dB, 1024 44.78 dB at 0.7x the
#: time.  Above 2K the grid stays at 1024 (8 full texels per grid texel at 8K).
AUTO_GEOMETRY_MAX = 1024


def geometry_grid(cfg: "Config") -> int:
    """The geometry grid's resolution for ``cfg`` (``geometry_resolution``; 0 = auto: half
    the texture, or the texture itself with ``band_level`` 0, at most
    :data:`AUTO_GEOMETRY_MAX`)."""
    R = cfg.resolution
    if cfg.geometry_resolution:
        return min(R, cfg.geometry_resolution)
    if cfg.band_level == 0:  # no band split: every colour comes from the grid itself
        return min(AUTO_GEOMETRY_MAX, R)
    return min(AUTO_GEOMETRY_MAX, R // 2)


def texel_maps(uvs, face_uvs, cfg: "Config", memo=None) -> tuple[TexelMap, TexelMap]:
    """The full-resolution map and the geometry-grid map (memoised per layout in the
    process and, given ``memo``, the stage's ``inputs.memo``, shared through it)."""
    R = cfg.resolution
    G = geometry_grid(cfg)
    tm = get_texel_map(uvs, face_uvs, R, cfg.gutter, memo=memo)
    if G == R:
        return tm, tm
    # enough coarse gutter to cover the fine gutter plus the bilinear footprint
    g_gut = int(math.ceil(cfg.gutter * G / R)) + 2
    return tm, get_texel_map(uvs, face_uvs, G, g_gut, memo=memo)


class Layout:
    """Per texel-map pair (memoised): the full grid's inside texels (a dense ``(R, R)``
    uint8 mask), its gutter texels with the flat index of the inside texel they copy."""

    def __init__(self, tm: TexelMap, gm: TexelMap):
        inside = np.asarray(tm.inside)
        texel = np.asarray(tm.texel)
        R = tm.resolution
        self.inside = np.zeros(R * R, dtype=np.uint8)
        self.inside[texel] = inside
        self.inside = self.inside.reshape(R, R)
        gut = np.flatnonzero(~inside)
        self.gut_texel = np.ascontiguousarray(texel[gut], dtype=np.int32)
        self.gut_src = np.ascontiguousarray(texel[np.asarray(tm.src)[gut]], dtype=np.int32)


_LAYOUT: dict = {}


def layout_for(tm: TexelMap, gm: TexelMap) -> Layout:
    key = (tm.digest, gm.digest)
    if key not in _LAYOUT:
        _LAYOUT.clear()
        _LAYOUT[key] = Layout(tm, gm)
    return _LAYOUT[key]


class FrameViews:
    """The frame's camera images, read and low-passed on ``workers`` threads from the
    start of the frame (decoding overlaps the visibility pass): ``stack (V, H, W, 3)``
    holds every image as read (uint8/uint16 codes or float32 linear; one allocation,
    filled in place; channels in B, G, R order with ``bgr``) and ``lows[v]`` its linear
    Gaussian level ``level`` (None at level 0)."""

    def __init__(self, cams: list[RigCamera], read, decode_table, level: int, workers: int = 2,
                 rois: list | None = None, read_into: bool = False, bgr: bool = False):
        import threading
        from concurrent.futures import ThreadPoolExecutor

        self.cams, self.read, self.level, self.bgr = cams, read, level, bgr
        self.rois, self.read_into = rois, read_into
        self.decode_table = decode_table
        self.lut = np.zeros(0, np.float32)  # set with the first image's dtype
        self.stack = None
        self.lows: list = [None] * len(cams)
        self.present = [False] * len(cams)
        self.busy_s = 0.0  # summed over the reading threads
        self._lock = threading.Lock()
        self._tls = threading.local()  # per reader thread: reused buffers
        self._pool = ThreadPoolExecutor(max_workers=workers)
        self.futures = [self._pool.submit(self._load, v) for v in range(len(cams))]

    def linear(self, img: np.ndarray) -> np.ndarray:
        if img.dtype == np.float32:
            return img
        if img.dtype == np.uint8:
            return cv2.LUT(img, self.lut)
        return self.lut[img]

    def _load(self, v: int) -> None:
        t0 = time.perf_counter()
        try:
            self._load_one(v)
        finally:
            with self._lock:
                self.busy_s += time.perf_counter() - t0

    def _load_one(self, v: int) -> None:
        cam = self.cams[v]
        with self._lock:
            slot = self.stack[v] if self.stack is not None and self.read_into else None
        img = self.read(cam.id, out=slot) if slot is not None else self.read(cam.id)
        if img is None:
            return
        if img is not slot:  # not decoded in place: check it and copy it in
            self._store(v, np.asarray(img))
        if self.level > 0:
            self._level(v, self.stack[v])
        self.present[v] = True

    def _store(self, v: int, img: np.ndarray) -> None:
        cam = self.cams[v]
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        img = img[:, :, :3]
        if img.dtype not in (np.uint8, np.uint16):
            img = img.astype(np.float32, copy=False)
        with self._lock:
            if self.stack is None:
                if img.dtype != np.float32:
                    if self.decode_table is None:
                        raise InputError(f"camera {cam.id}: {img.dtype} frame but no decoding "
                                         "table for the capture's transfer function")
                    self.lut = np.ascontiguousarray(self.decode_table(img.dtype), dtype=np.float32)
                self.stack = np.empty((len(self.cams),) + img.shape, dtype=img.dtype)
            if img.shape != self.stack.shape[1:] or img.dtype != self.stack.dtype:
                raise InputError(f"camera {cam.id}: frame is {img.shape[1]}x{img.shape[0]} "
                                 f"{img.dtype}, the other cameras' {self.stack.shape[2]}x"
                                 f"{self.stack.shape[1]} {self.stack.dtype}")
        self.stack[v] = img

    def _level(self, v: int, img: np.ndarray) -> None:
        """``lows[v]``: the linear Gaussian level of the view's image (inside its ROI)."""
        H, W = img.shape[:2]
        x0, y0, x1, y1 = self.rois[v] if self.rois is not None else (0, 0, W, H)
        crop = img[y0:y1, x0:x1]
        if img.dtype == np.uint8:
            # linear light in 16 bits (cv2.LUT 8U -> 16U; quantisation 8e-6) halves the
            # bytes the pyramid reads; its first levels run on integers.  Into this
            # thread's buffer: a fresh 36 MB array per view costs its page faults again
            n = crop.shape[0] * crop.shape[1] * 3
            buf = getattr(self._tls, "lut16", None)
            if buf is None or buf.size < n:
                buf = self._tls.lut16 = np.empty(n, np.uint16)
            lin = cv2.LUT(crop, self._lut16(), dst=buf[:n].reshape(crop.shape))
            part = lowpass_pyramid(lin, self.level).astype(np.float32)
            part *= np.float32(1.0 / 65535.0)
        else:
            part = lowpass_pyramid(np.ascontiguousarray(self.linear(crop)), self.level)
        if (x0, y0, x1, y1) == (0, 0, W, H):
            self.lows[v] = part
        else:  # the level of the whole frame, computed (and valid) inside the ROI only
            h, w = H, W
            for _ in range(self.level):
                h, w = (h + 1) // 2, (w + 1) // 2
            low = np.zeros((h, w, 3), np.float32)
            r, c = y0 >> self.level, x0 >> self.level
            low[r:r + part.shape[0], c:c + part.shape[1]] = part
            self.lows[v] = low

    def _lut16(self) -> np.ndarray:
        if getattr(self, "_l16", None) is None:
            self._l16 = np.clip(np.rint(self.lut[:256].astype(np.float64) * 65535.0), 0, 65535).astype(np.uint16)
        return self._l16

    def wait(self, v: int) -> None:
        self.futures[v].result()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


#: Full-resolution pixels around the mesh's projected bounding box where a frame's
#: Gaussian level is computed: the pyramid's border rows (about 3 x 2^level pixels)
#: and the gutter's extrapolated geometry stay well inside it.
ROI_MARGIN_PX = 64


def _roi(vertices: np.ndarray, cam: RigCamera, level: int) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the part of the camera's frame the mesh can project to
    (its vertices' bounding box, distortion included, plus :data:`ROI_MARGIN_PX`; the
    whole frame when a vertex is behind the camera or far outside the view),
    ``x0``/``y0`` on multiples of ``2**level`` so the level's pixels line up."""
    W, H = cam.size
    xy, z = project32(np.asarray(vertices, np.float64), cam.K, cam.dist, cam.R, cam.t, cam.size)
    if not (np.isfinite(xy).all() and (z > 0).all()):
        return 0, 0, W, H  # part of the mesh far outside the view or behind it: no box
    lo = np.floor(xy.min(axis=0)) - ROI_MARGIN_PX
    hi = np.ceil(xy.max(axis=0)) + ROI_MARGIN_PX
    a = 1 << level
    x0 = int(min(max(lo[0], 0), W)) // a * a
    y0 = int(min(max(lo[1], 0), H)) // a * a
    x1, y1 = int(min(max(hi[0], 0), W)), int(min(max(hi[1], 0), H))
    if x1 - x0 < a or y1 - y0 < a:
        return 0, 0, W, H
    return x0, y0, x1, y1


def frame_views(vertices: np.ndarray, cams: list[RigCamera], read, cfg: "Config",
                decode_table=None, bgr: bool = False, read_into: bool = False) -> FrameViews:
    """Start reading one frame's images on two threads, for :func:`texture_frame`.

    ``vertices (V, 3)`` mm (the frame's mesh, which bounds the part of each image whose
    Gaussian level is made); ``cams`` the cameras to use; ``read(cam_id)`` -> the
    camera's frame, ``(H, W, 3)`` float32 linear RGB or the file's uint8/uint16 codes
    (then ``decode_table(dtype)`` gives the table decoding them to linear), or None when
    that camera's frame is missing; with ``bgr`` the images' channels are in OpenCV's
    B, G, R order (the colour matrices are permuted to match); with ``read_into``
    ``read(cam_id, out=slot)`` may decode into ``slot``, the image's ``(H, W, 3)`` place
    in the frame stack (returning it; any other array is copied in).
    """
    L = cfg.band_level
    return FrameViews(cams, read, decode_table, L, rois=[_roi(vertices, c, L) for c in cams],
                      read_into=read_into, bgr=bgr)



@dataclass(frozen=True)
class FrameMesh:
    """One frame's mesh in the template's UV layout."""

    vertices: np.ndarray  # (V, 3) mm
    faces: np.ndarray     # (F, 3) vertex indices
    uvs: np.ndarray       # (T, 2) packed UVs in [0, 1]^2
    face_uvs: np.ndarray  # (F, 3) indices into uvs


@dataclass
class _ViewWeights:
    """Per view, on the geometry grid's dense ``GG = G * G`` texels."""

    weight: np.ndarray  # (V, GG) float32, 0 = unseen
    px: np.ndarray      # (V, GG, 2) float32 full-resolution pixel position
    trust: np.ndarray   # (GG,) float32 summed cos x fade of the seeing views (coverage)


@dataclass
class _LowBand:
    """The low band's weighted sums on the geometry grid and each view's samples."""

    num: np.ndarray      # (GG, 3) float32 sum of weight x colour
    den: np.ndarray      # (GG,) float32 sum of weights
    samples: np.ndarray  # (V, G, G, 3) float32 each view's level sample (V, 1, 1, 3 unused)


def texture_frame(mesh: FrameMesh, views: FrameViews, cfg: "Config", memo=None) -> FrameTexture:
    """Texture one frame from its mesh and its images (``views``, from :func:`frame_views`,
    reading already; closed here).  The steps, each timed into ``FrameTexture.timings``:
    the texel maps (``memo``: the stage's ``inputs.memo``), positions and normals on the geometry
    grid, a weight and pixel position per view and grid texel (visibility), the low band
    (as each view's images arrive), the views that disagree with the others down-weighted
    (:func:`stages.texture.kernels.reject_outliers`), the best views per texel, then every
    full-resolution texel in one compose pass (sampling)."""
    from stages.texture.compose import copy_gutter
    from stages.texture.kernels import top_views

    timings = {"visibility": 0.0, "decode": 0.0, "sampling": 0.0, "blending": 0.0}
    try:
        t0 = time.perf_counter()
        tm, gm = texel_maps(mesh.uvs, mesh.face_uvs, cfg, memo)
        lay = layout_for(tm, gm)
        timings["texel_map"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        verts, faces, P, Nrm = _surface(mesh, gm)
        gtexel = np.ascontiguousarray(gm.texel, dtype=np.int32)
        vw = _weigh_views(verts, faces, P, Nrm, gtexel, views.cams, cfg, gm.resolution)
        timings["visibility"] += time.perf_counter() - t0

        V = len(views.cams)
        K = min(cfg.detail_views, V) if cfg.band_level > 0 else 0
        colour = _colour_matrices(views.cams, views.bgr)
        low = _low_band(views, vw, colour, cfg, K, gm.resolution, timings)

        t0 = time.perf_counter()
        if K > 0 and cfg.outlier_rel > 0:  # views that disagree lose their weight, both bands
            from stages.texture.kernels import reject_outliers

            GG = gm.resolution ** 2
            reject_outliers(vw.weight, low.samples.reshape(V, GG, 3), colour, cfg.outlier_rel,
                            cfg.outlier_floor, low.num, low.den)
        topi, _, count_d, wsum_d = top_views(vw.weight, max(K, 1))
        dominant = topi[0][gtexel]
        view_count, weight_sum = count_d[gtexel], wsum_d[gtexel]
        topi = topi[:K]
        timings["blending"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        low_d, cover_d = _fill_low_band(low, vw.trust, cfg, gm.resolution)
        cover_g = cover_d[gtexel]
        timings["blending"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        planes = _compose(lay, tm.resolution, low_d, cover_d, topi, vw, views, low.samples, colour,
                          cfg, timings)
        copy_gutter(lay.gut_texel, lay.gut_src, tm.resolution, planes)
        timings["sampling"] += time.perf_counter() - t0
    finally:
        views.close()
    timings["decode_threads"] = views.busy_s
    return FrameTexture(planes, gm, view_count, weight_sum, dominant, cover_g, timings)


def _surface(mesh: FrameMesh, gm: TexelMap):
    """``verts (V, 3)`` float32, ``faces (F, 3)`` int64 and, per geometry-grid texel of
    ``gm``, its surface position ``P (Ng, 3)`` mm and unit normal ``Nrm (Ng, 3)``
    (area-weighted vertex normals interpolated)."""
    verts = np.asarray(mesh.vertices, dtype=np.float32)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    P = interpolate(gm, verts, faces)
    Nrm = interpolate(gm, vertex_normals(verts, faces), faces, normalise=True)
    return verts, faces, P, Nrm


def _weigh_views(verts, faces, P, Nrm, gtexel, cams: list[RigCamera], cfg: "Config",
                 G: int) -> _ViewWeights:
    """Per camera a z-buffer and edge-distance map of the mesh, then the depth test,
    weight and pixel position of every geometry texel in that view (dense ``G x G``
    maps; texels outside the islands stay 0)."""
    from stages.texture.kernels import view_pass

    V, GG = len(cams), G * G
    centroid = verts.mean(axis=0)
    # footprint reference: the median camera's focal / distance, so weights are O(1)
    ref = float(np.median([c.focal / np.linalg.norm(c.center - centroid) for c in cams]))
    cos_limit = math.cos(math.radians(cfg.grazing_limit_deg))
    vw = _ViewWeights(np.zeros((V, GG), dtype=np.float32), np.zeros((V, GG, 2), dtype=np.float32),
                      np.zeros(GG, dtype=np.float32))
    for v, cam in enumerate(cams):
        maps = camera_maps(verts, faces, cam, cfg.depth_scale, cfg.discontinuity_rel)
        view_pass(P, Nrm, gtexel, cam, maps, eps_rel=cfg.depth_eps_rel, cos_limit=cos_limit,
                  cos_power=cfg.cos_power, footprint_power=cfg.footprint_power,
                  ref_scale=ref, fade_px=cfg.fade_px, w_out=vw.weight[v], px_out=vw.px[v],
                  trust=vw.trust)
    return vw


def _colour_matrices(cams: list[RigCamera], bgr: bool) -> np.ndarray:
    """``(V, 3, 4)`` float32 camera -> common RGB; for B, G, R images the input columns
    are swapped."""
    colour = np.stack([c.colour for c in cams]).astype(np.float32)
    if bgr:
        colour = np.ascontiguousarray(colour[:, :, [2, 1, 0, 3]])
    return colour


def _low_band(views: FrameViews, vw: _ViewWeights, colour: np.ndarray, cfg: "Config", K: int,
              G: int, timings: dict) -> _LowBand:
    """Every view's level-``band_level`` image sampled at the geometry texels it sees, as
    the view's images arrive (summed into the low band, and kept per view for the high
    band's subtraction when ``K`` > 0); at level 0 the full images as read (decoded per
    tap), a plain weighted average."""
    from stages.texture.compose import low_band

    L, V, GG = cfg.band_level, len(views.cams), G * G
    low = _LowBand(np.zeros((GG, 3), dtype=np.float32), np.zeros(GG, dtype=np.float32),
                   np.zeros((V, G, G, 3) if K > 0 else (V, 1, 1, 3), dtype=np.float32))
    for v, cam in enumerate(views.cams):
        t0 = time.perf_counter()
        views.wait(v)
        timings["decode"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        if not views.present[v]:
            if (vw.weight[v] > 0).any():
                raise InputError(f"camera {cam.id}: frame missing although weights were computed")
            continue
        img = views.lows[v] if L > 0 else views.stack[v]
        low_band(vw.weight[v], vw.px[v], img, views.lut if L == 0 else np.zeros(0, np.float32),
                 colour[v], L, cfg.cubic and L == 0, low.num, low.den,
                 samples=low.samples[v].reshape(GG, 3) if K > 0 else None)
        views.lows[v] = None  # sampled: the level image is no longer needed
        timings["sampling"] += time.perf_counter() - t0
    return low


def _fill_low_band(low: _LowBand, trust: np.ndarray, cfg: "Config", G: int):
    """The low band's weighted mean ``(G, G, 3)``, unobserved texels filled from the
    nearest observed one, and the coverage ``(GG,)`` on the geometry grid."""
    seen = low.den > 0
    low_d = low.num / np.where(seen, low.den, np.float32(1))[:, None]  # num is 0 where unseen
    cover_d = np.clip(trust / cfg.trusted_weight, 0, 1).astype(np.float32)
    low_d = fill_nearest(low_d.reshape(G, G, 3), seen.reshape(G, G))
    return low_d, cover_d


def _compose(lay: Layout, R: int, low_d, cover_d, topi, vw: _ViewWeights, views: FrameViews,
             lowg, colour, cfg: "Config", timings: dict) -> np.ndarray:
    """The ``(4, R, R)`` float16 planes (the EXR's half floats, made once): at every
    island texel the low band upsampled from the geometry grid plus the high band of the
    ``topi`` best views, in one pass."""
    from stages.texture.compose import compose

    V, G = len(views.cams), low_d.shape[0]
    planes = np.zeros((4, R, R), dtype=np.float16)
    stack = views.stack if views.stack is not None else np.zeros((V, 1, 1, 3), np.float32)
    t1 = time.perf_counter()
    compose(lay.inside, low_d, cover_d.reshape(G, G), topi, vw.px.reshape(V, G, G, 2),
            vw.weight.reshape(V, G, G), stack, views.lut, lowg, colour, cfg.cubic,
            cfg.detail_power, planes, cfg.detail_min_ratio)
    timings["compose"] = time.perf_counter() - t1  # (part of sampling)
    return planes
