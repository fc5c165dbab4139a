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
grid (:func:`stages.texture.frame.geometry_grid`: ``geometry_resolution``, by default
half the texture up to 1024), per camera a z-buffer of the mesh and a distance-to-edge
map, a depth test and a weight per texel and view
(:func:`stages.texture.kernels.view_pass`); colours band-split: low band = weighted
mean of all views' Gaussian-pyramid level ``band_level`` on the geometry grid, high band
(full image minus that level) from the ``detail_views`` best views at full resolution.

Layout: this module holds the :class:`Config`, :data:`VERSION` and the stage declaration;
``run.py`` the orchestration (chunks of frames, finalize); ``frame.py`` the per-frame
texturing (geometry grid, views read ahead, weights, low band, compose); ``encode.py`` the
EXR, previews and stats; ``qa.py`` the QA measures and figures; ``kernels.py`` and
``compose.py`` the compiled kernels.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Chunked, Input, Raw, Stage, field_doc
from capture_pipeline.thresholds import CHUNK_FRAMES, TEXTURE_MIN_PROJECTED
from stages.texture.run import finalize, n_frames, run_chunk

#: Part of every action key; what each value changed: docs/texture.md, "Versions".
VERSION = "15"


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
    outlier_rel: float = field_doc(
        0.2, "per texel with 3+ seeing views, a view whose low-band colour differs from the "
             "views' weighted medoid by more than this (L1 over the medoid's L1) loses weight "
             "smoothly, all of it at twice this, in both bands (halos of wrong geometry, "
             "reflections); 0 disables")
    outlier_floor: float = field_doc(0.02, "linear level added per channel to the medoid in the "
                                           "outlier test, so noise in dark texels is not an outlier")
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
    min_projected: float = field_doc(
        TEXTURE_MIN_PROJECTED, "before texturing, at least this share of the first frame's mesh "
                               "vertices must project into two or more views, else the stage "
                               "fails naming the likely unit or frame slip (0 disables; "
                               "capture_pipeline/thresholds.py gives the reason)")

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
        if self.outlier_rel < 0 or self.outlier_floor < 0:
            raise ValueError(f"outlier_rel and outlier_floor must be >= 0, got {self.outlier_rel}, "
                             f"{self.outlier_floor}")
        if not 0 <= self.min_projected <= 1:
            raise ValueError(f"min_projected must be in [0, 1], got {self.min_projected}")


register(Stage(
    name="texture", level="subject",
    inputs=(Input("ingest"), Input("rig", sources=("calibrate", "import_rig")),
            Input("meshes", sources=("import_meshes", "track")),
            Raw("gt_textures", optional=True)),
    config=Config, version=VERSION,
    chunked=Chunked(n_frames=n_frames, run_chunk=run_chunk, finalize=finalize,
                    chunk_frames=CHUNK_FRAMES),
    doc="all views projected into the template's UV layout, every frame", module=__name__))
