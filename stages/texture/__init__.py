"""Texture: project every camera's frame into the template's UV layout, every frame.

Inputs: the ingest artifact (frames via :class:`capture_pipeline.schemas.capture.FrameReader`),
the rig artifact (``rig.json``: K, dist, R, t, colour_matrix per camera) and a
``mesh_sequence`` (faces, packed UVs, per-chunk vertices in mm).  Per frame and chunk
of frames it writes (schema ``texture`` v1):

- ``textures/<frame:06d>.exr``: ``R x R`` linear half-float RGBA, tiled 64 x 64, ZIP;
  RGB in the rig's common linear colour space, A = coverage (0 unseen .. 1 fully
  trusted); unobserved texels carry the nearest observed colour and A = 0; texels
  outside every UV island and its gutter are 0, A = 0;
- ``previews/<frame:06d>.png``: 8-bit sRGB preview (``preview_size``), unobserved
  island texels shown magenta;
- ``stats/<start:06d>.npy``: ``(n, S, S, 3)`` float16 per frame of the chunk: view
  count, weight sum, coverage on the ``stats_size`` grid;
- ``dominant/<start:06d>.npy``: ``(n, S, S)`` int8 index (into attrs ``cameras``) of the
  camera with the largest weight, -1 where none sees the texel;
- ``flicker/<start:06d>.npy``: ``(2, S, S, 3)`` float32 sum and sum of squares over the
  chunk's frames of the texture on the ``S`` grid (for the temporal flicker QA).

Per-frame algorithm (docs/texture.md): positions and normals on a ``geometry`` texel
grid (:func:`geometry_grid`: ``geometry_resolution``, by default half the texture up to
1024), per camera a z-buffer of the mesh and a
distance-to-edge map, a depth test and a weight per texel and view
(:func:`capture_pipeline.imaging.blend.view_weight`); colours band-split: low band = weighted
mean of all views' Gaussian-pyramid level ``band_level`` on the geometry grid, high band
(full image minus that level) from the ``detail_views`` best views at full resolution.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from capture_pipeline.imaging.blend import fill_nearest, lowpass_pyramid
from capture_pipeline.engine import progress
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.geometry.projection import RigCamera, parse_rig, project, vertex_normals
from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Chunked, Input, Raw, Result, Stage, field_doc
from capture_pipeline.geometry.texel_map import TexelMap, get_texel_map, stored_digest
from capture_pipeline.thresholds import CHUNK_FRAMES
from capture_pipeline.geometry.visibility import camera_maps

VERSION = "14"  # 14: QA "fully covered" is coverage > 0.999 exactly (the half-bits compare dropped 0.99902); 13: compose without divisions, PNG frames in R, G, B order (float rounding), half-float planes from compose, previews and stats from them; 12: QA interior step summed strip by strip at every resolution; 11: previews through the 16-bit sRGB table; 10: default geometry grid = half the texture (up to 1024), alpha 0 where the nearest grid texel is unseen; 9: each view's high band minus its own low band interpolated from the geometry grid; 8: QA interior step from every (R / 1024)-th row above 1K; 7: compiled kernels (numba)


@dataclass(frozen=True)
class Config:
    """Texture stage options."""

    resolution: int = field_doc(2048, "texture width = height in texels (512..8192)")
    geometry_resolution: int = field_doc(
        0, "texel grid on which positions, visibility and weights are computed; when "
           "smaller than resolution they are interpolated bilinearly (pixel positions, "
           "weights) to full resolution; 0: min(1024, resolution / 2), or "
           "min(1024, resolution) with band_level 0")
    cameras: tuple = field_doc((), "camera ids to use (empty: every rig camera in the capture)")
    cos_power: float = field_doc(2.0, "exponent k of cos(view angle) in the view weight")
    footprint_power: float = field_doc(1.0, "exponent of the image-space texel area (f/z)^2 "
                                            "in the view weight (0 disables)")
    grazing_limit_deg: float = field_doc(75.0, "views beyond this angle to the normal get weight 0")
    fade_px: float = field_doc(24.0, "weights ramp from 0 at silhouettes, depth "
                                     "discontinuities and the image border to 1 at this "
                                     "distance (full-resolution pixels)")
    depth_scale: float = field_doc(0.25, "z-buffer resolution as a fraction of the camera's")
    depth_eps_rel: float = field_doc(0.005, "visible when depth <= z-buffer x (1 + this)")
    discontinuity_rel: float = field_doc(0.02, "a z-buffer jump above this fraction of the "
                                               "depth is a depth discontinuity")
    band_level: int = field_doc(2, "Gaussian-pyramid level splitting low from high band "
                                   "(0: no split, plain weighted average of all views)")
    detail_views: int = field_doc(4, "views blended for the high band (the best by weight); "
                                     "4 keeps the texel std of a static head within 1.08x "
                                     "of a plain average of all views (2: 1.32x)")
    detail_power: float = field_doc(1.0, "the high-band views are blended with weight^this")
    detail_min_ratio: float = field_doc(
        0.25, "high-band views whose weight at a texel is below this fraction of the best "
             "view's are skipped there (each costs a 16-tap sample at full resolution)")
    cubic: bool = field_doc(True, "sample the full-resolution images (high band) bicubically "
                                  "(OpenCV a = -0.75) instead of bilinearly: bilinear "
                                  "interpolation is a low-pass that cost 4.8 dB on the bench")
    gutter: int = field_doc(4, "texels of gutter around every UV island")
    trusted_weight: float = field_doc(1.0, "coverage = min(1, sum over views of "
                                           "cos x fade / this): 1 = one frontal unfaded view")
    preview_size: int = field_doc(1024, "preview PNG width = height")
    stats_size: int = field_doc(512, "grid of the per-frame view count / weight / coverage "
                                     "and dominant-camera maps")
    write_exr: bool = field_doc(True, "write textures/<frame>.exr")
    write_preview: bool = field_doc(True, "write previews/<frame>.png")
    qa_frame: int = field_doc(0, "frame whose texture, coverage and crops the QA shows "
                                 "(clamped into the textured frame range)")
    frames: tuple = field_doc((), "frame range [A, B) to texture (B exclusive, 0-based "
                                  "capture frames); empty: every frame of the mesh sequence")

    def __post_init__(self) -> None:
        if not 512 <= self.resolution <= 8192 or not (
                self.geometry_resolution == 0 or 64 <= self.geometry_resolution <= 8192):
            raise ValueError("resolution must be in 512..8192 and geometry_resolution 0 (auto) "
                             "or in 64..8192")
        if self.band_level < 0 or self.band_level > 6 or self.detail_views < 1:
            raise ValueError("band_level must be 0..6 and detail_views >= 1")
        if not 0 < self.grazing_limit_deg < 90 or self.depth_scale <= 0 or self.depth_scale > 1:
            raise ValueError("grazing_limit_deg must be in (0, 90) and depth_scale in (0, 1]")
        if self.frames and (len(self.frames) != 2 or not all(isinstance(v, int) for v in self.frames)
                            or not 0 <= self.frames[0] < self.frames[1]):
            raise ValueError(f"frames must be empty or [A, B] with integers 0 <= A < B, "
                             f"got {list(self.frames)}")


# ---------------------------------------------------------------- the per-frame maths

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


def geometry_grid(cfg: Config) -> int:
    """The geometry grid's resolution for ``cfg`` (``geometry_resolution``; 0 = auto: half
    the texture, or the texture itself with ``band_level`` 0, at most
    :data:`AUTO_GEOMETRY_MAX`)."""
    R = cfg.resolution
    if cfg.geometry_resolution:
        return min(R, cfg.geometry_resolution)
    if cfg.band_level == 0:  # no band split: every colour comes from the grid itself
        return min(AUTO_GEOMETRY_MAX, R)
    return min(AUTO_GEOMETRY_MAX, R // 2)


def texel_maps(uvs, face_uvs, cfg: Config, store=None) -> tuple[TexelMap, TexelMap]:
    """The full-resolution map and the geometry-grid map (memoised per layout in the
    process and, given the ``store``, content-addressed there)."""
    R = cfg.resolution
    G = geometry_grid(cfg)
    tm = get_texel_map(uvs, face_uvs, R, cfg.gutter, store=store)
    if G == R:
        return tm, tm
    # enough coarse gutter to cover the fine gutter plus the bilinear footprint
    g_gut = int(math.ceil(cfg.gutter * G / R)) + 2
    return tm, get_texel_map(uvs, face_uvs, G, g_gut, store=store)


class _Layout:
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


def _layout(tm: TexelMap, gm: TexelMap) -> _Layout:
    key = (tm.digest, gm.digest)
    if key not in _LAYOUT:
        _LAYOUT.clear()
        _LAYOUT[key] = _Layout(tm, gm)
    return _LAYOUT[key]


class _Views:
    """The frame's camera images, read and low-passed on ``workers`` threads from the
    start of the frame (decoding overlaps the visibility pass): ``stack (V, H, W, 3)``
    holds every image as read (uint8/uint16 codes or float32 linear; one allocation,
    filled in place) and ``lows[v]`` its linear Gaussian level ``level`` (None at level 0)."""

    def __init__(self, cams: list[RigCamera], read, decode_table, level: int, workers: int = 2,
                 rois: list | None = None, read_into: bool = False):
        from concurrent.futures import ThreadPoolExecutor
        import threading

        self.cams, self.read, self.level = cams, read, level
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
    xy, z = project(np.asarray(vertices, np.float64), cam)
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


def frame_views(vertices: np.ndarray, cams: list[RigCamera], read, cfg: Config,
                decode_table=None, read_into: bool = False) -> _Views:
    """Start reading one frame's images (see :func:`texture_frame`) on two threads."""
    L = cfg.band_level
    return _Views(cams, read, decode_table, L, rois=[_roi(vertices, c, L) for c in cams],
                  read_into=read_into)


