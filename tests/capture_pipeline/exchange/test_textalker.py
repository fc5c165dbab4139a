"""TexTalker's files (capture_pipeline.exchange.textalker) on the bundled ICT template and
on a hand mesh: the export surface and its UV check, OBJ text that reads back as the same
floats, the motion map against TexTalker's own steps from the files alone, the stat dict
as numpy 1.26 loads it, face_only_diff, uv_diff.txt and the wrinkle map."""

from __future__ import annotations

import re

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange import textalker as tk
from capture_pipeline.exchange.template import default_template
from capture_pipeline.geometry.face3d_raster import uv_claims
from capture_pipeline.schemas.template import Template


@pytest.fixture(scope="module")
def ict():
    return default_template()


@pytest.fixture(scope="module")
def surface(ict):
    return tk.export_surface(ict)


@pytest.fixture(scope="module")
def frames(surface):
    """Frame 1 (the neutral) and a frame 2 moved by a seeded 0.5 mm noise, float32."""
    rng = np.random.default_rng(3)
    first = surface.neutral
    frame = (first + rng.normal(0.0, 0.5, first.shape)).astype(np.float32)
    return first, frame


def _hand_template(uvs, faces, face_uvs, n_vertices) -> Template:
    """A tiny Template (only what export_surface reads is meaningful)."""
    V = n_vertices
    v = np.arange(V * 3, dtype=np.float32).reshape(V, 3) * np.float32(0.5)
    return Template(name="hand", vertices=v, faces=np.asarray(faces, np.int32), uvs=np.asarray(uvs, np.float32),
                    face_uvs=np.asarray(face_uvs, np.int32), tracked_mask=np.ones(V, bool),
                    regions=np.ones(V, np.int16), region_names=("scalp_neck", "face"),
                    landmarks68=np.zeros(68, np.int32), blink={}, albedo=np.zeros((4, 4, 3), np.uint8),
                    alpha=np.zeros((4, 4), np.uint8))


def _px_uv(x, y, size):
    return [x / (size - 1), 1.0 - y / (size - 1)]


def test_ict_surface_is_face_and_head_neck(ict, surface):
    """The ICT surface is its tracked mask = vertices 0..11247 (ICT parts face and
    head/neck; region labels there are the face's sub-regions and scalp_neck, vertex 11248
    starts inner_mouth), the 22288 triangles using only them, 11657 UVs in [0, 1]^2 that
    claim no texel twice at 512; the full mesh (eyeballs over the face) claims many twice
    and is refused."""
    assert surface.n_vertices == 11248 and ict.n_tracked == 11248
    np.testing.assert_array_equal(surface.vertex_index, np.arange(11248))
    names = list(ict.region_names)
    assert set(np.unique(ict.regions[:11248])) == {i for i, n in enumerate(names)
                                                   if n not in ("inner_mouth", "eye_socket_L", "eye_socket_R",
                                                                "eyeball_L", "eyeball_R")}
    assert names[ict.regions[11248]] == "inner_mouth"
    assert len(surface.faces) == 22288 and len(surface.vt) == 11657
    assert surface.vt.min() >= 0.0 and surface.vt.max() <= 1.0
    assert uv_claims(surface.vt, surface.faces_vt, 512).max() == 1
    assert (uv_claims(ict.uvs, ict.face_uvs, 512) > 1).sum() > 10000
    with pytest.raises(InputError, match="template ict: surface UVs overlap"):
        tk.export_surface(ict, mask=np.ones(ict.n_vertices, bool))


def test_face_obj_reads_back_the_same_floats(surface, frames):
    """face_obj parsed the way TexTalker does gives back every position as the float32
    value written (==, in float64), the template's UVs as the same floats, the faces and
    UV faces, and every template UV in the per-vertex sets of get_vertex_uvs."""
    _, frame = frames
    obj = tk.read_obj(tk.face_obj(frame, surface))
    assert np.array_equal(obj.vertices, frame.astype(np.float64))
    assert np.array_equal(obj.tex_coords, surface.vt.astype(np.float64))
    np.testing.assert_array_equal(obj.faces, surface.faces)
    np.testing.assert_array_equal(obj.uv_faces, surface.faces_vt)
    sets = tk.vertex_uv_sets(obj)
    assert len(sets) == surface.n_vertices
    assert set().union(*sets) == {tuple(r) for r in surface.vt.astype(np.float64).tolist()}


