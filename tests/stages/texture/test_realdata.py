"""Texturing real photographs (issue 15, items 9-16): unit and frame slips caught before
texturing, no NaN in JSON, stage settings from standalone commands, stills without
audio, QA crops from the layout, the numba cache, the texel map only when asked.

Capture: the simulator's head, 4 cameras at 1/32 of 4096x3000 (128x94 px), 1 frame,
textured at 512 (tiny, cached by content under .cache/fixtures)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import InputError
from capture_pipeline.store import Store

OV = {"texture": {"resolution": 512, "write_preview": False}}
SYNTH = dict(frames=1, scale=0.03125, cameras=4, seed=3, texture_size=256)


def _synth(**kw):
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**{**SYNTH, "audio": speech_wav(), **kw})


def _raws(root: Path, **kw) -> dict:
    return {"capture": root / "capture", "rig_dir": root / "gt" / "rig.json",
            "meshes": root / "gt" / "meshes", **kw}


def _rig(root: Path):
    from capture_pipeline.schemas.rig import parse_rig

    rig = json.loads((root / "gt" / "rig.json").read_text())
    for c in rig["cameras"].values():  # the simulator's rig has a response, not a correction
        c.setdefault("colour_matrix", np.eye(3, 4).tolist())
    return list(parse_rig(rig).values())


def _vertices(root: Path) -> np.ndarray:
    from capture_pipeline.exchange.mesh import read_obj

    p = root / "gt" / "meshes" / "000000.obj"
    return np.asarray(read_obj(p.read_bytes(), p.name).vertices, np.float64)


@pytest.fixture(scope="module")
def root():
    return _synth()


# ---------------------------------------------------------------- 9: unit and frame slips

def test_the_exact_mesh_projects_into_two_views(root):
    """The simulator's mesh, where the rig looks: every vertex lies in front of every
    camera and (no occlusion test) at least 95% inside two or more of the 4 views."""
    from stages.texture.placement import check_placement, views_per_vertex

    P, cams = _vertices(root), _rig(root)
    inside, front, foot = views_per_vertex(P, cams)
    assert (front == len(cams)).all() and foot > 0.2
    assert check_placement(P, cams, 0.25, 0) >= 0.95
    assert (inside >= 2).mean() >= 0.95


def test_a_mesh_in_metres_names_the_unit_factor(root):
    """The same mesh scaled about the origin by 1/1000 (a mesh in metres read as mm; the
    simulator's head is at the origin, so it still projects, into a fraction of a pixel):
    InputError naming its footprint and the factor that fixes it, scale_to_mm=1000; by
    1000 (mesh in mm, rig in metres; the cameras inside it): the fraction that projects
    and scale_to_mm=0.001."""
    from stages.texture.placement import check_placement

    P, cams = _vertices(root), _rig(root)
    with pytest.raises(InputError, match=r"meshes: frame 7: the mesh spans only 0\.\d\d% of an image "
                                         r"diagonal in its best view .*the mesh lies 1000x outside the rig's "
                                         r"scale \(smaller than the rig\): set import_meshes\.scale_to_mm=1000 "):
        check_placement(P / 1000, cams, 0.25, 7)
    with pytest.raises(InputError, match=r"meshes: frame 7: only \d+\.\d\d% of the mesh's vertices project "
                                         r"into two views .*1000x outside the rig's scale \(larger than the rig\): set "
                                         r"import_meshes\.scale_to_mm=0\.001 "):
        check_placement(P * 1000, cams, 0.25, 7)


def test_camera_to_world_poses_and_opengl_axes_are_named(root):
    """The rig's poses inverted (camera-to-world given as world-to-camera) and the
    cameras in OpenGL axes (y up, z back) are each named as the cause."""
    from capture_pipeline.schemas.rig import RigCamera
    from stages.texture.placement import check_placement

    P, cams = _vertices(root), _rig(root)
    inv = [RigCamera(c.id, c.K, c.dist, c.R.T, -c.R.T @ c.t, c.size, c.colour) for c in cams]
    with pytest.raises(InputError, match=r"poses look camera-to-world"):
        check_placement(P, inv, 0.25, 0)
    gl = np.diag([1.0, -1.0, -1.0])
    ogl = [RigCamera(c.id, c.K, c.dist, gl @ c.R, gl @ c.t, c.size, c.colour) for c in cams]
    with pytest.raises(InputError, match=r"OpenGL / Blender axes"):
        check_placement(P, ogl, 0.25, 0)


def test_a_mesh_elsewhere_says_where_it_and_the_cameras_are(root):
    """Moved 50 m away (no unit or axis slip explains it): the line gives the mesh's
    centre and size and the cameras' spread instead."""
    from stages.texture.placement import check_placement

    P, cams = _vertices(root), _rig(root)
    with pytest.raises(InputError, match=r"do not share a frame or units \(\d+% of the vertices in front of any "
                                         r"camera; mesh centre \[49\d\d\d\.0, .*cameras \d+ mm from their centre"):
        check_placement(P + [50000.0, 0, 0], cams, 0.25, 0)


def test_unit_slip_fails_the_stage_before_texturing(root, tmp_path):
    """Through the stage: import_meshes.scale_to_mm = 1000 on the mm meshes fails texture
    with the one line naming scale_to_mm=0.001; nothing of the texture is stored."""
    store = Store(str(tmp_path / "store"))
    with pytest.raises(InputError, match=r"set import_meshes\.scale_to_mm=0\.001"):
        run_stage("texture", _raws(root), store,
                  overrides={**OV, "import_meshes": {"scale_to_mm": 1000.0}})
    assert store.get_ref("subject/adhoc/texture") is None


def test_no_nan_or_inf_reaches_qa_json(root, tmp_path):
    """QA of a frame whose planes hold an inf (half-float overflow) or a NaN texel inside
    an island, elsewhere a flat 0.5: the interior step is then not finite and is stored
    as null (an inf interior step made json.dumps raise before); finite_json maps NaN/inf to None through
    nested containers and numpy scalars to Python numbers."""
    from capture_pipeline.engine.stage import Result
    from capture_pipeline.geometry.texel_map import build_texel_map
    from capture_pipeline.schemas.mesh_sequence import MeshSequence
    from stages.texture.qa import finite_json, qa_frame

    assert finite_json({"a": [np.float32(np.nan), 1.5, (np.inf, -np.inf)], "b": np.int64(3)}) == \
        {"a": [None, 1.5, [None, None]], "b": 3}
    ms_view = run_stage("import_meshes", {"meshes": root / "gt" / "meshes"}, Store(str(tmp_path / "store")))
    ms = MeshSequence(ms_view)
    R = 256
    tm = build_texel_map(ms.uvs, ms.face_uvs, R, 4)
    inside = tm.scatter(np.asarray(tm.inside, bool), fill=False)
    r, c = np.argwhere(inside[1:-1, 1:-1] & inside[:-2, 1:-1] & inside[2:, 1:-1]
                       & inside[1:-1, :-2] & inside[1:-1, 2:])[0] + 1
    for bad in (np.inf, np.nan):  # one texel inside an island: its steps are inf / NaN
        planes = np.full((4, R, R), 0.5, np.float16)
        planes[3] = 1
        planes[:3, r, c] = bad
        res = Result(schema="texture")
        qa_frame(res, planes, tm, inside, ms, 0)
        doc = json.loads(res._members["qa/frame.json"]["data"])
        assert doc["interior_step"] is None, bad
        assert doc["frame"] == 0 and all(v is None or np.isfinite(v) for v in doc["seam"].values()), bad


# ---------------------------------------------------------------- 10: STAGE.KEY settings

@pytest.mark.parametrize("item", ["import_meshes.scale_to_mm=1000", "scale_to_mm=1000"])
def test_texture_command_sets_the_stages_it_runs(root, tmp_path, item):
    """`capture-pipeline texture ... --set import_meshes.scale_to_mm=1000` (and the plain
    key, which only import_meshes has) reach import_meshes: the mm meshes become 1000x too
    large and the placement check fails with its one line (exit 2) instead of "unknown key"."""
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "capture_pipeline.cli", "texture", str(root / "capture"),
                        "--rig", str(root / "gt" / "rig.json"), "--meshes", str(root / "gt" / "meshes"),
                        "--out", str(tmp_path / "out"), "--store", str(tmp_path / "store"),
                        "--resolution", "512", "--set", item], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=600)
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error: ")]
    assert p.returncode == 2, p.stdout + p.stderr
    assert len(lines) == 1 and "set import_meshes.scale_to_mm=0.001" in lines[0], p.stderr
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- 11: stills without audio

