"""track: an ingested capture on a calibrated rig -> one mesh per frame in the template's
fixed topology (issue 12; Topo4D-style: R. Li et al., "Topo4D: Topology-Preserving
Gaussian Splatting for High-Fidelity 4D Head Capture", ECCV 2024, here on a mesh and the CPU).

Inputs: ``ingest`` (frames through :class:`capture_pipeline.schemas.capture.FrameReader`),
``rig`` (``rig.json``), the template package (raw ``template`` folder, docs/template-format.md;
the bundled ICT head when unset); for synthetic captures optionally ``gt_tracking`` (the
simulator's ``gt/tracking.npz``), read by the QA alone (error per frame, heat map).  Per frame (``run.py``):

1. frame A (the first tracked frame): :func:`stages.track.register.register_frame`
   (FaceMesh landmarks triangulated, rigid + identity + expression fit), the same model
   fitted to the views' silhouettes (:func:`stages.track.silhouette.fit_silhouettes`), then a
   multi-view consensus refinement of the free vertices (:func:`stages.track.run.refine_reference`),
   and the subject's reference appearance (:func:`stages.track.photometric.reference_appearance`)
   that every later frame is matched against (the drift control); the take's eye closure
   (:mod:`stages.track.blink`, FaceMesh eye aspect ratio in the frontal views, calibrated per
   subject) measured once over the take, and per frame combined with the photometric
   closure of the eye openings (:func:`stages.track.run.photometric_closure`: the open and
   closed references are the patches of the first frames the landmarks call open / closed),
   which stands alone where FaceMesh finds no eye;
2. every later frame from the previous one: **blink initialisation** (the template's
   ``eyeBlink_L/R`` deltas, posed with the previous frame's head rotation, moved by the
   change of the closure weight), DIS optical flow elsewhere (:mod:`stages.track.flow`),
   the model prior of the lips and eyelids (:func:`stages.track.run.model_prediction`: frame
   A's mesh moved by the template's expressions fitted to that start), then the free-vertex
   photometric refinement (:func:`stages.track.photometric.refine`: rigid steps, then all
   vertices, the rigidity carried by the frame's rigid motion);
   a frame whose residual jumps (``divergence_ratio``) stops the run (:class:`TrackDivergence`).

Chunks carry their state (``Chunked(carry=True)``): chunk k starts from chunk k-1's last
mesh, so a killed run resumes at the last finished chunk with the same bytes.

Output (schema ``mesh_sequence``, what ``import_meshes`` writes, so texture consumes
either): ``faces.npy``, ``uvs.npy`` (packed into [0, 1]^2), ``face_uvs.npy``,
``vertices/<start:06d>.npy`` (n, V, 3) float32 mm; and per chunk ``pose/<start>.npy`` (n, 3,
4) float64 template-to-world ``[R | t]`` (mm) from a rigid fit of the stable regions,
``blink/<start>.npy`` (n, 2) the eye closure measured per frame (left, right: the landmark
weight and the photometric closure of the eye openings averaged; what the eyelids were set
to with ``blink_init``), ``residual/<start>.npy`` (n, 2) photometric residual per unit
visibility weight before and after the refinement, ``views/<start>.npy`` (n, C) float32 the
share of the tracked vertices each camera (attrs ``cameras``) saw; ``state/<start>.npz``
what the next chunk starts from. attrs: the mesh sequence's plus ``first_frame`` (capture
frame of mesh frame 0), ``cameras``, ``template``. The tracker reads nothing of ``gt/``.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.engine import registry
from capture_pipeline.engine.stage import Chunked, Input, Raw, Stage, field_doc
from capture_pipeline.errors import StageError
from capture_pipeline.thresholds import CHUNK_FRAMES, TRACK_DIVERGENCE_MIN_FRAMES, TRACK_DIVERGENCE_RATIO

#: Part of every action key.
VERSION = "5"


class TrackDivergence(StageError):
    """A frame's fit diverged (its photometric residual jumped): the run stops there."""


