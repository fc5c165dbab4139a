"""import_meshes: an external per-frame mesh sequence (OBJ/PLY files) -> ``mesh_sequence``.

Input: a raw folder of per-frame meshes named by 6-digit frame number, ``000000.obj``,
``000001.obj``, ... (or ``.ply``), frames 0..N-1 without gaps, world millimetres, all in
one topology with texture coordinates (on the first frame at least; later frames'
UVs, when present, must equal the first's).

Output (schema ``mesh_sequence`` v1, written and checked by
:mod:`capture_pipeline.schemas.mesh_sequence`): ``faces.npy`` (F, 3) int32, ``uvs.npy``
(T, 2) float32 packed into [0, 1]^2 (:func:`capture_pipeline.geometry.uv.pack_udim` when
they span several UDIM tiles), ``face_uvs.npy`` (F, 3) int32, ``vertices/<start:06d>.npy``
(n, V, 3) float32 mm per chunk of 60 frames; attrs ``n_frames``, ``n_vertices``,
``chunk_frames``, ``udim_tiles``.  Any frame whose topology differs from frame 0's is named in a
one-line InputError.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Chunked, Raw, Stage, field_doc
from capture_pipeline.thresholds import CHUNK_FRAMES
from stages.import_meshes.run import finalize, n_frames, run_chunk

VERSION = "2"


@dataclass(frozen=True)
class Config:
    """import_meshes options."""

    scale_to_mm: float = field_doc(1.0, "multiply vertex positions by this to get millimetres "
                                        "(10 for centimetre meshes, 1000 for metres)")


register(Stage(
    name="import_meshes", level="subject", inputs=(Raw("meshes"),), config=Config,
    version=VERSION,
    chunked=Chunked(n_frames=n_frames, run_chunk=run_chunk, finalize=finalize,
                    chunk_frames=CHUNK_FRAMES),
    doc="per-frame OBJ/PLY meshes (one topology, with UVs) -> mesh_sequence", module=__name__))