def test_four_decimal_uvs_would_fail(surface, frames):
    """vt written with 4 decimals are not the template's floats: their UV lookup by value
    finds no vertex (TexTalker's KeyError), so the full-precision writing is needed."""
    first, frame = frames
    template = tk.template_obj(surface)
    text = tk.face_obj(frame, surface)
    short = re.sub(r"^vt (\S+) (\S+)$", lambda m: f"vt {float(m[1]):.4f} {float(m[2]):.4f}", text, flags=re.M)
    assert not np.array_equal(tk.read_obj(short).tex_coords, surface.vt.astype(np.float64))
    stat = tk.read_stat_dict(tk.stat_dict(*tk.offset_range(frame.astype(np.float64) - first)))
    with pytest.raises(InputError, match="is not a UV of template.obj"):
        tk.textalker_diff_map(template, tk.face_obj(first, surface), short, stat, size=64)


def test_motion_map_equals_textalker_steps(surface, frames):
    """motion_map (vectorised, UVs coloured through vt_vertex) equals, bit for bit, the map
    TexTalker's render_diff_depth_global computes from the written files alone (parsed
    vertices, stat dict, UV lookup by float value); float32 (512, 512, 3) in [0, 1],
    background 0, and it survives npy_bytes / np.load unchanged."""
    first, frame = frames
    d = frame.astype(np.float64) - first.astype(np.float64)
    gmin, gmax = tk.offset_range(d)
    m = tk.motion_map(d, gmin, gmax, surface)
    assert m.shape == (512, 512, 3) and m.dtype == np.float32
    assert m.min() == 0.0 and m.max() <= 1.0 and (m[0, 0] == 0).all()
    ref = tk.textalker_diff_map(tk.template_obj(surface, "template.mtl"), tk.face_obj(first, surface),
                                tk.face_obj(frame, surface), tk.read_stat_dict(tk.stat_dict(gmin, gmax)))
    np.testing.assert_array_equal(m.view(np.uint32), ref.view(np.uint32))
    back = tk.read_npy(tk.npy_bytes(m))
    assert back.dtype == np.float32 and np.array_equal(back, m)


def test_motion_map_by_hand_seam_and_normalisation():
    """Hand mesh at size 17: triangle A = vertices (0,1,2) with UVs at pixels (2,2) (6,2)
    (2,6); triangle B = vertices (1,3,2) on its own island (8,8) (12,8) (8,12), so vertex
    1 and 2 are seam vertices with two UVs.  Offsets (k+1)*(1,2,3) + (-1,0,1) normalised by
    gmin (-1,0,1), gmax (3,8,13) are (k+1)/4 on every axis: pixel (2,2) = 0.25 (vertex 0),
    (8,8) = 0.5 (vertex 1's second UV), (3,3) = 0.5*0.25 + 0.25*0.5 + 0.25*0.75 = 0.4375."""
    s = 17
    uvs = [_px_uv(2, 2, s), _px_uv(6, 2, s), _px_uv(2, 6, s), _px_uv(8, 8, s), _px_uv(12, 8, s), _px_uv(8, 12, s)]
    t = _hand_template(uvs, [[0, 1, 2], [1, 3, 2]], [[0, 1, 2], [3, 4, 5]], 4)
    surf = tk.export_surface(t, check_size=s)
    np.testing.assert_array_equal(surf.vt_vertex, [0, 1, 2, 1, 3, 2])
    k = np.arange(4, dtype=np.float64)[:, None] + 1
    d = k * np.array([1.0, 2.0, 3.0]) + np.array([-1.0, 0.0, 1.0])
    m = tk.motion_map(d, [-1.0, 0.0, 1.0], [3.0, 8.0, 13.0], surf, size=s)
    assert (m[2, 2] == 0.25).all() and (m[8, 8] == 0.5).all() and (m[3, 3] == 0.4375).all()
    assert (m[0, 0] == 0).all() and (m[6, 6] == 0).all()


