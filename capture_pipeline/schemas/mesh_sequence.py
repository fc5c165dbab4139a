"""The ``mesh_sequence`` artifact (schema "mesh_sequence" v1): one topology, packed UVs and
the vertices of every frame.

Members: ``faces.npy (F, 3)`` int32 vertex indices; ``uvs.npy (T, 2)`` float32 packed
into [0, 1]^2 (:func:`capture_pipeline.geometry.uv.pack_udim`); ``face_uvs.npy (F, 3)``
int32 indices into the UVs; ``vertices/<start:06d>.npy (n, V, 3)`` float32 mm, one per
chunk of ``chunk_frames`` frames.  Attrs: ``n_frames``, ``n_vertices``, ``chunk_frames``,
``first_frame`` (the capture frame of sequence frame 0: a ``track`` run on frames A..B
starts at A; 0 when absent) and whatever the producer adds, e.g. ``import_meshes``'
``udim_tiles``.

Written by ``import_meshes``, ``track`` and ``align`` through :func:`write_vertices`
(per chunk) and :func:`write_topology` (in finalize); read by :class:`MeshSequence`.
:func:`validate_topology` and :func:`validate_vertices` are the one check of both sides
(an InputError naming the ``meshes`` input).
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.thresholds import CHUNK_FRAMES

SCHEMA = "mesh_sequence"


def vertices_member(start: int) -> str:
    """The member holding the vertices of the chunk starting at frame ``start``."""
    return f"vertices/{start:06d}.npy"


def validate_topology(faces: np.ndarray, uvs: np.ndarray, face_uvs: np.ndarray, n_vertices: int) -> None:
    """Faces and UV faces ``(F, 3)`` triangles, UVs ``(T, 2)`` packed into [0, 1]^2 with
    every UV index below ``T``, every vertex index below ``n_vertices``."""
    if faces.ndim != 2 or faces.shape[1] != 3 or face_uvs.shape != faces.shape:
        raise InputError(f"meshes: faces {faces.shape} and face_uvs {face_uvs.shape} "
                         "must both be (F, 3) triangles")
    if uvs.ndim != 2 or uvs.shape[1] != 2 or face_uvs.max() >= len(uvs):
        raise InputError(f"meshes: uvs {uvs.shape} must be (T, 2) with T > every face_uvs index")
    if uvs.min() < -1e-6 or uvs.max() > 1 + 1e-6:
        raise InputError("meshes: uvs must be packed into [0, 1]^2 "
                         "(see capture_pipeline.geometry.uv.pack_udim)")
    if faces.max() >= n_vertices:
        raise InputError(f"meshes: faces index vertex {int(faces.max())} but the sequence "
                         f"has {n_vertices} vertices per frame")


def validate_vertices(v: np.ndarray, start: int, n_vertices: int) -> None:
    """A chunk's vertices ``(n, n_vertices, 3)``."""
    if v.ndim != 3 or v.shape[1:] != (n_vertices, 3):
        raise InputError(f"meshes: frames {start}..{start + len(v) - 1} have vertices of shape "
                         f"{v.shape[1:]}, expected ({n_vertices}, 3): every frame must "
                         "be in the topology of the sequence's faces")


def write_vertices(res, start: int, vertices: np.ndarray) -> None:
    """A chunk's member: ``vertices (n, V, 3)`` mm of the frames from ``start``, as float32."""
    res.array(vertices_member(start), vertices.astype(np.float32), units="mm")


def write_topology(res, faces: np.ndarray, uvs: np.ndarray, face_uvs: np.ndarray, n_frames: int,
                   n_vertices: int, chunk_frames: int = CHUNK_FRAMES, first_frame: int = 0, **attrs) -> None:
    """The sequence's own members (faces, packed UVs, UV faces) and attrs; ``attrs`` adds
    the producer's own.  Checked with :func:`validate_topology` first."""
    validate_topology(faces, uvs, face_uvs, n_vertices)
    res.array("faces.npy", faces.astype(np.int32))
    res.array("uvs.npy", uvs.astype(np.float32), units="packed UV [0,1]^2")
    res.array("face_uvs.npy", face_uvs.astype(np.int32))
    res.attrs = {"n_frames": n_frames, "n_vertices": n_vertices, "chunk_frames": chunk_frames,
                 "first_frame": int(first_frame), **attrs}


class MeshSequence:
    """Read access to a ``mesh_sequence`` artifact (faces, packed UVs, chunked vertices);
    ``vertices(frame)`` by sequence frame, ``vertices_at(frame)`` by capture frame
    (``first_frame`` + sequence frame); the last chunk read is kept."""

    def __init__(self, view):
        self.view = view
        a = view.attrs
        self.n_frames = int(a["n_frames"])
        self.chunk_frames = int(a.get("chunk_frames", CHUNK_FRAMES))
        self.first_frame = int(a.get("first_frame", 0))
        self.faces = view.array("faces.npy").astype(np.int64)
        self.uvs = view.array("uvs.npy").astype(np.float32)
        self.face_uvs = view.array("face_uvs.npy").astype(np.int64)
        self.n_vertices = int(a.get("n_vertices", int(self.faces.max()) + 1))
        self._cache: tuple[int, np.ndarray] | None = None
        validate_topology(self.faces, self.uvs, self.face_uvs, self.n_vertices)

    def vertices(self, frame: int) -> np.ndarray:
        """``(V, 3)`` float32 mm of ``frame``."""
        if not 0 <= frame < self.n_frames:
            raise InputError(f"meshes: frame {frame} outside 0..{self.n_frames - 1}")
        start = frame // self.chunk_frames * self.chunk_frames
        if self._cache is None or self._cache[0] != start:
            v = self.view.array(vertices_member(start))
            validate_vertices(v, start, self.n_vertices)
            self._cache = (start, v)
        return self._cache[1][frame - start]

    def vertices_at(self, frame: int) -> np.ndarray:
        """``(V, 3)`` float32 mm of capture frame ``frame``."""
        if not self.first_frame <= frame < self.first_frame + self.n_frames:
            raise InputError(f"meshes: capture frame {frame} outside the sequence's frames "
                             f"{self.first_frame}..{self.first_frame + self.n_frames - 1}")
        return self.vertices(frame - self.first_frame)
