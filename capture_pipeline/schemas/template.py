"""The template package as the stages see it (track, blend, align, export): one head in
the fixed topology every tracked frame keeps, with what each stage needs of it.

The folder format (``template.json`` + arrays + textures), its reader and writer are in
:mod:`capture_pipeline.exchange.template` and docs/template-format.md; this module holds
the in-memory :class:`Template` and :func:`validate_template`, the one check of its arrays
(shapes, dtypes, index ranges) that the reader runs on every template it loads.

Conventions (docs/ARCHITECTURE.md): millimetres, +X the subject's left, +Y up, +Z out of
the face; UVs in one square layout ``[0, 1]^2``, OBJ convention (origin bottom-left),
separate index arrays for positions and UVs (a seam vertex has several UVs).  Textures
are image arrays (row 0 = top = ``v`` near 1).

Arrays (``V`` vertices, ``F`` triangles, ``T`` UVs):

- ``vertices (V, 3) float32`` mm, the neutral; ``faces (F, 3) int32``; ``uvs (T, 2)
  float32`` in [0, 1]^2; ``face_uvs (F, 3) int32``;
- ``tracked_mask (V,) bool``: the surface a tracker registers (the rest, e.g. eyeballs or
  the mouth socket, only follows);
- ``regions (V,) int16`` into ``region_names``;
- ``landmarks68 (68,) int32``: vertex ids of the Multi-PIE 68 points, in their order;
- ``blink`` ``{"eyeBlink_L", "eyeBlink_R"}`` -> ``(V, 3) float32`` mm deltas (weight 1 =
  eye closed);
- optional ``expression_names`` + ``expression_deltas (E, V, 3) float32`` mm and
  ``identity_deltas (K, V, 3) float32`` mm (weight 1 = one mode);
- ``albedo (S, S, 3)``: ``uint8`` 8-bit sRGB codes, or ``float32`` linear RGB;
- ``alpha (S', S') uint8``: where the captured texture may be used, 255 = fully (times the
  capture's coverage), 0 = the template's albedo fills the texel (docs/template-format.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from capture_pipeline.errors import InputError

FORMAT = "capture-pipeline-template"
FORMAT_VERSION = 1
BLINK_NAMES = ("eyeBlink_L", "eyeBlink_R")
N_LANDMARKS = 68


@dataclass(frozen=True, eq=False)
class Template:
    """A template head (see the module docstring for every array's shape and meaning)."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    face_uvs: np.ndarray
    tracked_mask: np.ndarray
    regions: np.ndarray
    region_names: tuple[str, ...]
    landmarks68: np.ndarray
    blink: dict[str, np.ndarray]
    albedo: np.ndarray
    alpha: np.ndarray
    expression_names: tuple[str, ...] | None = None
    expression_deltas: np.ndarray | None = None
    identity_deltas: np.ndarray | None = None
    #: how it was made (JSON-able): generator, source asset, rules, the albedo's recipe
    provenance: dict = field(default_factory=dict)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_tracked(self) -> int:
        return int(np.count_nonzero(self.tracked_mask))

    def region_mask(self, name: str) -> np.ndarray:
        """``(V,)`` bool: vertices labelled ``name`` (KeyError naming the known ones)."""
        if name not in self.region_names:
            raise KeyError(f"template {self.name}: no region {name!r}; has {list(self.region_names)}")
        return self.regions == self.region_names.index(name)

    def expression(self, name: str) -> np.ndarray:
        """``(V, 3)`` deltas of one expression (the blink deltas need no expression member)."""
        if name in self.blink:
            return self.blink[name]
        if self.expression_names is None or name not in self.expression_names:
            raise KeyError(f"template {self.name}: no expression {name!r}")
        return self.expression_deltas[self.expression_names.index(name)]

    def albedo_linear(self) -> np.ndarray:
        """``(S, S, 3) float32`` linear RGB (8-bit sRGB codes decoded)."""
        from capture_pipeline.imaging.colour import srgb_decode

        if self.albedo.dtype == np.uint8:
            return srgb_decode(self.albedo.astype(np.float32) / np.float32(255.0))
        return self.albedo.astype(np.float32)

    def alpha_weight(self) -> np.ndarray:
        """``(S', S') float32`` in [0, 1]: the captured texture's weight before coverage."""
        return self.alpha.astype(np.float32) / np.float32(255.0)


def _fail(where: str, member: str, what: str) -> None:
    raise InputError(f"template {where}: member '{member}': {what}")


def _arr(where: str, member: str, key: str, a, shape: tuple, kinds: str, dtype) -> np.ndarray:
    """Check ``a``'s shape (None = any size along that axis) and dtype kind; cast to ``dtype``."""
    if a is None:
        _fail(where, member, f"missing array '{key}', expected {_shape_text(shape)} {np.dtype(dtype).name}")
    a = np.asarray(a)
    ok = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
    if not ok:
        _fail(where, member, f"'{key}' has shape {tuple(a.shape)}, expected {_shape_text(shape)}")
    if a.dtype.kind not in kinds:
        _fail(where, member, f"'{key}' has dtype {a.dtype}, expected {np.dtype(dtype).name}")
    if a.dtype.kind == "f" and a.size and not np.isfinite(a).all():
        _fail(where, member, f"'{key}' holds NaN or infinite values")
    return a.astype(dtype, copy=False)


def _shape_text(shape: tuple) -> str:
    return "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _index(where: str, member: str, key: str, a: np.ndarray, n: int, what: str) -> None:
    if a.size and (a.min() < 0 or a.max() >= n):
        _fail(where, member, f"'{key}' indexes {what} {int(a.min())}..{int(a.max())}, expected 0..{n - 1}")


def validate_template(t: Template, where: str = "") -> Template:
    """Check every array of ``t`` (shapes, dtypes, index ranges, UVs inside the layout)
    and return it with the canonical dtypes; the first problem is one InputError line
    ``template <where>: member '<member>': <what was expected>``."""
    where = where or t.name
    v = _arr(where, "mesh", "vertices", t.vertices, (None, 3), "f", np.float32)
    V = len(v)
    if V == 0:
        _fail(where, "mesh", "'vertices' is empty, expected (V, 3) with V > 0")
    f = _arr(where, "mesh", "faces", t.faces, (None, 3), "iu", np.int32)
    uv = _arr(where, "mesh", "uvs", t.uvs, (None, 2), "f", np.float32)
    fuv = _arr(where, "mesh", "face_uvs", t.face_uvs, (len(f), 3), "iu", np.int32)
    _index(where, "mesh", "faces", f, V, "vertices")
    _index(where, "mesh", "face_uvs", fuv, len(uv), "uvs")
    if uv.size and (uv.min() < 0.0 or uv.max() > 1.0):
        _fail(where, "mesh", f"'uvs' span [{uv.min():.4g}, {uv.max():.4g}], expected one square layout in [0, 1]^2 "
              "(multi-tile UVs: pack them with capture_pipeline.geometry.uv.pack_udim)")
    tm = _arr(where, "tracked_mask", "tracked_mask", t.tracked_mask, (V,), "b", bool)
    if not tm.any():
        _fail(where, "tracked_mask", "no vertex is tracked, expected a (V,) bool mask with some True")
    names = tuple(str(s) for s in (t.region_names or ()))
    if not names or len(set(names)) != len(names) or not all(names):
        _fail(where, "regions", f"names {list(names)}: expected a non-empty list of distinct non-empty names")
    reg = _arr(where, "regions", "labels", t.regions, (V,), "iu", np.int16)
    _index(where, "regions", "labels", reg, len(names), "region names")
    lm = _arr(where, "landmarks", "landmarks68", t.landmarks68, (N_LANDMARKS,), "iu", np.int32)
    _index(where, "landmarks", "landmarks68", lm, V, "vertices")
    if not tm[lm].all():
        _fail(where, "landmarks", f"landmarks {np.flatnonzero(~tm[lm]).tolist()} are on untracked vertices, "
              "expected every landmark on the tracked surface")
    blink = dict(t.blink or {})
    for k in BLINK_NAMES:
        if k not in blink:
            _fail(where, "blink", f"missing delta '{k}', expected ({V}, 3) float32 mm")
        blink[k] = _arr(where, "blink", k, blink[k], (V, 3), "f", np.float32)
        if not np.any(blink[k]):
            _fail(where, "blink", f"'{k}' is all zero, expected the eye-closing offsets")
    en, ed = t.expression_names, t.expression_deltas
    if (en is None) != (ed is None):
        _fail(where, "expressions", "expected both the names and the deltas, or neither")
    if ed is not None:
        en = tuple(str(s) for s in en)
        if len(set(en)) != len(en):
            _fail(where, "expressions", "names are not distinct")
        ed = _arr(where, "expressions", "deltas", ed, (len(en), V, 3), "f", np.float32)
    idd = t.identity_deltas
    if idd is not None:
        idd = _arr(where, "identity", "deltas", idd, (None, V, 3), "f", np.float32)
    alb = np.asarray(t.albedo)
    if alb.ndim != 3 or alb.shape[2] != 3 or alb.shape[0] != alb.shape[1] or alb.shape[0] == 0:
        _fail(where, "albedo", f"image of shape {alb.shape}, expected a square (S, S, 3) RGB texture")
    if alb.dtype not in (np.uint8, np.float32):
        _fail(where, "albedo", f"dtype {alb.dtype}, expected uint8 (8-bit sRGB) or float32 (linear)")
    al = np.asarray(t.alpha)
    if al.ndim != 2 or al.shape[0] != al.shape[1] or al.shape[0] == 0:
        _fail(where, "alpha", f"image of shape {al.shape}, expected a square (S, S) grey mask")
    if al.dtype != np.uint8:
        _fail(where, "alpha", f"dtype {al.dtype}, expected uint8 (255 = captured texture used)")
    return Template(name=t.name, vertices=v, faces=f, uvs=uv, face_uvs=fuv, tracked_mask=tm, regions=reg,
                    region_names=names, landmarks68=lm, blink=blink, albedo=alb, alpha=al,
                    expression_names=en, expression_deltas=ed, identity_deltas=idd,
                    provenance=dict(t.provenance or {}))