def test_uv_value_shared_by_two_vertices_goes_to_the_higher():
    """Two UV entries with one float value on different vertices (0 and 4; B has it as its
    second corner, an open edge, so no texel is claimed twice): TexTalker's uv_dict keeps
    the vertex listed last, the higher id, for both, and the motion map shows vertex 4's
    offset at that texel."""
    s = 17
    uvs = [_px_uv(8, 8, s), _px_uv(12, 8, s), _px_uv(8, 12, s), _px_uv(4, 2, s), _px_uv(8, 8, s), _px_uv(2, 6, s)]
    t = _hand_template(uvs, [[0, 1, 2], [3, 4, 5]], [[0, 1, 2], [3, 4, 5]], 6)
    surf = tk.export_surface(t, check_size=s)
    np.testing.assert_array_equal(surf.vt_vertex, [4, 1, 2, 3, 4, 5])
    d = np.zeros((6, 3))
    d[4] = 1.0
    m = tk.motion_map(d, [0.0, 0.0, 0.0], [2.0, 2.0, 2.0], surf, size=s)
    assert (m[8, 8] == 0.5).all()


def test_stat_dict_as_numpy_1_26_loads_it():
    """The stat dict round-trips through np.load(allow_pickle=True).item() with its seven
    keys and exact float values, and its pickle names numpy.core (numpy 1.26.0, which
    TexTalker pins, has no numpy._core)."""
    gmin, gmax = np.array([-1.25, -2.5, 0.1]), np.array([3.0, 4.0, 5.123456789012345])
    data = tk.stat_dict(gmin, gmax, scale=1.0)
    d = tk.read_stat_dict(data)
    assert d == {"gmin_0": -1.25, "gmax_0": 3.0, "gmin_1": -2.5, "gmax_1": 4.0, "gmin_2": 0.1,
                 "gmax_2": 5.123456789012345, "scale": 1.0}
    assert b"numpy.core.multiarray" in data and b"numpy._core" not in data
    assert data == tk.stat_dict(gmin, gmax)  # same inputs, same bytes
    with pytest.raises(InputError, match="expected gmax > gmin on every axis"):
        tk.stat_dict(gmin, np.array([3.0, -2.5, 6.0]))
    with pytest.raises(InputError, match="scale"):
        tk.stat_dict(gmin, gmax, scale=0.0)


def test_uv_diff_txt_completes_recovered_objs(surface, frames):
    """uv_diff.txt is face_obj after its v lines, and TexTalker's recover_mesh_from_diff
    output ('v ' + str(x) lines, then uv_diff.txt verbatim) parses to the same faces, UVs
    and positions; every f corner's normal index is its vertex index, one vn per vertex."""
    _, frame = frames
    tail = tk.uv_diff_txt(surface)
    text = tk.face_obj(frame, surface)
    v_lines = "".join(f"v {a!r} {b!r} {c!r}\n" for a, b, c in frame.astype(np.float64).tolist())
    assert text == v_lines + tail
    recovered = "".join(f"v {a} {b} {c}\n" for a, b, c in frame.astype(np.float64).tolist()) + tail
    obj = tk.read_obj(recovered)
    assert np.array_equal(obj.vertices, frame.astype(np.float64))
    np.testing.assert_array_equal(obj.uv_faces, surface.faces_vt)
    assert tail.count("\nvn ") + tail.startswith("vn ") == surface.n_vertices
    corners = re.findall(r"(\d+)/\d+/(\d+)", tail)
    assert all(a == b for a, b in corners) and len(corners) == 3 * len(surface.faces)


