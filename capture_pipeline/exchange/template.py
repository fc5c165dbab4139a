"""The template package on disk: one folder (format in docs/template-format.md), its reader
:func:`read_template`, its writer :func:`write_template`, and the bundled default built
from the ICT head (:func:`build_ict_template`, ``python -m capture_pipeline.exchange.template
--build-ict OUT``).

The raw ICT asset (``capture_pipeline/assets/ict_head/ict_head.npz``: centimetres, two UDIM
tiles) is converted here and only here (:func:`convert_ict`): millimetres, the origin
moved to :data:`ICT_ORIGIN_CM` (the middle of the head, a little towards the face), the
UVs packed into one square by :func:`capture_pipeline.geometry.uv.pack_udim`.  The
simulator's ``fixtures.head.load_ict`` calls it too, so the synthetic subjects and the
template share one frame to the bit.

The ICT head has parts (face, head_neck, mouth socket, eye sockets, eyeballs) but no
finer regions; :func:`derive_ict_regions` derives them from the 68 landmarks and the
neutral's geometry by the rules written there (and in docs/template-format.md), and the
template stores the result.  The alpha mask comes from the regions (:func:`ict_alpha`);
the albedo is an input: the simulator's skin model makes it once (``fixtures/template_albedo.py``),
and this side only reads the stored PNG.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import zipfile
from pathlib import Path

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.uv import pack_udim
from capture_pipeline.schemas.template import (
    BLINK_NAMES,
    FORMAT,
    FORMAT_VERSION,
    Template,
    validate_template,
)

PathLike = str | os.PathLike

ASSETS = Path(__file__).resolve().parent.parent / "assets"
#: The raw ICT-FaceKit head (cm, UDIM; see its README and LICENSE beside it).
ICT_ASSET = ASSETS / "ict_head" / "ict_head.npz"
#: The bundled default template, built from :data:`ICT_ASSET` by :func:`build_ict_template`.
DEFAULT_TEMPLATE = ASSETS / "templates" / "ict"

#: ICT point (cm, model frame) moved to the world origin: the middle of the head, a
#: little towards the face, so a camera looking at the origin centres the head.
ICT_ORIGIN_CM = np.array([0.0, -1.5, 2.0])
#: ICT lengths are centimetres.
ICT_CM_TO_MM = 10.0

#: Bump when the derived regions or the alpha rule change (recorded in template.json).
REGION_RULES_VERSION = 1
#: Texture size of the ICT template's alpha mask.
ICT_ALPHA_SIZE = 1024
#: Texels beyond a UV island's edge that take the island's alpha (bilinear lookups at an
#: island's edge must not fall to 0), as the texture stage's 4-texel gutter.
ALPHA_GUTTER = 4

TEMPLATE_JSON = "template.json"


# ---------------------------------------------------------------- the raw ICT asset

def convert_ict(raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Raw ICT arrays (cm, UDIM UVs) -> mm with the origin at :data:`ICT_ORIGIN_CM`,
    UVs packed into ``[0, 1]^2`` (``uvs``; the raw ones kept as ``uvs_udim``).  The
    other arrays pass through unchanged."""
    out = dict(raw)
    out["vertices"] = ((raw["vertices"].astype(np.float64) - ICT_ORIGIN_CM) * ICT_CM_TO_MM).astype(np.float32)
    for k in ("expression_deltas", "identity_deltas"):
        out[k] = (raw[k] * np.float32(ICT_CM_TO_MM)).astype(np.float32)
    out["uvs_udim"] = raw["uvs"]
    out["uvs"] = pack_udim(raw["uvs"])
    return out


def load_ict_raw(path: PathLike = ICT_ASSET) -> dict[str, np.ndarray]:
    """The raw ICT npz as a dict of arrays (no conversion)."""
    with np.load(path, allow_pickle=False) as d:
        return {k: d[k] for k in d.files}


def load_ict(path: PathLike = ICT_ASSET) -> dict[str, np.ndarray]:
    """The ICT head converted by :func:`convert_ict`."""
    return convert_ict(load_ict_raw(path))


# ---------------------------------------------------------------- derived regions

