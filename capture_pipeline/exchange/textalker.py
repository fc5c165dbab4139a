"""TexTalker's dataset files (Li et al., "Towards High-fidelity 3D Talking Avatar with
Personalized Dynamic Texture", CVPR 2025; code https://github.com/XuanchenLi/TexTalk),
written so that its own loaders read them unchanged.  docs/textalker-format.md says what
each file holds and which of their functions reads it.

Writers (pure; text or ``.npy`` bytes the export stage puts into its artifact):

- :func:`export_surface` -> :class:`ExportSurface`: the part of a template TexTalker gets
  (the tracked surface: for the ICT head its face + head/neck, 11 248 vertices) with the
  template's UVs, checked to lie in ``[0, 1]^2`` and to claim no texel twice at 512;
- :func:`face_obj` (``Models/<f>/face_aligned.obj``), :func:`template_obj` and
  :func:`template_mtl` (``assets/template.obj`` + ``.mtl``), :func:`uv_diff_txt`
  (``assets/uv_diff.txt``): OBJ text whose numbers read back as exactly the floats written
  (shortest round-trip decimal of each float32 value);
- :func:`motion_map` (``Models/<f>/diff.npy``: ``(512, 512, 3)`` float32, the per-vertex
  offset from frame 1 normalised per axis by the dataset's range and drawn in UV space by
  face3d's ``render_colors``, :mod:`capture_pipeline.geometry.face3d_raster`),
  :func:`npy_bytes`; :func:`stat_dict` (``assets/stat_seq_diff_global.npy``);
  :func:`face_only_diff` (``assets/face_only_diff.npy``); :func:`wrinkle_map` (the
  texture target their VQGAN learns).

Readers that parse the way their code does (for round-trip tests): :func:`read_obj`
(``gen_obj_diff.load_faces_vertices`` + pywavefront), :func:`vertex_uv_sets`
(``get_vertex_uvs``), :func:`textalker_diff_map` (``render_diff_depth_global`` from the
files alone), :func:`read_npy` / :func:`read_stat_dict` (``np.load(...)``,
``.item()``).

Units: whatever the caller's vertices are in (the export writes millimetres); TexTalker
normalises every offset by the dataset's range, so only the stat dict carries units.
"""

from __future__ import annotations

import io
import pickle
import re
from dataclasses import dataclass

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.face3d_raster import render_colors_uv, split_quads, uv_claims
from capture_pipeline.geometry.mesh import vertex_normals
from capture_pipeline.schemas.template import Template

#: TexTalker's map size (``res=512`` in gen_obj_diff, ``img_size=512`` in its VQGANs).
MAP_SIZE = 512
#: The stat dict's keys, as gen_obj_diff writes them.
STAT_KEYS = ("gmin_0", "gmax_0", "gmin_1", "gmax_1", "gmin_2", "gmax_2", "scale")
#: The template regions ``face_only_diff.npy`` marks: the face's skin (the regions the
#: captured texture fills, ``exchange.template.ICT_ALPHA_REGIONS``).
FACE_ONLY_REGIONS = ("face", "forehead", "temple_L", "temple_R", "nose_bridge", "nose", "eyelid_L", "eyelid_R",
                     "lips")
#: The material name :func:`template_obj` / :func:`template_mtl` use (Blender's default,
#: as TexTalker's ``face_v5.mtl``).
MATERIAL = "Material"
#: ``1e-8`` of TexTalker's wrinkle target ``sigmoid(f / (f0 + 1e-8))``.
WRINKLE_EPS = np.float32(1e-8)


def _floats(a: np.ndarray) -> list[str]:
    """Each row of ``a`` as the shortest decimals that parse back (``float()``) to the same
    float64 values, joined by spaces."""
    return [" ".join(map(repr, row)) for row in np.asarray(a, dtype=np.float64).tolist()]


def _lines(prefix: str, a: np.ndarray) -> str:
    return "".join(f"{prefix} {s}\n" for s in _floats(a))