def test_template_obj_and_mtl(surface):
    """template.obj holds the neutral (exact floats), the same UV values per vertex as the
    frames, and with an mtl name its mtllib/usemtl lines naming template_mtl's material."""
    text = tk.template_obj(surface, "template.mtl")
    assert text.startswith("mtllib template.mtl\n") and "\nusemtl Material\n" in text
    mtl = tk.template_mtl("face.png")
    assert "newmtl Material\n" in mtl and mtl.endswith("map_Kd face.png\n")
    obj = tk.read_obj(text)
    assert np.array_equal(obj.vertices, surface.neutral.astype(np.float64))
    frame_sets = tk.vertex_uv_sets(tk.read_obj(tk.face_obj(surface.neutral, surface)))
    assert tk.vertex_uv_sets(obj) == frame_sets
    assert "mtllib" not in tk.template_obj(surface)
    with pytest.raises(InputError, match="mtl_name"):
        tk.template_obj(surface, "../x.mtl")


def test_face_only_diff(ict, surface):
    """face_only_diff.npy: (11248,) bool, True on the face's skin regions (lips, nose,
    eyelids...), False on scalp_neck (vertices 9409..11247) and the scalp."""
    m = tk.read_npy(tk.face_only_diff(surface))
    assert m.shape == (11248,) and m.dtype == bool
    names = list(ict.region_names)
    reg = ict.regions[:11248]
    assert m[reg == names.index("lips")].all() and m[reg == names.index("nose")].all()
    assert not m[9409:].any() and not m[reg == names.index("scalp")].any()
    assert m.sum() == np.isin(reg, [names.index(n) for n in tk.FACE_ONLY_REGIONS]).sum()


def test_wrinkle_map_by_hand_and_inverse():
    """(sigmoid(f / (f0 + 1e-8)) - 0.5) * 2: f = f0 gives 2*sigmoid(1) - 1 = 0.46211716,
    f = 0 gives 0, f0 = 0 < f gives 1; TexTalker's recover_map
    log((w/2+0.5+1e-8) / (1-(w/2+0.5)+1e-8)) * f0 gives f back to 1e-4."""
    f0 = np.full((2, 2, 3), 128, np.uint8)
    w = tk.wrinkle_map(f0, f0)
    assert w.dtype == np.float32 and np.allclose(w, 0.46211716, atol=1e-6)
    assert (tk.wrinkle_map(np.zeros_like(f0), f0) == 0).all()
    assert (tk.wrinkle_map(f0, np.zeros_like(f0)) == 1).all()
    rng = np.random.default_rng(5)
    a = rng.integers(60, 200, (8, 8, 3)).astype(np.uint8)
    b = rng.integers(60, 200, (8, 8, 3)).astype(np.uint8)
    w = tk.wrinkle_map(a, b).astype(np.float64)
    p = w / 2 + 0.5
    back = np.log((p + 1e-8) / (1 - p + 1e-8)) * (b / 255.0)
    np.testing.assert_allclose(back, a / 255.0, atol=1e-4)
    with pytest.raises(InputError, match="wrinkle_map frame: shape"):
        tk.wrinkle_map(np.zeros((4, 4), np.uint8), f0)


def test_bad_input(surface):
    """One InputError line per kind of bad input."""
    with pytest.raises(InputError, match=r"face_obj vertices: shape \(10, 3\)"):
        tk.face_obj(np.zeros((10, 3), np.float32), surface)
    with pytest.raises(InputError, match="gmax > gmin"):
        tk.motion_map(np.zeros((surface.n_vertices, 3)), [0, 0, 0], [1, 0, 1], surface)
    with pytest.raises(InputError, match="expected 3 or 4 corners v/vt/vn"):
        tk.read_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n")
    with pytest.raises(InputError, match="vertex 4 is in no face"):
        tk.vertex_uv_sets(tk.read_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvn 0 0 1\n"
                                      "f 1/1/1 2/1/1 3/1/1\n"))
    t = _hand_template([_px_uv(2, 2, 9), _px_uv(6, 2, 9), _px_uv(2, 6, 9)], [[0, 1, 2]], [[0, 1, 2]], 4)
    with pytest.raises(InputError, match=r"surface vertices \[3\] \(1 in all\) are in no triangle"):
        tk.export_surface(t, check_size=9)