#: Per-vertex region labels of the ICT template (index = label).  ``_L`` / ``_R`` are the
#: subject's left (+X) / right.
ICT_REGION_NAMES = ("scalp_neck", "face", "scalp", "forehead", "temple_L", "temple_R", "nose_bridge", "nose",
                    "eyelid_L", "eyelid_R", "lips", "inner_mouth", "eye_socket_L", "eye_socket_R",
                    "eyeball_L", "eyeball_R")

_PART_REGION = {"face": "face", "head_neck": "scalp_neck", "mouth_socket": "inner_mouth",
                "eye_socket_left": "eye_socket_L", "eye_socket_right": "eye_socket_R",
                "eyeball_left": "eyeball_L", "eyeball_right": "eyeball_R"}


def _inside_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd rule: ``(N, 2)`` points inside the closed polygon ``(M, 2)``."""
    x, y = p[:, 0:1], p[:, 1:2]
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return ((cross & (x < xi)).sum(axis=1) % 2) == 1


def _polygon_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of ``(N, 2)`` points to the closed polygon's edges."""
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    ap = p[:, None, :] - a[None]
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    d = ap - t[..., None] * ab
    return np.sqrt((d * d).sum(-1)).min(axis=1)


def derive_ict_regions(vertices: np.ndarray, part: np.ndarray, part_names, landmarks68: np.ndarray
                       ) -> np.ndarray:
    """``(V,)`` int16 labels into :data:`ICT_REGION_NAMES`, from the ICT parts, the 68
    landmarks and the neutral (mm, template frame).  Pure and deterministic.

    Rules (``lm[i]`` = landmark ``i``'s position; tests on the *face* part only, in the
    frontal plane ``(x, y)`` with a depth gate on ``z``; later rules win):

    1. parts: face -> ``face``, head_neck -> ``scalp_neck``, mouth_socket -> ``inner_mouth``,
       eye sockets -> ``eye_socket_L/R``, eyeballs -> ``eyeball_L/R``;
    2. ``scalp``: ``y`` more than a third of the brow-to-chin height above the brows' top
       (``max y of lm[17:27]``), or above the eye corners' height and more than 15 mm behind
       ``lm[0]`` (the jaw line's top, at the ear): where hair grows;
       ``forehead``: ``y`` from 3 mm above the brows' top up to that third, ``|x| <=`` the
       outer brow ends' ``|x|``, ``z >`` their ``z`` - 15 mm;
    3. ``temple_L/R``: not forehead, ``|x| >=`` the outer eye corner's ``|x|`` + 6 mm, ``y``
       between the eye corners' height and 25 mm above the brows' top, ``z >= lm[0].z``
       (in front of the jaw line's top, i.e. of the ear); side by the sign of ``x``;
    4. ``nose_bridge``: ``|x| <=`` 0.6 x the inner eye corners' half-gap, ``y`` from
       ``lm[29]`` to ``lm[27]`` + 6 mm, ``z >`` the inner eye corners' ``z``;
    5. ``nose``: ``|x| <=`` the nostril span's half (``lm[31]..lm[35]``) + 5 mm, ``y`` from
       ``lm[33]`` - 3 mm up to ``lm[29]``, ``z >`` the nostrils' ``z`` - 6 mm;
    6. ``eyelid_L/R``: inside the half-ellipses around each eye's contour centre (``lm[42:48]``
       left, ``lm[36:42]`` right): half-width = half the corner gap + 8 mm, up to 0.8 of the
       way to the brow above (``mean y`` of ``lm[22:27]`` / ``lm[17:22]``), down 0.8 x the
       half-width (the lower lid); ``z >`` the centre's ``z`` - 25 mm;
    7. ``lips``: inside the outer-lip polygon ``lm[48:60]`` or within 1.5 mm of it, ``z >``
       the mouth corners' ``z`` - 8 mm.
    """
    v = np.asarray(vertices, dtype=np.float64)
    part = np.asarray(part)
    part_names = [str(s) for s in part_names]
    lm = v[np.asarray(landmarks68, dtype=np.int64)]
    idx = {n: i for i, n in enumerate(ICT_REGION_NAMES)}
    reg = np.zeros(len(v), dtype=np.int16)
    for pn, rn in _PART_REGION.items():
        if pn in part_names:
            reg[part == part_names.index(pn)] = idx[rn]
    face = part == part_names.index("face")
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    ax = np.abs(x)

    brow_top = lm[17:27, 1].max()
    chin_y = lm[8, 1]
    brow_x = 0.5 * (abs(lm[17, 0]) + abs(lm[26, 0]))
    brow_z = 0.5 * (lm[17, 2] + lm[26, 2])
    eye_corner_x = 0.5 * (abs(lm[36, 0]) + abs(lm[45, 0]))
    eye_corner_y = 0.5 * (lm[36, 1] + lm[45, 1])
    top = brow_top + (brow_top - chin_y) / 3
    reg[face & ((y > top) | ((y > eye_corner_y) & (z < lm[0, 2] - 15)))] = idx["scalp"]
    fh = face & (y > brow_top + 3) & (y <= top) & (ax <= brow_x) & (z > brow_z - 15)
    reg[fh] = idx["forehead"]

    tp = face & ~fh & (ax >= eye_corner_x + 6) & (y >= eye_corner_y) & (y <= brow_top + 25) & (z >= lm[0, 2])
    reg[tp & (x > 0)] = idx["temple_L"]
    reg[tp & (x < 0)] = idx["temple_R"]

    inner_half = 0.5 * (abs(lm[39, 0]) + abs(lm[42, 0]))
    inner_z = 0.5 * (lm[39, 2] + lm[42, 2])
    nb = face & (ax <= 0.6 * inner_half) & (y >= lm[29, 1]) & (y <= lm[27, 1] + 6) & (z > inner_z)
    reg[nb] = idx["nose_bridge"]
    nos_half = 0.5 * (lm[35, 0] - lm[31, 0])
    nos_z = lm[31:36, 2].min()
    ns = face & (ax <= nos_half + 5) & (y >= lm[33, 1] - 3) & (y < lm[29, 1]) & (z > nos_z - 6)
    reg[ns] = idx["nose"]

    for name, eye, brow in (("eyelid_L", slice(42, 48), slice(22, 27)), ("eyelid_R", slice(36, 42), slice(17, 22))):
        c = lm[eye].mean(axis=0)
        a = 0.5 * abs(lm[eye][:, 0].max() - lm[eye][:, 0].min()) + 8
        up = 0.8 * (lm[brow, 1].mean() - c[1])
        b = np.where(y >= c[1], up, 0.8 * a)
        el = face & (((x - c[0]) / a) ** 2 + ((y - c[1]) / b) ** 2 <= 1.0) & (z > c[2] - 25)
        reg[el] = idx[name]

    lip_poly = lm[48:60, :2]
    p2 = v[:, :2]
    near = face & (z > 0.5 * (lm[48, 2] + lm[54, 2]) - 8)
    sel = np.flatnonzero(near)
    lips = _inside_polygon(p2[sel], lip_poly) | (_polygon_distance(p2[sel], lip_poly) <= 1.5)
    reg[sel[lips]] = idx["lips"]
    return reg