@dataclass(frozen=True, eq=False)
class ExportSurface:
    """What TexTalker gets of a template (``V'`` vertices, ``F'`` triangles, ``K`` UVs).

    ``vertex_index (V',)`` int64 template vertex ids (ascending); ``faces (F', 3)`` int64
    into the surface's vertices (the template's triangles using only them, in template
    order); ``faces_vt (F', 3)`` int64 into ``vt``; ``vt (K, 2)`` float32 the template's
    UVs (its packed layout, the one the blended textures are in), only those a face uses;
    ``vn (V', 3)`` float32 unit normals of the template's neutral (an ``f`` corner's
    normal index is its vertex index); ``vt_vertex (K,)`` int64 the surface vertex whose
    offset colours UV ``k`` in the motion map (gen_obj_diff looks a UV's vertex up by its
    float value; of several vertices with one UV value the highest id wins);
    ``neutral (V', 3)`` float32; ``face_only (V',)`` bool (:data:`FACE_ONLY_REGIONS`);
    ``attrs_text`` the ``vn`` and ``vt`` lines, ``faces_text`` ``s 0`` and the ``f`` lines.
    """

    template_name: str
    vertex_index: np.ndarray
    faces: np.ndarray
    faces_vt: np.ndarray
    vt: np.ndarray
    vn: np.ndarray
    vt_vertex: np.ndarray
    neutral: np.ndarray
    face_only: np.ndarray
    attrs_text: str
    faces_text: str

    @property
    def n_vertices(self) -> int:
        return int(len(self.vertex_index))


