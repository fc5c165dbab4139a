"""Export: the training packages a speech-to-face trainer reads, for every subject together.

Dataset level (docs/export.md): inputs, per subject, the ``align`` stage's mesh sequence
(canonical frame, the template's topology, mm), the ``blend`` stage's textures
(``textures/<frame:06d>.exr``, linear RGB in the template's packed UV layout), the
``ingest`` index (``audio/audio_16k.npy``, float32 16 kHz from capture frame 0's instant);
and the template package (raw ``template`` in ``[dataset]``; the bundled ICT head by
default).  Output members (schema ``training_export`` v1), checked out as the package:

- ``textalker/<root>/<ID>/``, ``<root>`` = ``TexTalkData`` (seen IDs), ``TexTalkData_Val``,
  ``TexTalkData_TestB``: ``Records/enhanced_vocal.wav`` (16 kHz mono 16-bit PCM from frame
  ``000001``'s instant), ``Models/<f>/face_aligned.obj`` (the export surface in the
  template's vertex order with its exact ``vt``/``vn``), ``Models/<f>/diff.npy`` (frames
  2..N: float32 (512, 512, 3) UV motion map, ``(d - gmin) / (gmax - gmin)``),
  ``Textures_512/<f>/face.png`` (8-bit sRGB); ``<f>`` = ``%06d`` from ``000001`` at ``fps``,
  ``000001`` the subject's reference (neutral) frame;
- ``textalker/assets/``: ``template.obj``, ``stat_seq_diff_global.npy``,
  ``face_only_diff.npy``, ``uv_diff.txt`` for our template; ``textalker/splits.json``;
- ``vocaset/``: ``wav/<ID>_sentenceNN.wav``, ``vertices_npy/<ID>_sentenceNN.npy`` (T, 3V)
  float32 metres at 60 FPS, ``templates.pkl``, ``regions/{lve,fdd}.txt``, ``splits.json``;
- ``shards/<split>/shard-NNNNNN.tar`` + ``index.json`` (WebDataset windows, docs/shards.md);
- ``export.json`` (what was exported, per subject), QA figures (the motion map of a mid frame
  and its histogram, the wrinkle map, texture thumbnails) and tables (subjects, splits).

Chunked over the dataset's export frames (all subjects in sorted order, each chunk at most
``chunk_frames`` of them): chunks write the per-frame members (OBJ, motion map, texture) in
parallel; ``finalize`` writes audio, assets, splits, VOCASET and shards.  The motion maps'
dataset-wide ``gmin``/``gmax`` come from per-subject ranges memoised by content.

Layout: this module holds :class:`Config`, :data:`VERSION` and the stage declaration;
``run.py`` the orchestration; ``splits.py`` the split rule; ``vocaset.py`` the sentences and
the VOCASET files; ``qa.py`` the report; the TexTalker file formats are
:mod:`capture_pipeline.exchange.textalker`, the shards :mod:`capture_pipeline.exchange.shards`.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Chunked, Input, Raw, Stage, field_doc
from capture_pipeline.thresholds import CHUNK_FRAMES
from stages.export.run import finalize, n_frames, run_chunk

#: Part of every action key; what each value changed: docs/export.md, "Versions".
VERSION = "1"

#: Template regions whose vertices CodeTalker-style metrics use.
LIP_REGIONS = ("lips",)
UPPER_FACE_REGIONS = ("forehead", "temple_L", "temple_R", "nose_bridge", "eyelid_L", "eyelid_R")


@dataclass(frozen=True)
class Config:
    """Export stage options."""

    fps: int = field_doc(30, "frame rate of the TexTalker frames (every second capture frame at "
                             "30; TexTalker's loader assumes 30); 60 allowed")
    reference_frames: tuple = field_doc((), "per subject 'ID=frame': the capture frame that is "
                                            "000001 (the neutral the motion maps are measured "
                                            "from; the export starts there); default: the first "
                                            "frame of the subject's meshes")
    min_frames: int = field_doc(301, "fewest frames (at fps) a subject may have: TexTalker's Test-A "
                                     "rule trains the last ten IDs on their first half and crops "
                                     "180 frames")
    texture_size: int = field_doc(512, "Textures_512 width = height (their folder name says 512)")
    motion_size: int = field_doc(512, "diff.npy width = height (TexTalker's motion VQGAN reads 512)")
    val: tuple = field_doc((), "validation subject ids (own root TexTalkData_Val)")
    test_b: tuple = field_doc((), "unseen test subject ids (own root TexTalkData_TestB)")
    val_fraction: float = field_doc(0.0, "with no val list: this fraction of subjects, drawn by split_seed")
    test_b_fraction: float = field_doc(0.0, "with no test_b list: this fraction, drawn by split_seed")
    split_seed: int = field_doc(0, "seed of those draws")
    max_train_ids: int = field_doc(72, "most training IDs (TexTalker's style code is the ID index; "
                                       "their released model has 72)")
    vocaset: bool = field_doc(True, "write the VOCASET-layout package")
    vocaset_scale: float = field_doc(0.001, "vertex unit of the VOCASET package per mm (0.001: "
                                            "metres, VOCASET's and FLAME's unit)")
    silence_db: float = field_doc(35.0, "sentence cutting: a 10 ms frame this far below the "
                                        "loudest is silent")
    min_silence_s: float = field_doc(0.25, "sentence cutting: shortest silence that separates sentences")
    sentence_s: tuple = field_doc((1.0, 10.0), "shortest and longest sentence, seconds")
    shards: bool = field_doc(True, "write the WebDataset training shards")
    window: int = field_doc(100, "shard window, frames at fps")
    prev: int = field_doc(25, "frames of context before each window")
    stride: int = field_doc(0, "frames between window starts (0: window, no overlap)")
    shard_bytes: int = field_doc(1_000_000_000, "a new shard once this many bytes are reached")
    shard_payload: tuple = field_doc(("offsets", "textures"), "what a window holds beside its audio: "
                                                             "offsets (mesh offsets from 000001), "
                                                             "motion (UV motion maps), textures")
    shard_texture_size: int = field_doc(256, "texture size inside the shards")
    qa_frame: int = field_doc(-1, "export frame (from 1) whose motion and wrinkle maps the report "
                                  "shows; -1: the middle one")

    def __post_init__(self) -> None:
        if self.fps not in (30, 60):
            raise ValueError(f"fps must be 30 or 60, got {self.fps}")
        if self.min_frames < 2:
            raise ValueError(f"min_frames must be >= 2, got {self.min_frames}")
        for k in ("texture_size", "motion_size", "shard_texture_size"):
            if not 16 <= getattr(self, k) <= 4096:
                raise ValueError(f"{k} must be in 16..4096, got {getattr(self, k)}")
        if not 0 <= self.val_fraction < 1 or not 0 <= self.test_b_fraction < 1:
            raise ValueError("val_fraction and test_b_fraction must be in [0, 1)")
        if len(self.sentence_s) != 2 or not 0 < self.sentence_s[0] < self.sentence_s[1]:
            raise ValueError(f"sentence_s must be [min, max] seconds, got {list(self.sentence_s)}")
        if self.window < 1 or self.prev < 0 or self.stride < 0:
            raise ValueError("window must be >= 1, prev and stride >= 0")
        bad = set(self.shard_payload) - {"offsets", "motion", "textures"}
        if bad:
            raise ValueError(f"shard_payload: unknown {sorted(bad)}; expected offsets, motion, textures")
        for r in self.reference_frames:
            if not isinstance(r, str) or "=" not in r or not r.split("=", 1)[1].isdigit():
                raise ValueError(f"reference_frames: expected 'ID=frame' entries, got {r!r}")


register(Stage(
    name="export", level="dataset",
    inputs=(Input("meshes", sources=("align",), per_subject=True),
            Input("textures", sources=("blend",), per_subject=True),
            Input("capture", sources=("ingest",), per_subject=True),
            Raw("template", optional=True)),
    config=Config, version=VERSION,
    chunked=Chunked(n_frames=n_frames, run_chunk=run_chunk, finalize=finalize,
                    chunk_frames=CHUNK_FRAMES),
    doc="TexTalker package, VOCASET package, training shards (every subject together)",
    module=__name__))