#: Regions whose texels the captured texture may fill (alpha 255): the face's skin.
#: Everything else (scalp hair, back of the head and neck, mouth interior, eye sockets,
#: eyeballs, and the space between UV islands beyond the gutter) is the template's albedo.
ICT_ALPHA_REGIONS = ("face", "forehead", "temple_L", "temple_R", "nose_bridge", "nose", "eyelid_L", "eyelid_R",
                     "lips")


def ict_alpha(uvs: np.ndarray, faces: np.ndarray, face_uvs: np.ndarray, regions: np.ndarray, size: int,
              region_names=ICT_REGION_NAMES, alpha_regions=ICT_ALPHA_REGIONS, gutter: int = ALPHA_GUTTER
              ) -> np.ndarray:
    """``(size, size)`` uint8 alpha: 255 on texels of triangles whose three vertices are
    all in ``alpha_regions``, 0 elsewhere; uncovered texels within ``gutter`` texels of a
    255 texel are 255 too.  Eyeball triangles (their UVs overlap the face's tile) are
    left out of the raster."""
    import cv2

    from capture_pipeline.geometry.raster import rasterize_ids
    from capture_pipeline.geometry.uv import uv_to_pixel

    names = list(region_names)
    eyeball = np.isin(regions, [names.index(n) for n in names if n.startswith("eyeball")])
    keep = ~eyeball[faces].any(axis=1)
    ok_v = np.isin(regions, [names.index(n) for n in alpha_regions])
    tri_ok = ok_v[faces].all(axis=1)
    sel = np.flatnonzero(keep)
    tri, _ = rasterize_ids(uv_to_pixel(uvs, size, size), face_uvs[sel], size, size)
    covered = tri >= 0
    on = np.zeros((size, size), bool)
    on[covered] = tri_ok[sel[tri[covered]]]
    if gutter > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * gutter + 1, 2 * gutter + 1))
        grown = cv2.dilate(on.astype(np.uint8), k).astype(bool)
        on |= grown & ~covered
    return np.where(on, 255, 0).astype(np.uint8)