def test_capture_without_audio_through_texture(root, tmp_path):
    """The capture without its audio.wav: texture refuses it by default (the ingest line
    naming the setting), and with --set ingest.audio=optional textures it to the same
    texture bytes as the capture with audio."""
    import shutil

    from capture_pipeline.engine.standalone import COMMAND_LINE

    cap = tmp_path / "stills"
    shutil.copytree(root / "capture", cap)
    (cap / "audio.wav").unlink()
    store = Store(str(tmp_path / "store"))
    with pytest.raises(InputError, match=r"audio.wav: audio file missing \(a capture without audio: set "
                                         r"ingest.audio = \"optional\"\)"):
        run_stage("texture", _raws(root, capture=cap), store, overrides=OV)
    still = run_stage("texture", _raws(root, capture=cap), store,
                      overrides={**OV, COMMAND_LINE: {"ingest.audio": "optional"}})
    ref = run_stage("texture", _raws(root), store, overrides=OV)
    assert still.bytes("textures/000000.exr") == ref.bytes("textures/000000.exr")


def test_export_refuses_a_subject_without_audio():
    """The export's plan names the subject whose capture was ingested without audio, in one
    line, before reading anything else of it."""
    from capture_pipeline.engine.stage import Inputs
    from stages.export import Config
    from stages.export.run import plans

    class View:
        def __init__(self, members):
            self._m = members

        def members(self):
            return list(self._m)

    ins = Inputs({"meshes/s1": View([]), "textures/s1": View([]),
                  "capture/s1": View(["index.json", "capture.json"])})
    with pytest.raises(InputError, match=r"^export: subject 's1': its capture has no audio \(ingested with "
                                         r"ingest.audio = \"optional\"\); .*leave the subject out$"):
        plans(ins, Config())


