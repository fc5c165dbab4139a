"""Align: every frame's mesh rigidly in the template's canonical frame; the head pose kept.

Inputs: a ``mesh_sequence`` (``import_meshes`` when the subject has a meshes folder, else
``track``'s, the texture stage's rule: faces, packed UVs, per-chunk vertices in world mm)
in the template's topology, and the template package (raw ``template`` folder,
docs/template-format.md; the bundled ICT template when the workspace names none).
Output (schema ``mesh_sequence`` v1, written through
:mod:`capture_pipeline.schemas.mesh_sequence`, so downstream reads it like any mesh
sequence; attrs add ``frame: "canonical"``, ``template``, ``scale``):

- ``faces.npy``, ``uvs.npy``, ``face_uvs.npy``: the input's topology;
- ``vertices/<start:06d>.npy`` ``(n, V, 3)`` float32 mm: each frame in the canonical frame,
  ``y = (R^T (x - t)) / s``;
- ``pose/R.npy`` ``(F, 3, 3)`` float64, ``pose/t.npy`` ``(F, 3)`` float64 mm,
  ``pose/scale.npy`` ``(F,)``: the head pose, ``world = s R canonical + t`` (the
  simulator's ``head_R`` / ``head_t`` convention), kept for pose-aware training;
- ``residual.npy`` ``(F,)`` float64 mm: per frame, the stable-weighted RMS distance of the
  aligned frame to the subject's reference; ``stable_weights.npy`` ``(V,)`` float32;
  ``reference.npy`` ``(V, 3)`` float32 mm: the subject's reference shape in the canonical
  frame;
- QA figures: pose curves over time, the stable weights on the template, the residual per
  frame.

Method (docs/align.md): stable-region weights from the template's expression blendshape
deltas (vertices the expressions barely move); each of up to ``reference_frames`` frames
fitted to the template's neutral on them, their per-vertex median the subject's reference
(its own shape), placed once in the template's frame by a robust fit of the whole head
above the chin (``placement``); then every frame fitted to that reference.  Each
fit is a weighted Umeyama (1991) similarity / rigid transform inside a Huber IRLS.

Layout: this module holds the :class:`Config`, :data:`VERSION` and the stage declaration;
``run.py`` the orchestration; ``fit.py`` the fits and the stable weights; ``qa.py`` the QA;
the template input through :func:`capture_pipeline.exchange.template.template_from_raw`.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Input, Raw, Stage, field_doc
from stages.align.run import run

#: Part of every action key; what each value changed: docs/align.md, "Versions".
VERSION = "1"


@dataclass(frozen=True)
class Config:
    """Align stage options."""

    scale: bool = field_doc(False, "fit a scale per frame (similarity) as well; off: the rig "
                                   "is metric, and a scale would absorb the head's own size")
    stable_sigma_mm: float = field_doc(0.3, "stable weight exp(-0.5 (m / this)^2), m the largest "
                                            "displacement any template expression gives the "
                                            "vertex (ICT: 10% of the tracked vertices move "
                                            "< 0.5 mm, the scalp and back of the head); on the "
                                            "ground-truth test 0.3 mm gives 0.0003 deg / "
                                            "0.0007 mm mean pose error, 1 mm 0.05 deg / 0.1 mm")
    below_chin: bool = field_doc(False, "keep the vertices below the chin landmark (the neck) "
                                        "in the stable region: a real neck turns against "
                                        "the skull")
    huber_c: float = field_doc(1.345, "Huber threshold in robust standard deviations of the "
                                      "residuals (1.345: 95% efficiency on Gaussian noise)")
    huber_min_mm: float = field_doc(0.001, "floor of the Huber threshold (mm), about the float32 "
                                           "resolution of mm coordinates at 100 mm; a 5 um "
                                           "floor doubled the ground-truth test's pose error")
    iterations: int = field_doc(20, "IRLS iterations per fit at most (it stops when the "
                                    "transform moves < 1e-9 mm)")
    reference_frames: int = field_doc(120, "frames, evenly spread, whose template fits make "
                                           "the subject's reference (per-vertex median)")
    placement: str = field_doc("head", "how the subject's reference is placed in the template's "
                                       "frame, once: 'head' by a robust fit of the whole tracked "
                                       "head above the chin, 'stable' as the stable-region fits "
                                       "left it; on six simulated identities the placement is "
                                       "off their true head frame by 0.1-2.8 deg ('head') or "
                                       "0.5-4.8 deg ('stable'): their shapes are not the template's")

    def __post_init__(self) -> None:
        if not self.stable_sigma_mm > 0 or not self.huber_c > 0 or self.huber_min_mm < 0:
            raise ValueError(f"stable_sigma_mm and huber_c must be > 0 and huber_min_mm >= 0, got "
                             f"{self.stable_sigma_mm}, {self.huber_c}, {self.huber_min_mm}")
        if self.placement not in ("head", "stable"):
            raise ValueError(f"placement must be 'head' or 'stable', got {self.placement!r}")
        if self.iterations < 0 or self.reference_frames < 1:
            raise ValueError(f"iterations must be >= 0 and reference_frames >= 1, got "
                             f"{self.iterations}, {self.reference_frames}")


register(Stage(
    name="align", level="subject",
    inputs=(Input("meshes", sources=("import_meshes", "track")), Raw("template", optional=True)),
    config=Config, version=VERSION, run=run,
    doc="meshes rigidly aligned to the template's canonical frame; head pose and residuals kept",
    module=__name__))