def build_ict_template(albedo: np.ndarray, albedo_provenance: dict, alpha_size: int = ICT_ALPHA_SIZE,
                       with_expressions: bool = True, with_identity: bool = True) -> Template:
    """The default template: the ICT head (:func:`load_ict`), its derived regions and
    alpha, the given albedo (``(S, S, 3)`` uint8 sRGB) and how it was made."""
    d = load_ict()
    part_names = [str(s) for s in d["part_names"]]
    tracked = np.isin(d["part"], [part_names.index(str(p)) for p in d["tracked_parts"]])
    regions = derive_ict_regions(d["vertices"], d["part"], part_names, d["landmarks68"])
    alpha = ict_alpha(d["uvs"], d["faces"], d["face_uvs"], regions, alpha_size)
    names = tuple(str(s) for s in d["expression_names"])
    blink = {k: np.ascontiguousarray(d["expression_deltas"][names.index(k)]) for k in BLINK_NAMES}
    prov = {
        "generator": "capture_pipeline.exchange.template.build_ict_template",
        "source": {"asset": "capture_pipeline/assets/ict_head/ict_head.npz",
                   "model": "ICT-FaceKit 'ICT Face Model Light' (USC ICT, MIT license; see its LICENSE)",
                   "conversion": {"origin_cm": ICT_ORIGIN_CM.tolist(), "cm_to_mm": ICT_CM_TO_MM,
                                  "uv": "pack_udim: u' = u / 2 (two UDIM tiles side by side)"},
                   "tracked_parts": [str(p) for p in d["tracked_parts"]]},
        "regions": {"rules_version": REGION_RULES_VERSION,
                    "rule": "capture_pipeline.exchange.template.derive_ict_regions (docs/template-format.md)"},
        "alpha": {"rules_version": REGION_RULES_VERSION, "size": int(alpha_size), "gutter": ALPHA_GUTTER,
                  "regions": list(ICT_ALPHA_REGIONS),
                  "rule": "capture_pipeline.exchange.template.ict_alpha (docs/template-format.md)"},
        "albedo": dict(albedo_provenance),
    }
    t = Template(
        name="ict", vertices=d["vertices"], faces=d["faces"], uvs=d["uvs"], face_uvs=d["face_uvs"],
        tracked_mask=tracked, regions=regions, region_names=ICT_REGION_NAMES, landmarks68=d["landmarks68"],
        blink=blink, albedo=np.asarray(albedo), alpha=alpha,
        expression_names=names if with_expressions else None,
        expression_deltas=d["expression_deltas"] if with_expressions else None,
        identity_deltas=d["identity_deltas"] if with_identity else None, provenance=prov)
    return validate_template(t, "ict")


# ---------------------------------------------------------------- folder I/O

#: member -> (default file, arrays in it); "regions"/"tracked_mask" share a file.
_FILES = {
    "mesh": ("mesh.npz", ("vertices", "faces", "uvs", "face_uvs")),
    "tracked_mask": ("regions.npz", ("tracked_mask",)),
    "regions": ("regions.npz", ("labels",)),
    "landmarks": ("landmarks.npz", ("landmarks68",)),
    "blink": ("blink.npz", BLINK_NAMES),
    "expressions": ("expressions.npz", ("deltas",)),
    "identity": ("identity.npz", ("deltas",)),
    "albedo": ("albedo.png", ()),
    "alpha": ("alpha.png", ()),
}
REQUIRED = ("mesh", "tracked_mask", "regions", "landmarks", "blink", "albedo", "alpha")
OPTIONAL = ("expressions", "identity")