# ---------------------------------------------------------------- 15: texel map only when asked

def test_texel_map_written_only_when_asked(root, tmp_path):
    """`capture-pipeline texture ... --out OUT` writes the textures but not the shared
    texel map (its manifest still lists the reference); `--texel-map` writes it too, and
    it is the map the stage used: its resolution, and its texels those of
    geometry.texel_map for the layout."""
    import os
    import subprocess
    import sys

    from capture_pipeline.geometry.texel_map import build_texel_map
    from capture_pipeline.schemas.mesh_sequence import MeshSequence
    from tests.conftest import ROOT

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    args = [sys.executable, "-m", "capture_pipeline.cli", "texture", str(root / "capture"),
            "--rig", str(root / "gt" / "rig.json"), "--meshes", str(root / "gt" / "meshes"),
            "--store", str(tmp_path / "store"), "--resolution", "512"]
    p = subprocess.run(args + ["--out", str(tmp_path / "a")], capture_output=True, text=True, env=env,
                       cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    a = tmp_path / "a"
    assert (a / "textures" / "000000.exr").is_file() and not (a / "texel_map.npz").exists()
    assert "texel_map.npz" in json.loads((a / "manifest.json").read_text())["members"]
    p = subprocess.run(args + ["--out", str(tmp_path / "b"), "--texel-map"], capture_output=True, text=True,
                       env=env, cwd=ROOT, timeout=600)
    assert p.returncode == 0 and "cache hit" in p.stdout, p.stdout + p.stderr
    with np.load(tmp_path / "b" / "texel_map.npz") as z:
        texel = z["texel"]
    ms = MeshSequence(run_stage("import_meshes", {"meshes": root / "gt" / "meshes"}, Store(str(tmp_path / "store"))))
    assert np.array_equal(texel, build_texel_map(ms.uvs, ms.face_uvs, 512, 4).texel)


# ---------------------------------------------------------------- 13: QA crops from the layout

def _squares(boxes):
    """Each box (u0, v0, u1, v1) as one UV island of two triangles (faces = face_uvs)."""
    uvs, fu = [], []
    for u0, v0, u1, v1 in boxes:
        k = len(uvs)
        uvs += [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        fu += [(k, k + 1, k + 2), (k, k + 2, k + 3)]
    return np.asarray(uvs, np.float32), np.asarray(fu, np.int32)


def test_crops_of_a_layout_without_regions_are_its_largest_islands():
    """Four square islands of areas 0.25, 0.04, 0.09, 0.01 (not the template's layout): the
    crops are island1..3 = the squares of area 0.25, 0.09, 0.04, in that order, each centred
    on one of its two triangles' centroids (both are equally near the square's centre):
    (u0 + 2w/3, v0 + w/3) or (u0 + w/3, v0 + 2w/3)."""
    from stages.texture.qa import crop_centres, uv_islands

    boxes = [(0.0, 0.0, 0.5, 0.5), (0.6, 0.0, 0.8, 0.2), (0.6, 0.6, 0.9, 0.9), (0.0, 0.9, 0.1, 1.0)]
    uvs, fu = _squares(boxes)
    assert uv_islands(uvs, fu).tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    got = crop_centres(fu.copy(), uvs, fu)
    assert list(got) == ["island1", "island2", "island3"]
    for k, (u0, v0, u1, _) in zip(got, (boxes[0], boxes[2], boxes[1])):
        w = u1 - u0
        near = [np.hypot(got[k][0] - a, got[k][1] - b) for a, b in
                ((u0 + 2 * w / 3, v0 + w / 3), (u0 + w / 3, v0 + 2 * w / 3))]
        assert min(near) < 1e-6, (k, got[k])


def test_crops_of_the_template_layout_lie_on_their_regions(root, tmp_path):
    """The template's layout (the simulator's meshes): crops eye, lips, cheek, each centred
    on a face of its region (eyelid_L, lips, face: the region of the texel at the centre);
    through the stage's QA they are written as qa/crops/<name>.npy."""
    from capture_pipeline.engine.stage import Result
    from capture_pipeline.exchange.template import default_template
    from capture_pipeline.geometry.texel_map import build_texel_map
    from capture_pipeline.schemas.mesh_sequence import MeshSequence
    from stages.texture.qa import crop_centres, qa_frame

    t = default_template()
    c = crop_centres(t.faces, t.uvs, t.face_uvs)
    assert list(c) == ["eye", "lips", "cheek"]
    R = 1024
    tm = build_texel_map(t.uvs, t.face_uvs, R, 0)
    tri = tm.scatter(np.asarray(tm.tri, np.int64), fill=-1)
    for name, region in (("eye", "eyelid_L"), ("lips", "lips"), ("cheek", "face")):
        u, v = c[name]
        f = tri[int((1 - v) * R), int(u * R)]
        assert f >= 0 and (t.regions[t.faces[f]] == t.region_names.index(region)).all(), name
    ms = MeshSequence(run_stage("import_meshes", {"meshes": root / "gt" / "meshes"}, Store(str(tmp_path / "s"))))
    tm = build_texel_map(ms.uvs, ms.face_uvs, 512, 4)
    planes = np.ones((4, 512, 512), np.float16)
    res = Result(schema="texture")
    qa_frame(res, planes, tm, tm.scatter(np.asarray(tm.inside, bool), fill=False), ms, 0)
    crops = sorted(m for m in res._members if m.startswith("qa/crops/"))
    assert crops == ["qa/crops/cheek.npy", "qa/crops/eye.npy", "qa/crops/lips.npy"]
