"""import_meshes: an external OBJ/PLY sequence -> mesh_sequence (ground truth: the
synthetic capture's gt/meshes against gt/tracking.npz), UDIM packing, one-line errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import InputError
from capture_pipeline.exchange.mesh import write_obj
from capture_pipeline.store import Store
from tests.conftest import store_snapshot


@pytest.fixture
def store(tmp_path):
    return Store(str(tmp_path / "store"))


def _quad_sequence(folder: Path, n: int = 3, uv_shift=(0.0, 0.0), skip=(), bad=None) -> Path:
    """A 4-vertex, 2-triangle mesh moving along x; its two triangles' UVs in tiles (0, 0)
    and (1, 0) (UDIM 1001 and 1002) unless shifted."""
    folder.mkdir(parents=True, exist_ok=True)
    v0 = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [1.1, 0.1], [1.9, 0.9], [1.1, 0.9]]) + uv_shift
    fu = np.array([[0, 1, 2], [3, 4, 5]])
    for k in range(n):
        if k in skip:
            continue
        v, ff = v0 + [k, 0, 0], f
        if bad == k:
            v, ff = v0[:3] + [k, 0, 0], f[:1]
        (folder / f"{k:06d}.obj").write_bytes(write_obj(v, ff, uv, fu if bad != k else fu[:1]))
    return folder


def test_ground_truth_sequence(tmp_path, store):
    """The synthetic capture's gt/meshes (OBJ, 5 decimals) import to gt/tracking.npz's
    vertices within 1e-4 mm, in the template's faces and (already packed) UVs."""
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    root = cached_synth(frames=3, scale=0.125, cameras=12, seed=0, audio=speech_wav(), texture_size=512)
    v = run_stage("import_meshes", {"meshes": root / "gt" / "meshes"}, store)
    tr = np.load(root / "gt" / "tracking.npz")
    tpl = np.load(root / "gt" / "template" / "template.npz")
    verts = v.array("vertices/000000.npy")
    assert verts.dtype == np.float32 and verts.shape == tr["vertices"].shape
    assert np.abs(verts - tr["vertices"]).max() < 1e-4
    assert np.array_equal(v.array("faces.npy"), tpl["faces"])
    assert np.array_equal(v.array("face_uvs.npy"), tpl["face_uvs"])
    assert np.abs(v.array("uvs.npy") - tpl["uvs"]).max() < 1e-5
    assert v.attrs["n_frames"] == 3 and v.attrs["n_vertices"] == tr["vertices"].shape[1]
    assert v.attrs["udim_tiles"] == [1, 1]


def test_udim_packing_and_units(tmp_path, store):
    """UVs spanning tiles 1001-1002 are packed side by side (u' = u / 2, v' = v); with
    scale_to_mm = 10 (centimetre meshes) positions come out in mm."""
    seq = _quad_sequence(tmp_path / "seq")
    v = run_stage("import_meshes", {"meshes": seq}, store, overrides={"import_meshes": {"scale_to_mm": 10.0}})
    uv = v.array("uvs.npy")
    assert v.attrs["udim_tiles"] == [2, 1]
    assert np.allclose(uv[:, 0], np.array([0.1, 0.9, 0.9, 1.1, 1.9, 1.1]) / 2, atol=1e-6)
    assert np.allclose(uv[:, 1], [0.1, 0.1, 0.9, 0.1, 0.9, 0.9], atol=1e-6)
    verts = v.array("vertices/000000.npy")
    assert verts.shape == (3, 4, 3) and np.allclose(verts[2, 1], [120, 0, 0])


def test_other_topology_names_the_frame(tmp_path, store):
    """A frame with fewer vertices/faces than frame 0: InputError naming that file."""
    seq = _quad_sequence(tmp_path / "seq", bad=2)
    with pytest.raises(InputError, match=r"000002.obj: 3 vertices, frame 0 \(000000.obj\) has 4: "
                                         r"all frames must share one topology"):
        run_stage("import_meshes", {"meshes": seq}, store)
    assert not store.refs()


def test_gap_in_numbering(tmp_path, store):
    """Frames 0, 1, 3: InputError naming the missing frame."""
    seq = _quad_sequence(tmp_path / "seq", n=4, skip=(2,))
    with pytest.raises(InputError, match=r"frame 000002 missing \(expected frames 000000..000003 without gaps\)"):
        run_stage("import_meshes", {"meshes": seq}, store)


def test_no_uvs_is_rejected(tmp_path, store):
    """Frame 0 without texture coordinates: InputError (the texture stage needs UVs)."""
    seq = tmp_path / "seq"
    seq.mkdir()
    (seq / "000000.obj").write_bytes(write_obj(np.eye(3), np.array([[0, 1, 2]])))
    with pytest.raises(InputError, match=r"frame 0 has no texture coordinates"):
        run_stage("import_meshes", {"meshes": seq}, store)


def test_rerun_is_a_cache_hit(tmp_path, store):
    """The same folder again: the same artifact and an unchanged store."""
    seq = _quad_sequence(tmp_path / "seq")
    a = run_stage("import_meshes", {"meshes": seq}, store)
    before = store_snapshot(tmp_path / "store")
    b = run_stage("import_meshes", {"meshes": seq}, store)
    assert a.id == b.id and store_snapshot(tmp_path / "store") == before