@dataclass(frozen=True)
class Config:
    """Track stage options."""

    frames: tuple = field_doc((), "capture frame range [A, B) to track (B exclusive); empty: "
                                  "the whole take. Mesh frame k is capture frame A + k (attrs first_frame)")
    chunk_frames: int = field_doc(CHUNK_FRAMES, "frames per chunk (a chunk resumes from its "
                                                "predecessor's last mesh)")
    max_width: int = field_doc(1024, "views wider than this are reduced by an integer factor "
                                     "(area average) before tracking: the issue sized the "
                                     "optimisation at 1024x750 (1/4 of the 4096x3000 sensor)")
    blink_init: bool = field_doc(True, "drive the eyelids by the measured eye closure before "
                                       "each frame's optimisation (False: the ablation)")
    flow_init: bool = field_doc(True, "start each frame from the previous mesh moved by DIS "
                                      "optical flow (31 ms a view; 0.065 mm median on speech)")
    levels: tuple = field_doc(((1, 24), (0, 4)), "(pyramid level, Gauss-Newton iterations) of "
                                                 "the per-frame refinement, coarse to fine")
    temporal_weight: float = field_doc(0.8, "share of the previous frame's appearance in each "
                                            "target colour (the rest: frame A's, the anchor)")
    rigidity: float = field_doc(0.1, "cotangent-Laplacian rigidity against the previous frame")
    isometry: float = field_doc(0.02, "relative edge-length term against the previous frame")
    prior_weight: float = field_doc(0.03, "pull of the prior regions' vertices towards frame A's "
                                          "mesh moved by the template's expressions and a rigid "
                                          "motion fitted to the flow-initialised frame (0: none); "
                                          "on the speech capture's 30 frames the lips' motion p95 "
                                          "1.88 -> 1.23 mm, the eyelids' on blink frames 1.95 -> "
                                          "1.15 mm; over the whole tracked surface it biased the "
                                          "rest (0.39 -> 0.96 mm mean from the true frame A)")
    prior_regions: tuple = field_doc(("lips", "eyelid_L", "eyelid_R"),
                                     "regions the prior pulls: those few views see, whose motion "
                                     "outruns the flow")
    silhouette_iterations: int = field_doc(15, "Gauss-Newton iterations fitting frame A's pose, "
                                               "identity and expressions to the views' silhouettes "
                                               "after the landmark registration (0: none); measured "
                                               "8.4 -> 3.3 mm mean on the seed-100 capture")
    silhouette_expressions: bool = field_doc(False, "also fit the 53 expression weights to the "
                                                    "silhouettes (False: the landmark fit's held); "
                                                    "on the seed-100 capture fitting them moved the "
                                                    "lips 9 mm up: frame A 4.8 mm mean, lips 10.2, "
                                                    "against 3.2 and 4.5 held")
    reference_rounds: int = field_doc(1, "multi-view consensus rounds refining frame A's "
                                         "registered mesh (0: the registration as is; measured "
                                         "3.7 -> 3.45 mm for the first round, ~10 s, 3.40 after three)")
    reference_levels: tuple = field_doc(((3, 12), (2, 12), (1, 12)),
                                        "(level, iterations) of each consensus round")
    divergence_ratio: float = field_doc(TRACK_DIVERGENCE_RATIO,
                                        "a frame whose final residual exceeds this multiple "
                                        "of the take's median so far has diverged")
    divergence_min_frames: int = field_doc(TRACK_DIVERGENCE_MIN_FRAMES,
                                           "frames tracked before the divergence test applies")
    qa_frame: int = field_doc(-1, "frame whose wireframes the QA draws (-1: the middle)")

    def __post_init__(self) -> None:
        if self.frames and (len(self.frames) != 2 or not all(isinstance(v, int) for v in self.frames)
                            or not 0 <= self.frames[0] < self.frames[1]):
            raise ValueError(f"frames must be empty or [A, B] with integers 0 <= A < B, got {list(self.frames)}")
        if self.chunk_frames < 2 or self.max_width < 64:
            raise ValueError("chunk_frames must be >= 2 and max_width >= 64")
        if not self.levels or any(len(lv) != 2 or lv[0] < 0 or lv[1] < 0 for lv in self.levels):
            raise ValueError(f"levels must be (level >= 0, iterations >= 0) pairs, got {list(self.levels)}")
        if self.divergence_ratio <= 1:
            raise ValueError("divergence_ratio must be > 1")


from stages.track.run import finalize, n_frames, run_chunk  # noqa: E402  (run imports Config's module)

# the package has a ``register`` module (frame-A registration): the registry is named in full
registry.register(Stage(
    name="track", level="subject",
    inputs=(Input("ingest"), Input("rig", sources=("calibrate", "import_rig")), Raw("template", optional=True),
            Raw("gt_tracking", optional=True)),
    config=Config, version=VERSION,
    chunked=Chunked(n_frames=n_frames, run_chunk=run_chunk, finalize=finalize, chunk_frames=CHUNK_FRAMES,
                    carry=True),
    yields_to=("import_meshes",),
    doc="4D tracking: one mesh per frame in the template's topology (mesh_sequence)", module=__name__))
