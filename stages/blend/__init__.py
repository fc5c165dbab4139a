"""Blend: complete, seamless textures in the subject's own tone, every frame.

Inputs: the ``texture`` artifact (``textures/<frame:06d>.exr``, R x R linear half RGBA,
A = coverage), the ``meshes`` it was made from (``mesh_sequence``: its UV layout must be
the template's) and the template package (raw ``template`` folder, docs/template-format.md;
the bundled ICT template when the workspace names none).  Per frame and chunk of frames
(schema ``blended_texture`` v1):

- ``textures/<frame:06d>.exr``: ``R x R`` linear half RGB (the texture's resolution),
  ZIP in tiles of 64 (``run.EXR_TILE``); every texel set: the captured
  texture where ``alpha = 1``, the template's albedo toned to the subject where
  ``alpha = 0`` beyond the blend's reach, multi-band blended between;
- ``previews/<frame:06d>.png``: 8-bit sRGB (``preview_size``);
- ``alpha/<start:06d>.npy``: ``(n, S, S)`` float16 per frame of the chunk, the blend alpha
  (template alpha x coverage, feathered) on the ``stats_size`` grid;
- ``tone.json``: the subject's skin tone (CIELAB median and spread, texels and frames
  used), the template's before and after, the CIEDE2000 between them (once per subject);
- QA figures: before/after at the QA frame, the alpha, tone swatches, crops across the
  blend boundary.

Method (docs/blend.md): alpha ``a = feather(template alpha) x coverage``; skin tone from
well-covered skin texels over ``tone_frames`` frames (CIELAB, colour-science; Reinhard et
al. 2001 statistics transfer, robust), estimated once (``inputs.memo``) so the template
region never flickers; Laplacian-pyramid blending across the alpha's edge (Burt & Adelson
1983); texels with ``a = 1`` keep the texture stage's values bit for bit.

Layout: this module holds the :class:`Config`, :data:`VERSION` and the stage declaration;
``run.py`` the orchestration (chunks, the tone, finalize); ``tone.py`` the CIELAB tone;
``kernels.py`` the alpha, the pyramids and the compiled full-resolution passes; ``qa.py``
the QA; the template input through
:func:`capture_pipeline.exchange.template.template_from_raw`.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Chunked, Input, Raw, Stage, field_doc
from capture_pipeline.thresholds import CHUNK_FRAMES
from stages.blend.run import finalize, n_frames, run_chunk

#: Part of every action key; what each value changed: docs/blend.md, "Versions".
VERSION = "3"

#: Template regions whose texels may estimate the subject's skin tone.
SKIN_REGIONS = ("face", "forehead", "temple_L", "temple_R", "nose_bridge", "nose")


@dataclass(frozen=True)
class Config:
    """Blend stage options."""

    levels: int = field_doc(0, "Laplacian pyramid levels (0: auto, the coarsest band about "
                               "R / 64 texels: 3 at 512, 4 at 1K, 7 at 8K); -1: plain alpha blend")
    feather: float = field_doc(0.004, "Gaussian sigma of the template alpha's feathering, as a "
                                      "fraction of the texture width (4 texels at 1K: the "
                                      "alpha ramps from 0 at the mask's edge to 1 about 8 "
                                      "texels inside, the template's own 4-texel gutter x 2)")
    tone_frames: int = field_doc(8, "frames, evenly spread over the sequence, whose "
                                    "well-covered skin estimates the subject's tone once")
    tone_grid: int = field_doc(512, "texel grid (area means) on which the tone is estimated")
    tone_min_coverage: float = field_doc(0.99, "a texel counts for the tone only where its "
                                               "coverage (area mean on the tone grid) is at "
                                               "least this: fully trusted views")
    skin_regions: tuple = field_doc(SKIN_REGIONS, "template regions that may show the skin "
                                                  "tone (not lips, eyelids, scalp, mouth, eyes)")
    exclude_landmark_mm: float = field_doc(10.0, "skin within this distance (mm, template "
                                                 "neutral) of the brow, nose-tip, eye and lip "
                                                 "landmarks does not count for the tone "
                                                 "(brows are painted on the face region)")
    match_contrast: bool = field_doc(False, "scale the template's CIELAB deviations by the "
                                            "ratio of the subject's to the template's spread "
                                            "(Reinhard et al. 2001), not only shift the median; "
                                            "off: the ratio (1.2-2 on the simulated skins) also "
                                            "amplifies the template's own large-scale shading, "
                                            "and beside the boundary the toned template was "
                                            "further from the subject's skin with it (band "
                                            "means 1.16/1.00/0.85 CIEDE2000 light to dark, "
                                            "against 0.87/0.80/0.74 without)")
    contrast_range: tuple = field_doc((0.5, 2.0), "bounds of that ratio per channel (a "
                                                  "spread measured on few texels must not "
                                                  "flatten or blow up the template's detail)")
    skin_de: tuple = field_doc((6.0, 14.0), "template texels within the first CIEDE2000 of "
                                            "the template's skin median are toned fully, "
                                            "beyond the second not at all (hair: ~19 on the "
                                            "ICT template, its skin spread ~2-3)")
    preview_size: int = field_doc(1024, "preview PNG width = height")
    stats_size: int = field_doc(512, "grid of the stored per-frame alpha")
    qa_frame: int = field_doc(0, "frame whose before/after, alpha and crops the QA shows "
                                 "(clamped into the blended frames)")

    def __post_init__(self) -> None:
        if not -1 <= self.levels <= 10:
            raise ValueError(f"levels must be in -1..10, got {self.levels}")
        if not 0 <= self.feather <= 0.1:
            raise ValueError(f"feather must be in [0, 0.1], got {self.feather}")
        if self.tone_frames < 1 or not 16 <= self.tone_grid <= 4096:
            raise ValueError(f"tone_frames must be >= 1 and tone_grid in 16..4096, got "
                             f"{self.tone_frames} and {self.tone_grid}")
        if not 0 < self.tone_min_coverage <= 1:
            raise ValueError(f"tone_min_coverage must be in (0, 1], got {self.tone_min_coverage}")
        if len(self.contrast_range) != 2 or not 0 < self.contrast_range[0] <= 1 <= self.contrast_range[1]:
            raise ValueError(f"contrast_range must be [lo, hi] with 0 < lo <= 1 <= hi, got "
                             f"{list(self.contrast_range)}")
        if len(self.skin_de) != 2 or not 0 <= self.skin_de[0] < self.skin_de[1]:
            raise ValueError(f"skin_de must be [d0, d1] with 0 <= d0 < d1, got {list(self.skin_de)}")


register(Stage(
    name="blend", level="subject",
    inputs=(Input("texture"), Input("meshes", sources=("import_meshes", "track")),
            Raw("template", optional=True)),
    config=Config, version=VERSION,
    chunked=Chunked(n_frames=n_frames, run_chunk=run_chunk, finalize=finalize,
                    chunk_frames=CHUNK_FRAMES),
    doc="complete textures: template alpha x coverage, skin-toned template albedo, "
        "multi-band blend", module=__name__))