_EXPECT = {
    "mesh": "vertices (V, 3) float32 mm, faces (F, 3) int32, uvs (T, 2) float32 in [0, 1]^2, face_uvs (F, 3) int32",
    "tracked_mask": "tracked_mask (V,) bool",
    "regions": "labels (V,) int16 and 'names' in template.json",
    "landmarks": "landmarks68 (68,) int32 vertex ids",
    "blink": "eyeBlink_L, eyeBlink_R (V, 3) float32 mm",
    "expressions": "deltas (E, V, 3) float32 mm and 'names' in template.json",
    "identity": "deltas (K, V, 3) float32 mm",
    "albedo": "a square RGB texture: 8-bit sRGB PNG or linear float EXR",
    "alpha": "a square 8-bit grey PNG, 255 = captured texture used",
}


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """Deterministic compressed npz (fixed 1980 timestamps; ``numpy.savez`` stamps now)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            a = io.BytesIO()
            np.lib.format.write_array(a, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, a.getvalue())
    return buf.getvalue()


def write_template(t: Template, folder: PathLike) -> Path:
    """Write ``t`` (validated first) into ``folder`` (created; files replaced): the same
    template gives the same bytes."""
    from capture_pipeline.exchange.images import encode_exr, encode_png

    t = validate_template(t, str(t.name))
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, bytes] = {
        "mesh.npz": _npz_bytes({"vertices": t.vertices, "faces": t.faces, "uvs": t.uvs, "face_uvs": t.face_uvs}),
        "regions.npz": _npz_bytes({"tracked_mask": t.tracked_mask, "labels": t.regions}),
        "landmarks.npz": _npz_bytes({"landmarks68": t.landmarks68}),
        "blink.npz": _npz_bytes({k: t.blink[k] for k in BLINK_NAMES}),
        "alpha.png": encode_png(t.alpha, compression=9),
    }
    V = t.n_vertices
    members = {
        "mesh": {"file": "mesh.npz", "n_vertices": V, "n_faces": int(len(t.faces)), "n_uvs": int(len(t.uvs))},
        "tracked_mask": {"file": "regions.npz", "n_tracked": t.n_tracked},
        "regions": {"file": "regions.npz", "names": list(t.region_names)},
        "landmarks": {"file": "landmarks.npz", "scheme": "Multi-PIE 68 (iBUG 300-W order)"},
        "blink": {"file": "blink.npz", "names": list(BLINK_NAMES)},
    }
    if t.albedo.dtype == np.uint8:
        files["albedo.png"] = encode_png(t.albedo, compression=9)
        members["albedo"] = {"file": "albedo.png", "encoding": "8-bit sRGB", "size": int(t.albedo.shape[0])}
    else:
        files["albedo.exr"] = encode_exr(t.albedo, pixel_type="float")
        members["albedo"] = {"file": "albedo.exr", "encoding": "linear float32 RGB", "size": int(t.albedo.shape[0])}
    members["alpha"] = {"file": "alpha.png", "encoding": "8-bit grey, 255 = captured texture used, "
                        "0 = template albedo", "size": int(t.alpha.shape[0])}
    if t.expression_deltas is not None:
        files["expressions.npz"] = _npz_bytes({"deltas": t.expression_deltas})
        members["expressions"] = {"file": "expressions.npz", "names": list(t.expression_names)}
    if t.identity_deltas is not None:
        files["identity.npz"] = _npz_bytes({"deltas": t.identity_deltas})
        members["identity"] = {"file": "identity.npz", "n_modes": int(len(t.identity_deltas))}
    doc = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "name": t.name, "units": "mm",
        "axes": {"x": "subject's left", "y": "up", "z": "out of the face"},
        "uv": {"layout": "one square [0, 1]^2", "origin": "bottom-left (OBJ)",
               "texel_centre": "((i + 0.5) / W, (j + 0.5) / H), j counted from the bottom"},
        "members": members, "provenance": t.provenance,
    }
    files[TEMPLATE_JSON] = (json.dumps(doc, indent=1, sort_keys=True, allow_nan=False) + "\n").encode("utf-8")
    for name, data in files.items():
        tmp = out / f".{name}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, out / name)
    return out


def _bad(folder: Path, member: str, what: str) -> InputError:
    return InputError(f"template {folder}: member '{member}': {what}")


def _load_npz(folder: Path, member: str, info: dict, cache: dict) -> dict[str, np.ndarray]:
    name = info.get("file", _FILES[member][0])
    if not isinstance(name, str) or "/" in name or "\\" in name or name.startswith("."):
        raise _bad(folder, member, f"file {name!r} must be a plain file name in the folder")
    if name not in cache:
        p = folder / name
        if not p.is_file():
            raise _bad(folder, member, f"file {name} not found, expected {_EXPECT[member]}")
        try:
            with np.load(p, allow_pickle=False) as d:
                cache[name] = {k: d[k] for k in d.files}
        except Exception as e:  # a truncated zip, a pickled array, not an npz at all
            raise _bad(folder, member, f"{name} is not a readable npz ({type(e).__name__}: {e})") from None
    arrs = cache[name]
    for k in _FILES[member][1]:
        if k not in arrs:
            raise _bad(folder, member, f"{name} has no array '{k}' (has {sorted(arrs)}), expected {_EXPECT[member]}")
    return arrs


def _load_image(folder: Path, member: str, info: dict) -> np.ndarray:
    from capture_pipeline.exchange.images import read_image

    name = info.get("file", _FILES[member][0])
    if not isinstance(name, str) or "/" in name or "\\" in name or name.startswith("."):
        raise _bad(folder, member, f"file {name!r} must be a plain file name in the folder")
    p = folder / name
    if not p.is_file():
        raise _bad(folder, member, f"file {name} not found, expected {_EXPECT[member]}")
    try:
        img = read_image(p)
    except InputError as e:
        raise _bad(folder, member, f"{name}: {e}") from None
    if member == "albedo":
        if img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 4:
            img = img[..., :3]
        if img.dtype == np.float32 and img.ndim == 3 and img.shape[2] == 4:
            img = img[..., :3]
        if img.dtype not in (np.uint8, np.float32):
            raise _bad(folder, member, f"{name} has {img.dtype} values, expected {_EXPECT[member]}")
    elif img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    return np.ascontiguousarray(img)


def read_template(folder: PathLike) -> Template:
    """Read and validate a template folder; every problem is one InputError line naming
    the folder, the member and what was expected."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"template {folder}: not a folder (expected a template package, docs/template-format.md)")
    jp = folder / TEMPLATE_JSON
    if not jp.is_file():
        raise InputError(f"template {folder}: no {TEMPLATE_JSON} (expected a template package, "
                         "docs/template-format.md)")
    try:
        doc = json.loads(jp.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"template {folder}: {TEMPLATE_JSON} is not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise InputError(f"template {folder}: {TEMPLATE_JSON} format {got!r}, expected {FORMAT!r}")
    if doc.get("format_version") != FORMAT_VERSION:
        raise InputError(f"template {folder}: {TEMPLATE_JSON} format_version {doc.get('format_version')!r}, "
                         f"expected {FORMAT_VERSION}")
    if doc.get("units") != "mm":
        raise InputError(f"template {folder}: {TEMPLATE_JSON} units {doc.get('units')!r}, expected 'mm'")
    members = doc.get("members")
    if not isinstance(members, dict):
        raise InputError(f"template {folder}: {TEMPLATE_JSON} has no 'members' object")
    for m in REQUIRED:
        if not isinstance(members.get(m), dict):
            raise _bad(folder, m, f"missing from {TEMPLATE_JSON} 'members', expected {_EXPECT[m]}")
    unknown = sorted(set(members) - set(REQUIRED) - set(OPTIONAL))
    if unknown:
        raise InputError(f"template {folder}: {TEMPLATE_JSON} names unknown members {unknown}, "
                         f"expected some of {list(REQUIRED + OPTIONAL)}")
    cache: dict = {}
    mesh = _load_npz(folder, "mesh", members["mesh"], cache)
    tm = _load_npz(folder, "tracked_mask", members["tracked_mask"], cache)["tracked_mask"]
    reg = _load_npz(folder, "regions", members["regions"], cache)["labels"]
    names = members["regions"].get("names")
    if not isinstance(names, list) or not all(isinstance(s, str) for s in names):
        raise _bad(folder, "regions", f"{TEMPLATE_JSON} 'names' must be a list of region names")
    lm = _load_npz(folder, "landmarks", members["landmarks"], cache)["landmarks68"]
    bl = _load_npz(folder, "blink", members["blink"], cache)
    en = ed = idd = None
    if isinstance(members.get("expressions"), dict):
        ed = _load_npz(folder, "expressions", members["expressions"], cache)["deltas"]
        en = members["expressions"].get("names")
        if not isinstance(en, list) or not all(isinstance(s, str) for s in en):
            raise _bad(folder, "expressions", f"{TEMPLATE_JSON} 'names' must be a list of expression names")
        en = tuple(en)
    if isinstance(members.get("identity"), dict):
        idd = _load_npz(folder, "identity", members["identity"], cache)["deltas"]
    albedo = _load_image(folder, "albedo", members["albedo"])
    alpha = _load_image(folder, "alpha", members["alpha"])
    t = Template(name=str(doc.get("name", folder.name)), vertices=mesh["vertices"], faces=mesh["faces"],
                 uvs=mesh["uvs"], face_uvs=mesh["face_uvs"], tracked_mask=tm, regions=reg, region_names=tuple(names),
                 landmarks68=lm, blink={k: bl[k] for k in BLINK_NAMES}, albedo=albedo, alpha=alpha,
                 expression_names=en, expression_deltas=ed, identity_deltas=idd,
                 provenance=doc.get("provenance") or {})
    return validate_template(t, str(folder))


def default_template() -> Template:
    """The bundled ICT template (:data:`DEFAULT_TEMPLATE`)."""
    return read_template(DEFAULT_TEMPLATE)


def template_from_raw(folder) -> Template:
    """The template of a stage's raw ``template`` input (a ``RawFolder``: files by relative
    name, bytes as the runner hashed them), or the bundled one when ``folder`` is None.
    The package's files are written into a private temporary folder and read by
    :func:`read_template`; an error line names the raw folder's location."""
    import tempfile

    if folder is None:
        return default_template()
    with tempfile.TemporaryDirectory(prefix="template-") as td:
        for rel in folder.files():
            if "/" in rel:  # a template package is one flat folder
                continue
            (Path(td) / rel).write_bytes(folder.read_bytes(rel))
        try:
            return read_template(td)
        except InputError as e:
            raise InputError(str(e).replace(str(Path(td)), str(folder.location))) from None


# ---------------------------------------------------------------- command line

def rebuild_ict(out: PathLike, albedo_png: PathLike | None = None) -> Path:
    """Rebuild the ICT template into ``out`` from the raw asset, with the albedo PNG
    (default: the bundled template's, its recipe copied from the bundled template.json)."""
    from capture_pipeline.exchange.images import read_image

    src = Path(albedo_png) if albedo_png else DEFAULT_TEMPLATE / "albedo.png"
    albedo = read_image(src)
    prov: dict = {"file": src.name}
    bundled = DEFAULT_TEMPLATE / TEMPLATE_JSON
    if albedo_png is None and bundled.is_file():
        prov = json.loads(bundled.read_text())["provenance"].get("albedo", prov)
    return write_template(build_ict_template(albedo, prov), out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m capture_pipeline.exchange.template",
                                 description="build or check template packages (docs/template-format.md)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--build-ict", metavar="OUT", help="build the ICT template into OUT")
    g.add_argument("--check", metavar="DIR", help="read and validate a template folder")
    ap.add_argument("--albedo", metavar="PNG", help="albedo for --build-ict (default: the bundled one)")
    a = ap.parse_args(argv)
    try:
        if a.build_ict:
            print(rebuild_ict(a.build_ict, a.albedo))
        else:
            t = read_template(a.check)
            print(f"{a.check}: template {t.name!r}, {t.n_vertices} vertices ({t.n_tracked} tracked), "
                  f"{len(t.faces)} faces, albedo {t.albedo.shape[0]}, alpha {t.alpha.shape[0]}")
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
