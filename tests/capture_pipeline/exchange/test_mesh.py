"""Round trip of the OBJ writer/reader with separate position and UV indices."""

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange.mesh import read_obj, write_obj


def _seam_mesh():
    # two triangles sharing an edge whose UVs are split (a seam): 4 positions, 6 UVs
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 1.5]], np.float32)
    f = np.array([[0, 1, 2], [1, 3, 2]], np.int32)
    t = np.array([[0, 0], [.5, 0], [0, .5], [.6, .1], [.9, .5], [.6, .5]], np.float32)
    ft = np.array([[0, 1, 2], [3, 4, 5]], np.int32)
    return v, f, t, ft


def test_obj_roundtrip_with_separate_uv_indices():
    v, f, t, ft = _seam_mesh()
    data = write_obj(v, f, t, ft, header="test mesh")
    assert b"f 1/1 2/2 3/3" in data and b"f 2/4 4/5 3/6" in data
    m = read_obj(data)
    np.testing.assert_allclose(m.vertices, v, atol=1e-5)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_allclose(m.uvs, t, atol=1e-6)
    np.testing.assert_array_equal(m.face_uvs, ft)
    assert write_obj(m.vertices, m.faces, m.uvs, m.face_uvs, header="test mesh") == data


def test_obj_without_uvs_and_quads_are_fan_triangulated():
    v, f, _, _ = _seam_mesh()
    m = read_obj(write_obj(v, f))
    assert m.uvs is None and m.face_uvs is None
    np.testing.assert_array_equal(m.faces, f)
    quad = b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"
    np.testing.assert_array_equal(read_obj(quad).faces, [[0, 1, 2], [0, 2, 3]])


def test_obj_bad_index_is_input_error():
    with pytest.raises(InputError, match="bad.obj: face index out of range"):
        read_obj(b"v 0 0 0\nv 1 0 0\nf 1 2 9\n", name="bad.obj")