def texture_frame(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray,
                  face_uvs: np.ndarray, cams: list[RigCamera], read, cfg: Config,
                  store=None, decode_table=None, bgr: bool = False,
                  read_into: bool = False, views: "_Views | None" = None) -> FrameTexture:
    """Texture one frame.

    ``vertices (V, 3)`` mm, ``faces (F, 3)``, packed ``uvs (T, 2)``, ``face_uvs (F, 3)``;
    ``cams`` the cameras to use; ``read(cam_id)`` -> the camera's frame, ``(H, W, 3)``
    float32 linear RGB or the file's uint8/uint16 codes (then ``decode_table(dtype)``
    gives the table decoding them to linear), or None when that camera's frame is
    missing; with ``bgr`` the images' channels are in OpenCV's B, G, R order (the colour
    matrices are permuted to match); with ``read_into`` ``read(cam_id, out=slot)`` may
    decode into ``slot``, the image's ``(H, W, 3)`` place in the frame stack (returning
    it; any other array is copied in).  Every image is read on two threads while the
    visibility pass runs, and kept (as read) until the frame is done; ``views``, from
    :func:`frame_views` with the same cameras, is reading already (then ``read``,
    ``decode_table`` and ``read_into`` are its), and is closed here.
    """
    from stages.texture.compose import compose, copy_gutter, low_band
    from stages.texture.kernels import interpolate as fast_interpolate, top_views, view_pass

    timings = {"visibility": 0.0, "decode": 0.0, "sampling": 0.0, "blending": 0.0}
    t0 = time.perf_counter()
    tm, gm = texel_maps(uvs, face_uvs, cfg, store)
    lay = _layout(tm, gm)
    timings["texel_map"] = time.perf_counter() - t0
    L = cfg.band_level
    if views is None:
        views = frame_views(vertices, cams, read, cfg, decode_table, read_into)
    try:
        t0 = time.perf_counter()
        G = gm.resolution
        verts = np.asarray(vertices, dtype=np.float32)
        faces = np.asarray(faces, dtype=np.int64)
        P = fast_interpolate(gm.tri, gm.bary, faces, verts)
        Nrm = fast_interpolate(gm.tri, gm.bary, faces, vertex_normals(verts, faces), normalise=True)
        V, GG = len(cams), G * G
        centroid = verts.mean(axis=0)
        # footprint reference: the median camera's focal / distance, so weights are O(1)
        ref = float(np.median([c.focal / np.linalg.norm(c.center - centroid) for c in cams]))
        cos_limit = math.cos(math.radians(cfg.grazing_limit_deg))
        # dense geometry-grid maps per view: weight (0 = unseen) and full-resolution pixel
        wd = np.zeros((V, GG), dtype=np.float32)
        pxd = np.zeros((V, GG, 2), dtype=np.float32)
        trust = np.zeros(GG, dtype=np.float32)
        gtexel = np.ascontiguousarray(gm.texel, dtype=np.int32)
        for v, cam in enumerate(cams):
            maps = camera_maps(verts, faces, cam, cfg.depth_scale, cfg.discontinuity_rel)
            view_pass(P, Nrm, gtexel, cam, maps, eps_rel=cfg.depth_eps_rel, cos_limit=cos_limit,
                      cos_power=cfg.cos_power, footprint_power=cfg.footprint_power,
                      ref_scale=ref, fade_px=cfg.fade_px, w_out=wd[v], px_out=pxd[v], trust=trust)
        timings["visibility"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        K = min(cfg.detail_views, V) if L > 0 else 0
        topi, _, count_d, wsum_d = top_views(wd, max(K, 1))
        dominant = topi[0][gtexel]
        view_count, weight_sum = count_d[gtexel], wsum_d[gtexel]
        topi = topi[:K]
        lnum = np.zeros((GG, 3), dtype=np.float32)
        lden = np.zeros(GG, dtype=np.float32)
        # per view camera -> common RGB; for B, G, R images the input columns are swapped
        colour = np.stack([c.colour for c in cams]).astype(np.float32)
        if bgr:
            colour = np.ascontiguousarray(colour[:, :, [2, 1, 0, 3]])
        timings["blending"] += time.perf_counter() - t0

        # low band: every view's level-L image at the geometry texels it sees (kept per
        # view, lowg, for the high band's subtraction)
        lowg = np.zeros((V, G, G, 3) if K > 0 else (V, 1, 1, 3), dtype=np.float32)
        for v, cam in enumerate(cams):
            t0 = time.perf_counter()
            views.wait(v)
            timings["decode"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            if not views.present[v]:
                if (wd[v] > 0).any():
                    raise InputError(f"camera {cam.id}: frame missing although weights were computed")
                continue
            # L = 0: a plain average of the full images as read (decoded per tap)
            img = views.lows[v] if L > 0 else views.stack[v]
            low_band(wd[v], pxd[v], img, views.lut if L == 0 else np.zeros(0, np.float32),
                     colour[v], L, cfg.cubic and L == 0, lnum, lden,
                     samples=lowg[v].reshape(GG, 3) if K > 0 else None)
            views.lows[v] = None  # sampled: the level image is no longer needed
            timings["sampling"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        seen = lden > 0
        low_d = lnum / np.where(seen, lden, np.float32(1))[:, None]  # lnum is 0 where unseen
        cover_d = np.clip(trust / cfg.trusted_weight, 0, 1).astype(np.float32)
        # unobserved texels filled from the nearest observed one
        low_d = fill_nearest(low_d.reshape(G, G, 3), seen.reshape(G, G))
        cover_g = cover_d[gtexel]
        timings["blending"] += time.perf_counter() - t0

        # full resolution: low band upsampled + high band of the K best views, one pass
        t0 = time.perf_counter()
        R = tm.resolution
        planes = np.zeros((4, R, R), dtype=np.float16)  # the EXR's half floats, made once
        stack = views.stack if views.stack is not None else np.zeros((V, 1, 1, 3), np.float32)
        t1 = time.perf_counter()
        compose(lay.inside, low_d, cover_d.reshape(G, G), topi, pxd.reshape(V, G, G, 2),
                wd.reshape(V, G, G), stack, views.lut, lowg, colour, cfg.cubic,
                cfg.detail_power, planes, cfg.detail_min_ratio)
        timings["compose"] = time.perf_counter() - t1  # (part of sampling)
        copy_gutter(lay.gut_texel, lay.gut_src, R, planes)
        timings["sampling"] += time.perf_counter() - t0
    finally:
        views.close()
    timings["decode_threads"] = views.busy_s
    return FrameTexture(planes, gm, view_count, weight_sum, dominant, cover_g, timings)


# ---------------------------------------------------------------- encoding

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


def island_mask(tm: TexelMap, size: int, inside_only: bool = False,
                layout: "_Layout | None" = None) -> np.ndarray:
    """``(size, size)`` bool: pixels of a ``size`` grid that are mostly island (and, unless
    ``inside_only``, gutter) texels.  With the map's ``layout`` and ``size`` dividing the
    resolution: block counts of its dense mask (the same answer as the area average)."""
    R = tm.resolution
    if layout is not None and R % size == 0:
        m = layout.inside
        if not inside_only:
            m = m.copy()
            m.reshape(-1)[layout.gut_texel] = 1
        k = R // size
        counts = m.reshape(R, size, k).sum(axis=2, dtype=np.int32).reshape(size, k, size).sum(axis=1)
        return counts * 2 > k * k
    dense = np.zeros(R * R, dtype=np.float32)
    dense[np.asarray(tm.texel)] = np.asarray(tm.inside, np.float32) if inside_only else 1.0
    if size == R:
        return dense.reshape(R, R) > 0.5
    return cv2.resize(dense.reshape(R, R), (size, size), interpolation=cv2.INTER_AREA) > 0.5


@functools.cache
def _srgb8_of_half() -> np.ndarray:
    """The 8-bit sRGB code of every half-float bit pattern (to_srgb8's, exact)."""
    from capture_pipeline.exchange.images import to_srgb8
    from capture_pipeline.imaging.half import float_table

    return to_srgb8(np.nan_to_num(float_table(), nan=0.0, posinf=1.0, neginf=0.0))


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
    srgb = np.ascontiguousarray(np.moveaxis(_srgb8_of_half()[planes[:3].view(np.uint16)], 0, 2))
    return _preview(srgb, planes[3], island)


def preview_png(small: np.ndarray, island: np.ndarray) -> bytes:
    """8-bit sRGB preview of a downsampled RGBA texture ``(S, S, 4)`` and its island mask
    ``(S, S)``; unobserved texels of the islands magenta, background black."""
    from capture_pipeline.exchange.images import to_srgb8_fast

    return _preview(to_srgb8_fast(small[:, :, :3]), small[:, :, 3], island)


def encode_exr(planes: np.ndarray) -> bytes:
    """Half-float RGBA EXR of the planes ``(4, R, R)``."""
    from capture_pipeline.exchange.images import encode_exr_planes

    return encode_exr_planes(planes, ("R", "G", "B", "A"), pixel_type="half")


def _stats_rgb(planes: np.ndarray, preview: np.ndarray | None, S: int) -> np.ndarray:
    """``(S, S, 3)`` float64 block means of the planes' RGB for the flicker sums: from the
    ``(2S, 2S, 4)`` preview's block means when there is one (2 x 2 means of means, the
    same up to float32 rounding; the default 1024 preview and 512 stats), else direct."""
    if preview is not None and preview.shape[0] == 2 * S:
        v = preview[:, :, :3]
        return ((v[0::2, 0::2] + v[1::2, 0::2]) + (v[0::2, 1::2] + v[1::2, 1::2])
                ).astype(np.float64) * 0.25
    return downsample(planes[:3], S).astype(np.float64)


def _grid_stats(ft: FrameTexture, S: int) -> tuple[np.ndarray, np.ndarray]:
    """``(S, S, 3)`` float16 (view count, weight sum, coverage) and ``(S, S)`` int8 dominant
    camera on the stats grid (nearest sampling of the geometry grid)."""
    gm = ft.geo
    G = gm.resolution
    st = np.stack([ft.view_count.astype(np.float32), ft.weight_sum, ft.coverage_g], axis=1)
    dense = gm.scatter(st, dtype=np.float32)
    dom = gm.scatter(ft.dominant.astype(np.int8), fill=-1)
    idx = ((np.arange(S) + 0.5) * G / S).astype(np.int64)
    return dense[idx][:, idx].astype(np.float16), dom[idx][:, idx]


# ---------------------------------------------------------------- the stage

class MeshSequence:
    """Read access to a ``mesh_sequence`` artifact (faces, packed UVs, chunked vertices)."""

    def __init__(self, view):
        self.view = view
        a = view.attrs
        self.n_frames = int(a["n_frames"])
        self.chunk_frames = int(a.get("chunk_frames", CHUNK_FRAMES))
        self.faces = view.array("faces.npy").astype(np.int64)
        self.uvs = view.array("uvs.npy").astype(np.float32)
        self.face_uvs = view.array("face_uvs.npy").astype(np.int64)
        self.n_vertices = int(a.get("n_vertices", int(self.faces.max()) + 1))
        self._cache: tuple[int, np.ndarray] | None = None
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.face_uvs.shape != self.faces.shape:
            raise InputError(f"meshes: faces {self.faces.shape} and face_uvs {self.face_uvs.shape} "
                             "must both be (F, 3) triangles")
        if self.uvs.ndim != 2 or self.uvs.shape[1] != 2 or self.face_uvs.max() >= len(self.uvs):
            raise InputError(f"meshes: uvs {self.uvs.shape} must be (T, 2) with T > every face_uvs index")
        if self.uvs.min() < -1e-6 or self.uvs.max() > 1 + 1e-6:
            raise InputError("meshes: uvs must be packed into [0, 1]^2 (see capture_pipeline.geometry.uv.pack_udim)")
        if self.faces.max() >= self.n_vertices:
            raise InputError(f"meshes: faces index vertex {int(self.faces.max())} but the sequence "
                             f"has {self.n_vertices} vertices per frame")

    def vertices(self, frame: int) -> np.ndarray:
        if not 0 <= frame < self.n_frames:
            raise InputError(f"meshes: frame {frame} outside 0..{self.n_frames - 1}")
        start = frame // self.chunk_frames * self.chunk_frames
        if self._cache is None or self._cache[0] != start:
            v = self.view.array(f"vertices/{start:06d}.npy")
            if v.ndim != 3 or v.shape[1:] != (self.n_vertices, 3):
                raise InputError(f"meshes: frames {start}..{start + len(v) - 1} have vertices of shape "
                                 f"{v.shape[1:]}, expected ({self.n_vertices}, 3): every frame must "
                                 "be in the topology of the sequence's faces")
            self._cache = (start, v)
        return self._cache[1][frame - start]


def _cameras(inputs, cfg: Config, reader) -> list[RigCamera]:
    rig = parse_rig(inputs["rig"].json("rig.json"))
    ids = list(cfg.cameras) if cfg.cameras else [c for c in rig if c in reader.cameras]
    for c in ids:
        if c not in rig:
            raise ConfigError(f"texture.cameras: camera '{c}' is not in the rig ({', '.join(rig)})")
        if c not in reader.cameras:
            raise ConfigError(f"texture.cameras: camera '{c}' is not in the capture")
    if not ids:
        raise InputError("texture: no camera is in both the rig and the capture")
    W, H = reader.resolution
    out = []
    for c in ids:
        cam = rig[c]
        if (W, H) != cam.size:  # capture stored at another size than calibrated: rescale K
            s = W / cam.size[0]
            if abs(H / cam.size[1] - s) > 1e-3:
                raise InputError(f"camera {c}: capture resolution {W}x{H} is not a scaled "
                                 f"copy of the rig's {cam.size[0]}x{cam.size[1]}")
            from capture_pipeline.geometry.camera import scale_intrinsics
            cam = RigCamera(c, scale_intrinsics(cam.K, s), cam.dist, cam.R, cam.t, (W, H), cam.colour)
        out.append(cam)
    return out


def frame_range(inputs, cfg: Config) -> tuple[int, int]:
    """The frames ``[A, B)`` this run textures: ``cfg.frames`` checked against the mesh
    sequence and the capture, or all of the mesh sequence's frames."""
    from capture_pipeline.schemas.capture import FrameReader

    n_mesh = int(inputs["meshes"].attrs["n_frames"])
    n_cap = FrameReader(inputs["ingest"]).n_frames
    if n_mesh > n_cap:
        raise InputError(f"meshes: {n_mesh} frames but the capture has only {n_cap}")
    if not cfg.frames:
        return 0, n_mesh
    a, b = (int(v) for v in cfg.frames)
    if b > n_mesh:
        raise ConfigError(f"texture.frames: [{a}, {b}) reaches past the last frame: the "
                          f"mesh sequence has frames 0..{n_mesh - 1} (B is exclusive, at most {n_mesh})")
    return a, b


def _n_frames(inputs, cfg: Config) -> int:
    a, b = frame_range(inputs, cfg)
    return b - a


def run_chunk(inputs, cfg: Config, chunk: range) -> Result:
    """Texture one chunk; ``chunk`` counts from the range's first frame (the runner
    chunks ``0.._n_frames``), members are named by capture frame number."""
    from concurrent.futures import ThreadPoolExecutor

    from capture_pipeline.schemas.capture import FrameReader

    a, _ = frame_range(inputs, cfg)
    frames = range(a + chunk.start, a + chunk.stop)
    reader = FrameReader(inputs["ingest"])
    cams = _cameras(inputs, cfg, reader)
    ms = MeshSequence(inputs["meshes"])
    res = Result(schema="texture")
    S = min(cfg.stats_size, cfg.resolution)
    stats, doms = [], []
    fsum = fsq = None
    timings = []
    store = getattr(inputs["meshes"], "store", None)

    def start(f: int):
        avail = [c for c in cams if reader.available(c.id, f)]
        if not avail:
            raise InputError(f"frame {f}: no camera has this frame")
        # one channel order for the frame stack: OpenCV's when any file decodes that way
        bgr = any(reader.decodes_bgr(c.id, f) for c in avail)
        read = lambda cid, out=None: reader.read_raw(cid, f, bgr, out)  # noqa: E731
        return avail, bgr, frame_views(ms.vertices(f), avail, read, cfg, reader.decode_table,
                                       read_into=True)

    # the first frame's images decode while the texel maps, the layout and the kernels load
    pending = start(frames.start)
    encoder = ThreadPoolExecutor(max_workers=1)
    try:
        t0 = time.perf_counter()
        tm, gm = texel_maps(ms.uvs, ms.face_uvs, cfg, store)
        res.timing("texel_map", time.perf_counter() - t0)  # build, or read from the store
        P = min(cfg.preview_size, cfg.resolution)
        lay = _layout(tm, gm)
        island = island_mask(tm, P, layout=lay) if cfg.write_preview else None
        first, last = frame_range(inputs, cfg)
        qa = min(max(cfg.qa_frame, first), last - 1)
        # the EXR is compressed on OpenEXR's threads (without the GIL) while this thread
        # makes the preview, the stats and the QA measures from the same planes
        for f in progress.track(frames, f"texture frames {frames.start}-{frames.stop - 1}"):
            avail, bgr, views = pending if pending is not None else start(f)
            pending = None
            ft = texture_frame(ms.vertices(f), ms.faces, ms.uvs, ms.face_uvs, avail, None,
                               cfg, store, bgr=bgr, views=views)
            t0 = time.perf_counter()
            exr = encoder.submit(encode_exr, ft.planes) if cfg.write_exr else None
            png = small_p = None
            if cfg.write_preview:
                if P == ft.planes.shape[1]:
                    png = preview_png_full(ft.planes, island)
                else:
                    small_p = downsample(ft.planes, P)
                    png = preview_png(small_p, island)
            st, dom = _grid_stats(ft, S)
            # dominant ids index the chunk's available cameras; remap to the rig camera order
            remap = np.array([cams.index(c) for c in avail] + [-1], dtype=np.int8)
            doms.append(remap[dom.astype(np.int64)])
            stats.append(st)
            small = _stats_rgb(ft.planes, small_p, S)
            fsum = small if fsum is None else fsum + small
            fsq = small ** 2 if fsq is None else fsq + small ** 2
            if f == qa:  # the QA frame's full-resolution measures, while it is in memory
                _qa_frame(res, ft.planes, tm, lay.inside.view(bool), ms, f)
            if exr is not None:
                res.file(f"textures/{f:06d}.exr", exr.result(), media_type="image/x-exr")
            if png is not None:
                res.file(f"previews/{f:06d}.png", png, media_type="image/png")
            ft.timings["encode"] = time.perf_counter() - t0  # with previews, stats and QA
            timings.append({"frame": f, **{k: round(v, 4) for k, v in ft.timings.items()}})
            del ft, exr  # the planes (0.5 GB at 8K) go before the next frame's are made
    finally:
        if pending is not None:  # failed before the first frame: stop its readers
            pending[2].close()
        encoder.shutdown(wait=True)
    start = frames.start
    res.array(f"stats/{start:06d}.npy", np.stack(stats), units="views, weight, coverage")
    res.array(f"dominant/{start:06d}.npy", np.stack(doms), units="camera index")
    res.array(f"flicker/{start:06d}.npy", np.stack([fsum, fsq]).astype(np.float32),
              units="sum, sum of squares of linear RGB")
    # wall times go to the event log (chunk_done), never into the artifact
    for t in timings:
        for k, v in t.items():
            if k != "frame":
                res.timing(k, v)
    res.attrs = {"cameras": [c.id for c in cams]}
    return res


def _above(alpha: np.ndarray, x: float) -> np.ndarray:
    """``alpha > x`` for half-float coverage (>= 0, whose bit patterns order as the values
    do): one uint16 compare against the smallest half above ``x`` (numpy's float16
    compare converts every texel)."""
    thr = np.float16(x)
    if thr <= x:
        thr = np.nextafter(thr, np.float16(np.inf))
    return alpha.view(np.uint16) >= thr.view(np.uint16)


def _qa_frame(res: Result, planes: np.ndarray, tm: TexelMap, inside: np.ndarray,
              ms: "MeshSequence", f: int) -> None:
    """Seam and interior steps (``qa/frame.json``) and the 100% crops
    (``qa/crops/<name>.npy``, float16 linear RGB) of the QA frame, from its planes;
    ``inside (R, R)`` bool marks the islands' own texels (not the gutter)."""
    from capture_pipeline.imaging.seams import interior_step, seam_ratio

    R = tm.resolution
    sr = seam_ratio(planes[:3], ms.faces, ms.face_uvs, ms.uvs, owner=tm,
                    vertices=ms.vertices(f), weight=planes[3], channels_first=True)
    # every row up to 1K, above that an estimate from every (R / 1024)-th row and the
    # row below it (8 M texel pairs at 8K)
    stride = max(1, R // 1024)
    full = inside & _above(planes[3], 0.999)
    res.json("qa/frame.json", {"frame": f, "seam": sr, "interior_step": interior_step(
        planes[:3], full, channels_first=True, row_stride=stride)})
    for name, (u, v) in CROPS.items():
        res.array(f"qa/crops/{name}.npy", _crop(planes, u, v, 256).astype(np.float16),
                  units="linear RGB")


def finalize(inputs, cfg: Config, chunks: list) -> Result:
    from capture_pipeline.exchange.images import decode_image, to_srgb8
    from capture_pipeline.exchange.png import encode_png_up as encode_png  # figures: fast
    from capture_pipeline.thresholds import TEXTURE_MIN_OBSERVED, TEXTURE_SEAM_RATIO_MAX

    ms = MeshSequence(inputs["meshes"])
    res = Result(schema="texture")
    n = sum(len(c.array(m)) for c in chunks for m in c.members() if m.startswith("stats/"))
    first, last = frame_range(inputs, cfg)
    qa = min(max(cfg.qa_frame, first), last - 1)
    store = getattr(inputs["meshes"], "store", None)
    tm, gm = texel_maps(ms.uvs, ms.face_uvs, cfg, store)
    stored = stored_digest(store, tm.digest)
    if stored is not None:  # keep the shared texel map alive (GC) and visible in provenance
        res.ref("texel_map.npz", *stored)
    # per-frame stats and flicker over the sequence
    fsum = fsq = None

    qa_stats = qa_dom = exr = qa_json = None
    crops: dict = {}
    for c in chunks:
        for m in c.members():
            if m.startswith("flicker/"):
                a = c.array(m).astype(np.float64)
                fsum = a[0] if fsum is None else fsum + a[0]
                fsq = a[1] if fsq is None else fsq + a[1]
        start = min(int(m.split("/")[1][:6]) for m in c.members() if m.startswith("stats/"))
        st_name = f"stats/{start:06d}.npy"
        st = c.array(st_name)
        if start <= qa < start + len(st):
            qa_stats = st[qa - start].astype(np.float32)
            qa_dom = c.array(f"dominant/{start:06d}.npy")[qa - start]
            qa_json = c.json("qa/frame.json")
            crops = {n: c.array(f"qa/crops/{n}.npy") for n in CROPS}
            if inputs.get("gt_textures") is not None and f"textures/{qa:06d}.exr" in c.members():
                exr = c.bytes(f"textures/{qa:06d}.exr")
    S = qa_stats.shape[0]
    isl_s = island_mask(tm, S, inside_only=True, layout=_layout(tm, gm))
    vc, cov = qa_stats[:, :, 0], qa_stats[:, :, 2]
    res.metric("observed_fraction", float((vc[isl_s] > 0).mean()), threshold=TEXTURE_MIN_OBSERVED,
               compare=">=", label="island texels seen by at least one camera (QA frame)",
               headline=True)
    res.metric("multi_view_fraction", float((vc[isl_s] >= 2).mean()),
               label="island texels seen by two or more cameras (QA frame)")
    res.metric("mean_coverage", float(cov[isl_s].mean()), label="mean alpha over island texels")
    if n > 1:
        mean = fsum / n
        std = np.sqrt(np.maximum(fsq / n - mean ** 2, 0)).mean(axis=2)
        ok = isl_s & (cov > 0.5)
        res.metric("flicker_median", float(np.median(std[ok])) if ok.any() else float("nan"),
                   unit="linear", label="median texel std over the sequence (covered texels)")
        res.figure("flicker", encode_png(_colormap(std / max(np.percentile(std[ok], 99), 1e-6)
                                                   if ok.any() else std)),
                   caption="temporal flicker: per-texel std over the sequence (99th pct = white)")
    res.figure("coverage", encode_png(_colormap(cov)), caption="coverage (alpha) of the QA frame")
    res.figure("dominant_camera", encode_png(_camera_colours(qa_dom)),
               caption="camera with the largest weight per texel (QA frame); black = unseen")
    sr = qa_json["seam"]
    res.metric("seam_ratio", sr["ratio"], threshold=TEXTURE_SEAM_RATIO_MAX,
               label="mean colour step across UV seams / between neighbouring texels "
                     "inside the islands at the seams (fully covered texels, QA frame)",
               headline=True)
    res.metric("seam_step", sr["seam"], unit="linear", label="mean colour step across UV seams")
    res.metric("interior_step", qa_json["interior_step"], unit="linear",
               label="mean step between neighbouring fully covered texels (all islands)")
    for name, crop in crops.items():
        res.figure(f"crop_{name}", encode_png(to_srgb8(crop.astype(np.float32))),
                   caption=f"100% crop ({name}) of frame {qa}")
    if exr is not None:  # ground truth given: compare at full resolution
        tex = decode_image(exr, ".exr", f"textures/{qa:06d}.exr")
        _gt_qa(res, inputs["gt_textures"], qa, tex, qa_stats, _layout(tm, gm).inside.view(bool))
    return res


def _gt_qa(res: Result, gt_dir, qa: int, tex: np.ndarray, stats: np.ndarray,
           island: np.ndarray) -> None:
    """Error map and PSNR/SSIM of the QA frame against a ground-truth texture folder
    (``<frame:06d>.exr`` in this stage's layout and colour space, e.g. a synthetic
    capture's gt/textures), over island texels two or more cameras see."""
    import cv2

    from capture_pipeline.exchange.images import decode_image
    from capture_pipeline.exchange.png import encode_png_up as encode_png
    from capture_pipeline.imaging.seams import masked_psnr, masked_ssim

    name = f"{qa:06d}.exr"
    if not gt_dir.exists(name):
        raise InputError(f"{gt_dir.location}: ground-truth texture {name} (QA frame {qa}) is missing")
    gt = decode_image(gt_dir.read_bytes(name), ".exr", f"{gt_dir.location}/{name}")[:, :, :3]
    R = tex.shape[0]
    if gt.shape[:2] != (R, R):
        gt = cv2.resize(gt.astype(np.float32), (R, R), interpolation=cv2.INTER_AREA)
    vc = cv2.resize(stats[:, :, 0], (R, R), interpolation=cv2.INTER_NEAREST)
    m = island & (vc >= 2)
    if not m.any():
        return
    t = tex[:, :, :3].astype(np.float32)
    g = gt.astype(np.float32)
    res.metric("gt_psnr_db", masked_psnr(t, g, m), unit="dB", headline=True,
               label="PSNR against the ground-truth texture (QA frame, texels seen twice or more)")
    res.metric("gt_ssim", masked_ssim(t, g, m), label="SSIM against the ground-truth texture (same texels)")
    err = np.abs(t - g).mean(axis=2)
    err[~m] = 0
    res.figure("gt_error", encode_png(_colormap(cv2.resize(err, (min(R, 1024),) * 2,
                                                          interpolation=cv2.INTER_AREA) / 0.05)),
               caption=f"|texture - ground truth| (mean over RGB, linear; white = 0.05) of frame {qa}")


#: 100% crop centres (packed UV) in the ICT layout: eye, lips, cheek (from the template's
#: 68 landmarks).
CROPS = {"eye": (0.177, 0.717), "lips": (0.25, 0.435), "cheek": (0.153, 0.519)}


def _crop(planes: np.ndarray, u: float, v: float, size: int) -> np.ndarray:
    """``(size, size, 3)`` float32 crop of planes ``(C, R, R)`` centred on packed UV (u, v)."""
    R = planes.shape[1]
    size = min(size, R)
    c, r = int(u * R), int((1 - v) * R)
    r0 = int(np.clip(r - size // 2, 0, R - size))
    c0 = int(np.clip(c - size // 2, 0, R - size))
    return np.moveaxis(planes[:3, r0:r0 + size, c0:c0 + size], 0, 2).astype(np.float32)


def _colormap(x: np.ndarray) -> np.ndarray:
    import matplotlib

    return (matplotlib.colormaps["viridis"](np.clip(np.nan_to_num(x), 0, 1))[:, :, :3] * 255
            ).astype(np.uint8)


def _camera_colours(dom: np.ndarray) -> np.ndarray:
    import matplotlib

    pal = (np.asarray(matplotlib.colormaps["tab20"].colors + matplotlib.colormaps["tab20b"].colors)
           * 255).astype(np.uint8)
    out = pal[np.maximum(dom.astype(np.int64), 0) % len(pal)]
    out[dom < 0] = 0
    return out


register(Stage(
    name="texture", level="subject",
    inputs=(Input("ingest"), Input("rig", sources=("calibrate", "import_rig")),
            Input("meshes", sources=("track", "import_meshes")),
            Raw("gt_textures", optional=True)),
    config=Config, version=VERSION,
    chunked=Chunked(n_frames=_n_frames, run_chunk=run_chunk, finalize=finalize,
                    chunk_frames=CHUNK_FRAMES),
    doc="all views projected into the template's UV layout, every frame", module=__name__))
