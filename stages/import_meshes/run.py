"""import_meshes' work: the folder's frame files, each mesh decoded and checked against
frame 0's topology, the vertices per chunk and the topology in finalize (written through
:mod:`capture_pipeline.schemas.mesh_sequence`)."""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import InputError
from capture_pipeline.geometry.uv import pack_udim, udim_tiles
from capture_pipeline.schemas import mesh_sequence
from capture_pipeline.thresholds import CHUNK_FRAMES

if TYPE_CHECKING:
    from stages.import_meshes import Config

_NAME = re.compile(r"^(?:.*/)?(\d{6})\.(obj|ply)$", re.IGNORECASE)


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray           # (V, 3) float64
    faces: np.ndarray              # (F, 3) int64
    uvs: np.ndarray | None         # (T, 2)
    face_uvs: np.ndarray | None    # (F, 3)


def frame_files(folder) -> list[str]:
    """The folder's frame files in frame order; checks names and contiguity."""
    found: dict[int, str] = {}
    for rel in folder.files():
        m = _NAME.match(rel)
        if not m:
            continue
        k = int(m.group(1))
        if k in found:
            raise InputError(f"{folder.location}: frame {k} given twice ({found[k]}, {rel})")
        found[k] = rel
    if not found:
        raise InputError(f"{folder.location}: no mesh files named <frame:06d>.obj|.ply")
    n = max(found) + 1
    missing = [k for k in range(n) if k not in found]
    if missing:
        raise InputError(f"{folder.location}: frame {missing[0]:06d} missing "
                         f"(expected frames 000000..{n - 1:06d} without gaps)")
    return [found[k] for k in range(n)]


def read_mesh(data: bytes, name: str) -> Mesh:
    """Decode an OBJ or PLY file into arrays (PLY via trimesh, per-vertex UVs)."""
    if name.lower().endswith(".obj"):
        from capture_pipeline.exchange.mesh import read_obj

        m = read_obj(data, name)
        return Mesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64),
                    None if m.uvs is None else np.asarray(m.uvs, np.float64),
                    None if m.face_uvs is None else np.asarray(m.face_uvs, np.int64))
    import trimesh

    try:
        tm = trimesh.load(io.BytesIO(data), file_type="ply", process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for bad files
        raise InputError(f"{name}: not a readable PLY mesh ({exc})") from None
    faces = np.asarray(tm.faces, np.int64)
    uv = getattr(tm.visual, "uv", None)
    uv = None if uv is None or len(uv) != len(tm.vertices) else np.asarray(uv, np.float64)
    return Mesh(np.asarray(tm.vertices, np.float64), faces, uv, None if uv is None else faces)


def _vertex_lines_fast(data: bytes, n_vertices: int, name: str) -> np.ndarray | None:
    """Vertices of an OBJ by a vectorised parse of its ``v`` lines (None if unusual)."""
    lines = [ln for ln in data.split(b"\n") if ln.startswith(b"v ")]
    if len(lines) != n_vertices:
        return None
    try:
        arr = np.array(b" ".join(ln[2:] for ln in lines).split(), dtype=np.float64)
    except ValueError:
        return None
    if arr.size != 3 * n_vertices:
        return None  # e.g. vertex colours on the v lines: take the full parser
    return arr.reshape(n_vertices, 3)


def _topology_block(data: bytes) -> bytes:
    return b"\n".join(ln.rstrip() for ln in data.split(b"\n") if ln.startswith((b"f ", b"vt ")))


class _Reference:
    """Frame 0's topology, against which every other frame is checked."""

    def __init__(self, folder, files: list[str]):
        self.name = files[0]
        data = folder.read_bytes(self.name)
        self.mesh = read_mesh(data, self.name)
        self.block = _topology_block(data) if self.name.lower().endswith(".obj") else None
        if self.mesh.uvs is None:
            raise InputError(f"{folder.location}/{self.name}: frame 0 has no texture "
                             "coordinates (the texture stage needs the template's UVs)")

    def vertices_of(self, folder, rel: str) -> np.ndarray:
        data = folder.read_bytes(rel)
        ref = self.mesh
        where = f"{folder.location}/{rel}"
        if self.block is not None and rel.lower().endswith(".obj") and _topology_block(data) == self.block:
            v = _vertex_lines_fast(data, len(ref.vertices), rel)
            if v is not None:
                return v
        m = read_mesh(data, rel)
        if len(m.vertices) != len(ref.vertices):
            raise InputError(f"{where}: {len(m.vertices)} vertices, frame 0 ({self.name}) has "
                             f"{len(ref.vertices)}: all frames must share one topology")
        if m.faces.shape != ref.faces.shape or not np.array_equal(m.faces, ref.faces):
            raise InputError(f"{where}: faces differ from frame 0 ({self.name}): all frames "
                             "must share one topology")
        if m.uvs is not None and (m.uvs.shape != ref.uvs.shape or m.face_uvs.shape != ref.face_uvs.shape
                                  or not np.array_equal(m.face_uvs, ref.face_uvs)
                                  or np.abs(m.uvs - ref.uvs).max() > 1e-5):
            raise InputError(f"{where}: texture coordinates differ from frame 0 ({self.name})")
        return m.vertices


def n_frames(inputs, cfg: Config) -> int:
    return len(frame_files(inputs["meshes"]))


def run_chunk(inputs, cfg: Config, frames: range) -> Result:
    folder = inputs["meshes"]
    files = frame_files(folder)
    ref = _Reference(folder, files)
    verts = np.stack([ref.vertices_of(folder, files[k]) for k in frames]) * cfg.scale_to_mm
    if not np.isfinite(verts).all():
        bad = frames.start + int(np.flatnonzero(~np.isfinite(verts).all(axis=(1, 2)))[0])
        raise InputError(f"{folder.location}/{files[bad]}: non-finite vertex positions")
    res = Result(schema=mesh_sequence.SCHEMA)
    mesh_sequence.write_vertices(res, frames.start, verts)
    return res


def finalize(inputs, cfg: Config, chunks: list) -> Result:
    folder = inputs["meshes"]
    files = frame_files(folder)
    ref = _Reference(folder, files)
    m = ref.mesh
    res = Result(schema=mesh_sequence.SCHEMA)
    u0, v0, nu, nv = udim_tiles(m.uvs)
    uvs = pack_udim(m.uvs) if (nu, nv) != (1, 1) or (u0, v0) != (0, 0) else m.uvs.astype(np.float32)
    mesh_sequence.write_topology(res, m.faces, uvs, m.face_uvs, n_frames=len(files),
                                 n_vertices=int(len(m.vertices)), chunk_frames=CHUNK_FRAMES,
                                 udim_tiles=[nu, nv])
    res.metric("n_frames", len(files), label="frames imported")
    res.metric("n_vertices", int(len(m.vertices)), label="vertices per frame")
    return res
