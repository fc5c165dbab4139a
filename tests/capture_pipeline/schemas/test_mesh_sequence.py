"""The mesh_sequence artifact (capture_pipeline.schemas.mesh_sequence): what the writers put
in a Result the reader gives back, and both sides refuse a bad topology on one line."""

from __future__ import annotations

import io

import numpy as np
import pytest

from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import InputError
from capture_pipeline.schemas.mesh_sequence import MeshSequence, validate_topology, write_topology, write_vertices


class _View:
    """A Result read back as an artifact view (attrs, arrays by member name)."""

    def __init__(self, *results: Result):
        self.attrs = results[-1].attrs
        self._m = {k: v for r in results for k, v in r._members.items()}

    def array(self, name: str) -> np.ndarray:
        return np.load(io.BytesIO(self._m[name]["data"]))


def _quad():
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uvs = np.array([[0.1, 0.1], [0.4, 0.1], [0.4, 0.4], [0.1, 0.4]], np.float32)
    return faces, uvs, faces.copy()


def test_round_trip():
    """Vertices of 5 frames in chunks of 2 and the topology come back as written (float32
    mm, int64 indices), with the producer's own attrs kept; a sequence starting at capture
    frame 7 is addressed by capture frame through ``vertices_at``."""
    faces, uvs, fu = _quad()
    rng = np.random.default_rng(0)
    verts = rng.normal(0, 10, (5, 4, 3))
    chunks = []
    for start in (0, 2, 4):
        r = Result(schema="mesh_sequence")
        write_vertices(r, start, verts[start:start + 2])
        chunks.append(r)
    top = Result(schema="mesh_sequence")
    write_topology(top, faces, uvs, fu, n_frames=5, n_vertices=4, chunk_frames=2, first_frame=7, udim_tiles=[1, 1])
    assert top.attrs == {"n_frames": 5, "n_vertices": 4, "chunk_frames": 2, "first_frame": 7, "udim_tiles": [1, 1]}
    assert sorted(top._members) == ["face_uvs.npy", "faces.npy", "uvs.npy"]
    ms = MeshSequence(_View(*chunks, top))
    assert ms.faces.dtype == np.int64 and np.array_equal(ms.faces, faces)
    assert np.array_equal(ms.uvs, uvs) and np.array_equal(ms.face_uvs, fu)
    for f in range(5):
        assert np.array_equal(ms.vertices(f), verts[f].astype(np.float32))
        assert np.array_equal(ms.vertices_at(7 + f), verts[f].astype(np.float32))   # by capture frame
    assert ms.first_frame == 7
    with pytest.raises(InputError, match=r"meshes: frame 5 outside 0..4"):
        ms.vertices(5)
    with pytest.raises(InputError, match=r"meshes: capture frame 6 outside the sequence's frames 7..11"):
        ms.vertices_at(6)


def test_bad_topology_is_refused_on_both_sides():
    faces, uvs, fu = _quad()
    with pytest.raises(InputError, match=r"meshes: uvs must be packed into \[0, 1\]\^2"):
        write_topology(Result(schema="mesh_sequence"), faces, uvs + 1, fu, n_frames=1, n_vertices=4)
    with pytest.raises(InputError, match=r"meshes: faces index vertex 3 but the sequence has 3"):
        validate_topology(faces, uvs, fu, 3)
    with pytest.raises(InputError, match=r"must both be \(F, 3\) triangles"):
        validate_topology(faces, uvs, fu[:1], 4)