def _vt_vertex(faces: np.ndarray, faces_vt: np.ndarray, vt: np.ndarray) -> np.ndarray:
    """``(K,)`` for each UV, the highest surface vertex id among the face corners whose UV
    has the same float value (gen_obj_diff's ``uv_dict``: later vertices overwrite)."""
    values, inv = np.unique(vt.astype(np.float64), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    best = np.full(len(values), -1, dtype=np.int64)
    np.maximum.at(best, inv[faces_vt.reshape(-1)], faces.reshape(-1))
    return best[inv]


def export_surface(template: Template, mask: np.ndarray | None = None, check_size: int = MAP_SIZE) -> ExportSurface:
    """The surface of ``template`` TexTalker gets: the vertices of ``mask`` (default the
    tracked surface; for the ICT head vertices 0..11247, its face and head/neck parts), the
    triangles using only them, the UVs those use.  InputError (one line) when a vertex is
    in no triangle (their ``get_vertex_uvs`` lists vertices through the faces), a UV lies
    outside ``[0, 1]^2``, or two triangles claim one texel at ``check_size`` by face3d's
    rule (:func:`capture_pipeline.geometry.face3d_raster.uv_claims`)."""
    name = template.name
    V = template.n_vertices
    m = np.asarray(template.tracked_mask if mask is None else mask)
    if m.shape != (V,) or m.dtype != bool:
        raise InputError(f"template {name}: surface mask shape {m.shape} dtype {m.dtype}, expected ({V},) bool")
    idx = np.flatnonzero(m)
    if len(idx) == 0:
        raise InputError(f"template {name}: surface mask selects no vertex, expected some")
    remap = np.full(V, -1, dtype=np.int64)
    remap[idx] = np.arange(len(idx))
    f_all = np.asarray(template.faces, dtype=np.int64)
    keep = (remap[f_all] >= 0).all(axis=1)
    faces = remap[f_all[keep]]
    used = np.zeros(len(idx), dtype=bool)
    used[faces.reshape(-1)] = True
    if not used.all():
        lost = idx[~used]
        raise InputError(f"template {name}: surface vertices {lost[:5].tolist()} ({len(lost)} in all) are in no "
                         "triangle of the surface, expected every exported vertex in a face")
    fuv = np.asarray(template.face_uvs, dtype=np.int64)[keep]
    uv_ids = np.unique(fuv)
    vt = np.asarray(template.uvs, dtype=np.float32)[uv_ids]
    faces_vt = np.searchsorted(uv_ids, fuv)
    if vt.min() < 0.0 or vt.max() > 1.0:
        raise InputError(f"template {name}: surface UVs span [{vt.min():.6g}, {vt.max():.6g}], expected [0, 1]^2")
    claims = uv_claims(vt, faces_vt, check_size)
    if claims.max() > 1:
        ys, xs = np.nonzero(claims > 1)
        raise InputError(f"template {name}: surface UVs overlap: {len(xs)} texels at {check_size} claimed by several "
                         f"triangles (first at x={xs[0]}, y={ys[0]}), expected one triangle per texel")
    neutral = np.asarray(template.vertices, dtype=np.float32)[idx]
    vn = vertex_normals(neutral, faces)
    names = list(template.region_names)
    face_only = np.isin(np.asarray(template.regions)[idx], [names.index(n) for n in FACE_ONLY_REGIONS if n in names])
    attrs = _lines("vn", vn) + _lines("vt", vt)
    corners = np.stack([faces + 1, faces_vt + 1, faces + 1], axis=2)  # v/vt/vn, vn index = v index
    ftext = "s 0\n" + "".join("f " + " ".join(f"{a}/{b}/{c}" for a, b, c in tri) + "\n" for tri in corners.tolist())
    return ExportSurface(template_name=name, vertex_index=idx.astype(np.int64), faces=faces, faces_vt=faces_vt,
                         vt=vt, vn=vn, vt_vertex=_vt_vertex(faces, faces_vt, vt), neutral=neutral,
                         face_only=face_only, attrs_text=attrs, faces_text=ftext)


def _vertices(vertices, surface: ExportSurface, what: str) -> np.ndarray:
    v = np.asarray(vertices)
    if v.shape != (surface.n_vertices, 3) or v.dtype.kind != "f":
        raise InputError(f"{what}: shape {v.shape} dtype {v.dtype}, expected ({surface.n_vertices}, 3) float "
                         f"(the export surface of template {surface.template_name})")
    if not np.isfinite(v).all():
        raise InputError(f"{what}: holds NaN or infinite values, expected finite positions")
    return v


def uv_diff_txt(surface: ExportSurface) -> str:
    """``assets/uv_diff.txt``: an OBJ without its ``v`` lines (``vn``, ``vt``, ``s 0``,
    ``f v/vt/vn``); TexTalker's ``recover_mesh_from_diff`` writes ``v`` lines and then
    these lines verbatim."""
    return surface.attrs_text + surface.faces_text


def face_obj(vertices: np.ndarray, surface: ExportSurface) -> str:
    """``Models/<f>/face_aligned.obj``: ``vertices (V', 3)`` (float32 positions in the
    surface's vertex order; written as float32 values, each read back exactly) followed by
    the template's ``vn``, ``vt`` and faces (:func:`uv_diff_txt`)."""
    v = _vertices(vertices, surface, "face_obj vertices").astype(np.float32)
    return _lines("v", v) + uv_diff_txt(surface)


def template_obj(surface: ExportSurface, mtl_name: str | None = None) -> str:
    """``assets/template.obj``: the neutral in the surface's layout; with ``mtl_name`` it
    names that ``.mtl`` (``mtllib``; write :func:`template_mtl` beside it: pywavefront
    fails on a missing one) and uses its :data:`MATERIAL`."""
    head = ""
    if mtl_name is not None:
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+\.mtl", mtl_name):
            raise InputError(f"template_obj mtl_name: {mtl_name!r}, expected a plain file name ending in .mtl")
        head = f"mtllib {mtl_name}\n"
    use = f"usemtl {MATERIAL}\n" if mtl_name is not None else ""
    return head + "o template\n" + _lines("v", surface.neutral) + surface.attrs_text + use + surface.faces_text


def template_mtl(texture: str | None = None) -> str:
    """The ``.mtl`` :func:`template_obj` names: one material :data:`MATERIAL`, with
    ``map_Kd texture`` when given (a file beside it)."""
    lines = [f"newmtl {MATERIAL}", "Ka 1.000000 1.000000 1.000000", "Kd 1.000000 1.000000 1.000000",
             "Ks 0.000000 0.000000 0.000000", "d 1.000000", "illum 1"]
    if texture is not None:
        if not re.fullmatch(r"[A-Za-z0-9_.\-]+", texture):
            raise InputError(f"template_mtl texture: {texture!r}, expected a plain file name")
        lines.append(f"map_Kd {texture}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- motion maps and stats

def offset_range(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(gmin (3,), gmax (3,))`` float64 per-axis range of ``offsets (..., 3)``: gen_obj_diff's
    per-frame min/max; the dataset's is the min/max of these over frames 2..N and subjects."""
    o = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
    if len(o) == 0:
        raise InputError("offset_range: no offsets, expected (..., 3) with some rows")
    return o.min(axis=0), o.max(axis=0)


def _range(gmin, gmax) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(gmin, dtype=np.float64)
    hi = np.asarray(gmax, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise InputError(f"gmin/gmax: shapes {lo.shape}/{hi.shape}, expected finite (3,) per-axis values")
    if not (hi > lo).all():
        raise InputError(f"gmin/gmax: {lo.tolist()} / {hi.tolist()}, expected gmax > gmin on every axis")
    return lo, hi


def motion_map(offsets: np.ndarray, gmin, gmax, surface: ExportSurface, size: int = MAP_SIZE) -> np.ndarray:
    """``Models/<f>/diff.npy`` of frames 2..N: ``(size, size, 3)`` float32.

    ``offsets (V', 3)``: the frame's positions minus frame 1's, as their loader computes
    them (float64 differences of the float32 positions :func:`face_obj` writes); each axis
    normalised ``(d - gmin) / (gmax - gmin)`` in float64 by the dataset's range, each UV
    coloured by its vertex (:attr:`ExportSurface.vt_vertex`), drawn by face3d's rule at
    ``x = u * (size-1)``, ``y = (size-1) - v * (size-1)`` (first triangle wins, background 0)."""
    d = _vertices(offsets, surface, "motion_map offsets").astype(np.float64)
    lo, hi = _range(gmin, gmax)
    col = (d - lo) / (hi - lo)
    return render_colors_uv(surface.vt, split_quads(surface.faces_vt), col[surface.vt_vertex], size)


def npy_bytes(array: np.ndarray) -> bytes:
    """``np.save`` bytes of a numeric array (format 1.0, no pickle: numpy 1.26 reads it)."""
    a = np.asarray(array)
    if a.dtype.hasobject:
        raise InputError(f"npy_bytes: dtype {a.dtype}, expected a numeric or bool array")
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def read_npy(data: bytes) -> np.ndarray:
    """``np.load`` of ``.npy`` bytes (as TexTalker loads ``diff.npy`` and ``face_only_diff.npy``)."""
    return np.load(io.BytesIO(data), allow_pickle=False)


def stat_dict(gmin, gmax, scale: float = 1.0) -> bytes:
    """``assets/stat_seq_diff_global.npy``: ``np.save`` of the dict ``{"gmin_0", "gmax_0",
    "gmin_1", "gmax_1", "gmin_2", "gmax_2", "scale"}`` (Python floats), read by
    ``np.load(path, allow_pickle=True).item()``.  ``scale`` multiplies the offsets before
    normalising (their ``render_diff_depth_global`` uses 1.0; inference divides by it).

    The pickle names ``numpy.core.multiarray._reconstruct`` (what numpy 1.x writes):
    TexTalker pins numpy 1.26.0, which cannot load the ``numpy._core`` that numpy 2
    writes; numpy 2 still reads this one."""
    lo, hi = _range(gmin, gmax)
    s = float(scale)
    if not np.isfinite(s) or s <= 0:
        raise InputError(f"stat_dict scale: {scale!r}, expected a positive finite number")
    d = {"gmin_0": float(lo[0]), "gmax_0": float(hi[0]), "gmin_1": float(lo[1]), "gmax_1": float(hi[1]),
         "gmin_2": float(lo[2]), "gmax_2": float(hi[2]), "scale": s}
    arr = np.empty((), dtype=object)
    arr[()] = d
    body = pickle.dumps(arr, protocol=2)
    new, old = b"cnumpy.core.multiarray\n_reconstruct\n", b"cnumpy._core.multiarray\n_reconstruct\n"
    if body.count(old) == 1:
        body = body.replace(old, new)
    if body.count(new) != 1 or b"numpy._core" in body:
        raise RuntimeError("stat_dict: unexpected pickle of a 0-d object array")
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(arr))
    return buf.getvalue() + body


def read_stat_dict(data: bytes) -> dict:
    """``np.load(..., allow_pickle=True).item()`` of :func:`stat_dict` bytes, keys checked."""
    d = np.load(io.BytesIO(data), allow_pickle=True).item()
    if not isinstance(d, dict) or set(d) != set(STAT_KEYS):
        raise InputError(f"stat dict: keys {sorted(d) if isinstance(d, dict) else type(d)}, expected {list(STAT_KEYS)}")
    return d


def face_only_diff(surface: ExportSurface) -> bytes:
    """``assets/face_only_diff.npy``: ``(V',)`` bool, the face's skin
    (:data:`FACE_ONLY_REGIONS`).  TexTalker loads it and indexes the per-vertex offsets
    with it only in lines left commented out (docs/textalker-format.md)."""
    return npy_bytes(surface.face_only)


def wrinkle_map(frame: np.ndarray, first: np.ndarray) -> np.ndarray:
    """TexTalker's texture target ``(sigmoid(f / (f0 + 1e-8)) - 0.5) * 2``, ``(S, S, 3)``
    float32 in ``[0, 1)``: ``f`` a frame's texture, ``f0`` frame 1's, each the 8-bit PNG
    codes over 255 (``uint8`` arrays are divided by 255; float arrays are taken as that
    already) (``tex_talker_mix_dataset.py``, asset_type texture)."""
    def unit(a, what):
        a = np.asarray(a)
        if a.ndim != 3 or a.shape[2] != 3:
            raise InputError(f"wrinkle_map {what}: shape {a.shape}, expected (S, S, 3)")
        if a.dtype == np.uint8:
            return a.astype(np.float32) / np.float32(255.0)
        if a.dtype.kind != "f" or not np.isfinite(a).all() or a.min() < 0:
            raise InputError(f"wrinkle_map {what}: dtype {a.dtype}, expected uint8 or finite float >= 0")
        return a.astype(np.float32)

    f, f0 = unit(frame, "frame"), unit(first, "first")
    if f.shape != f0.shape:
        raise InputError(f"wrinkle_map: frame {f.shape} and first {f0.shape} differ, expected one size")
    x = f / (f0 + WRINKLE_EPS)
    with np.errstate(over="ignore"):
        s = np.float32(1.0) / (np.float32(1.0) + np.exp(-x))
    return ((s - np.float32(0.5)) * np.float32(2.0)).astype(np.float32)


# ---------------------------------------------------------------- their readers

@dataclass(frozen=True)
class TexTalkerObj:
    """An OBJ as TexTalker reads it: ``vertices (V, 3)`` and ``tex_coords (K, 2)`` float64
    (pywavefront's ``scene.vertices`` / ``scene.parser.tex_coords``, ``float()`` of the
    text), ``faces`` / ``uv_faces (T, 3)`` int64 0-based from the ``f`` lines split as
    ``load_faces_vertices`` does, quads as ``(0, 1, 2), (0, 2, 3)``; ``corners`` the
    ``(vertex, vt)`` pairs of every ``f`` corner."""

    vertices: np.ndarray
    tex_coords: np.ndarray
    faces: np.ndarray
    uv_faces: np.ndarray
    corners: np.ndarray


def read_obj(text: str, name: str = "<obj>") -> TexTalkerObj:
    """Parse OBJ text the way TexTalker's code does (``load_faces_vertices``,
    pywavefront 1.3.3), and refuse what would break its ``get_vertex_uvs`` (which reads
    UVs at ``fid * 24 + vid * 8`` of one material's ``T2F_N3F_V3F`` data): ``v`` lines with
    colours, ``f`` corners without ``vt`` or ``vn``, several objects or materials."""
    v, vt, polys = [], [], []
    n_o = n_use = 0
    for ln, line in enumerate(text.splitlines(), 1):
        vals = line.split()
        if not vals:
            continue
        k = vals[0]
        if k == "v":
            if len(vals) != 4:
                raise InputError(f"{name} line {ln}: 'v' with {len(vals) - 1} values, expected x y z")
            v.append([float(s) for s in vals[1:4]])
        elif k == "vt":
            vt.append([float(vals[1]), float(vals[2])])
        elif k == "o":
            n_o += 1
        elif k in ("usemtl", "usemat"):
            n_use += 1
        elif k == "f":
            parts = [p for p in line.strip().split(" ") if len(p) != 0][1:]
            refs = [p.split("/") for p in parts]
            if len(refs) not in (3, 4) or any(len(r) != 3 or not r[1] or not r[2] for r in refs):
                raise InputError(f"{name} line {ln}: face {line.strip()!r}, expected 3 or 4 corners v/vt/vn")
            polys.append([(int(r[0]) - 1, int(r[1]) - 1) for r in refs])
    if n_o > 1 or n_use > 1:
        raise InputError(f"{name}: {n_o} objects and {n_use} materials, expected at most one of each")
    tris, corners = [], []
    for p in polys:
        corners.extend(p)
        tris.append((p[0], p[1], p[2]))
        if len(p) == 4:
            tris.append((p[0], p[2], p[3]))
    t = np.array(tris, dtype=np.int64).reshape(-1, 3, 2)
    verts = np.array(v, dtype=np.float64).reshape(-1, 3)
    tex = np.array(vt, dtype=np.float64).reshape(-1, 2)
    c = np.array(corners, dtype=np.int64).reshape(-1, 2)
    if c.size and (c[:, 0].max() >= len(verts) or c[:, 1].max() >= len(tex) or c.min() < 0):
        raise InputError(f"{name}: a face indexes past its {len(verts)} vertices or {len(tex)} UVs")
    return TexTalkerObj(vertices=verts, tex_coords=tex, faces=t[:, :, 0], uv_faces=t[:, :, 1], corners=c)


def vertex_uv_sets(obj: TexTalkerObj) -> list[set[tuple[float, float]]]:
    """TexTalker's ``get_vertex_uvs``: per vertex (in increasing id), the set of its corners'
    UV values.  Their list is indexed by rank, so every vertex must be in a face
    (InputError naming the first that is not)."""
    ids = np.unique(obj.corners[:, 0])
    if len(ids) != len(obj.vertices) or (len(ids) and ids[-1] != len(ids) - 1):
        lost = np.setdiff1d(np.arange(len(obj.vertices)), ids)
        raise InputError(f"obj: vertex {int(lost[0]) + 1 if len(lost) else '?'} is in no face, expected every "
                         "vertex in a face (get_vertex_uvs lists vertices by face)")
    sets: list[set] = [set() for _ in range(len(obj.vertices))]
    tex = obj.tex_coords.tolist()
    for vi, ti in obj.corners.tolist():
        sets[vi].add(tuple(tex[ti]))
    return sets


def textalker_diff_map(template_text: str, first_text: str, frame_text: str, stat: dict,
                       size: int = MAP_SIZE) -> np.ndarray:
    """A frame's ``diff.npy`` computed from the files alone, step by step as
    ``render_diff_depth_global`` does: offsets of the frame's parsed vertices from frame
    1's, normalised by the stat dict, each of the frame's UVs given the offset of the
    template vertex holding that UV value (a dict keyed by float value: KeyError there is
    InputError here), drawn by face3d's rule."""
    uv_sets = vertex_uv_sets(read_obj(template_text, "template.obj"))
    first = read_obj(first_text, "first frame").vertices
    frame = read_obj(frame_text, "frame")
    if frame.vertices.shape != first.shape:
        raise InputError(f"frame: {frame.vertices.shape} vertices, first frame {first.shape}, expected the same")
    d = (frame.vertices - first) * 1.0
    pos = d.copy()
    for k in range(3):
        pos[:, k] = (pos[:, k] - stat[f"gmin_{k}"]) / (stat[f"gmax_{k}"] - stat[f"gmin_{k}"])
    uv_dict = {}
    for vid, uvs in enumerate(uv_sets):
        for uv in uvs:
            uv_dict[uv] = vid
    try:
        colors = np.array([pos[uv_dict[tuple(uv)]] for uv in frame.tex_coords.tolist()])
    except KeyError as e:
        raise InputError(f"frame: UV {e.args[0]} is not a UV of template.obj, expected the template's UVs "
                         "written as the same floats") from None
    return render_colors_uv(frame.tex_coords, frame.uv_faces, colors.reshape(-1, 3), size)
