"""Texel -> (triangle, barycentric) maps of a UV layout, with a gutter around islands.

A :class:`TexelMap` describes an ``R x R`` texture in image-array order (row 0 at the top,
the texel of flat index ``k`` is ``img.reshape(-1)[k]``; its UV centre follows
:mod:`capture_pipeline.geometry.uv`).  It lists, compactly, only the texels that matter:

* ``texel (N,) int32``  flat index of each listed texel;
* ``tri (N,) int32``    the triangle (row of ``face_uvs`` / ``faces``) it lies on;
* ``bary (N, 2) float32`` weights of that triangle's first two corners (third = 1 - sum);
* ``inside (N,) bool``  True for texels whose centre lies in a UV triangle; False for
  *gutter* texels (up to ``gutter`` texels outside an island), whose barycentrics are
  extrapolated on the nearest island texel's triangle so that geometry continues
  smoothly past the island edge;
* ``src (N,) int32``    for gutter texels the compact index of the nearest inside texel
  (itself for inside texels): colours are copied from there so that filtering a texture
  near a seam never mixes in another island or the background.

The map depends only on the UV layout (``uvs``, ``face_uvs``), the resolution and the
gutter width; :func:`layout_digest` content-addresses it and :func:`get_texel_map` keeps
an in-process memo so every frame and subject of a topology reuses one build, and, given
a stage's ``inputs.memo``, shares its serialised bytes (:meth:`TexelMap.to_bytes`) with
every other process through it.  Nothing here knows the store.
"""

from __future__ import annotations

import io
import threading
from collections import OrderedDict
from dataclasses import dataclass

import blake3
import cv2
import numpy as np

from capture_pipeline.geometry.raster import rasterize_ids
from capture_pipeline.geometry.triangle import barycentric_of
from capture_pipeline.geometry.uv import uv_to_pixel

#: Bump when the map's contents change for the same inputs.
MAP_VERSION = "1"


@dataclass(frozen=True)
class TexelMap:
    resolution: int
    gutter: int
    texel: np.ndarray
    tri: np.ndarray
    bary: np.ndarray
    inside: np.ndarray
    src: np.ndarray
    digest: str = ""

    @property
    def n(self) -> int:
        return int(self.texel.size)

    def rows_cols(self) -> tuple[np.ndarray, np.ndarray]:
        """Image-array row and column of every listed texel."""
        return np.divmod(self.texel, self.resolution)

    def owner_at(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Triangle of the inside texel at each ``(rows, cols)`` (-1 for gutter and
        unlisted texels): what ``scatter(where(inside, tri, -1), fill=-1)[rows, cols]``
        gives, by binary search in the sorted ``texel`` list instead of an ``(R, R)`` image."""
        flat = np.asarray(rows, np.int64) * self.resolution + np.asarray(cols, np.int64)
        if self.n == 0:
            return np.full(flat.shape, -1, np.int64)
        texel = np.asarray(self.texel)
        order = np.argsort(flat, axis=None, kind="stable")  # sorted keys: near pages in turn
        k = np.empty(flat.size, np.int64)
        # keys in the list's dtype: mixed dtypes would cast (copy) the whole list
        k[order] = np.searchsorted(texel, flat.reshape(-1)[order].astype(texel.dtype))
        k = np.minimum(k, self.n - 1).reshape(flat.shape)
        hit = (texel[k] == flat) & np.asarray(self.inside)[k]
        return np.where(hit, np.asarray(self.tri)[k].astype(np.int64), -1)

    def scatter(self, values: np.ndarray, fill: float = 0.0, dtype=None) -> np.ndarray:
        """Compact per-texel values ``(N, ...)`` -> dense ``(R, R, ...)`` image."""
        values = np.asarray(values)
        out = np.full((self.resolution * self.resolution,) + values.shape[1:], fill,
                      dtype=dtype or values.dtype)
        out[self.texel] = values
        return out.reshape((self.resolution, self.resolution) + values.shape[1:])

    def to_bytes(self) -> bytes:
        """Serialise as an ``.npz`` (uncompressed; the arrays are incompressible)."""
        buf = io.BytesIO()
        np.savez(buf, resolution=np.int64(self.resolution), gutter=np.int64(self.gutter),
                 texel=self.texel, tri=self.tri, bary=self.bary, inside=self.inside,
                 src=self.src, digest=np.array(self.digest))
        return buf.getvalue()

    @staticmethod
    def open(path: str) -> "TexelMap":
        """Memory-map a serialised map (:meth:`to_bytes`'s uncompressed ``.npz``) read-only:
        no copy, and arrays a caller never touches (``tri``/``bary`` of a full-resolution
        map that only needs ``texel``/``src``) are never read from disk."""
        import struct
        import zipfile

        arrays = {}
        with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
            for info in zf.infolist():
                if info.compress_type != zipfile.ZIP_STORED:
                    raise ValueError(f"{path}: member {info.filename} is compressed")
                fh.seek(info.header_offset)
                local = fh.read(30)
                name_len, extra_len = struct.unpack("<HH", local[26:30])
                fh.seek(info.header_offset + 30 + name_len + extra_len)
                version = np.lib.format.read_magic(fh)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, fortran, dtype = read_header(fh)
                if dtype.hasobject or fortran:
                    raise ValueError(f"{path}: member {info.filename} is not a plain array")
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                count = int(np.prod(shape)) if shape else 1
                arrays[key] = (np.memmap(path, dtype=dtype, mode="r", offset=fh.tell(), shape=shape)
                               if count else np.zeros(shape, dtype))
        a = arrays
        return TexelMap(int(a["resolution"][()]), int(a["gutter"][()]), a["texel"], a["tri"],
                        a["bary"], a["inside"], a["src"], str(np.asarray(a["digest"])[()]))

    @staticmethod
    def from_bytes(data: bytes) -> "TexelMap":
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return TexelMap(int(z["resolution"]), int(z["gutter"]), z["texel"], z["tri"],
                            z["bary"], z["inside"], z["src"], str(z["digest"]))


def layout_digest(uvs: np.ndarray, face_uvs: np.ndarray, resolution: int, gutter: int) -> str:
    """BLAKE3 content address of a texel map: UV layout bytes + resolution + gutter."""
    h = blake3.blake3()
    h.update(f"texel_map/{MAP_VERSION}/{int(resolution)}/{int(gutter)}/".encode())
    h.update(np.ascontiguousarray(uvs, dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(face_uvs, dtype=np.int32).tobytes())
    return h.hexdigest()


def build_texel_map(uvs: np.ndarray, face_uvs: np.ndarray, resolution: int,
                    gutter: int = 4) -> TexelMap:
    """Rasterise the UV layout (``uvs (T, 2)`` in [0, 1]^2, ``face_uvs (F, 3)``) at
    ``resolution`` and add a ``gutter``-texel band around every island."""
    R = int(resolution)
    uvs = np.asarray(uvs, dtype=np.float64)
    face_uvs = np.asarray(face_uvs, dtype=np.int64)
    if uvs.ndim != 2 or uvs.shape[1] != 2:
        raise ValueError(f"build_texel_map: uvs must have shape (T, 2), got {uvs.shape}")
    if face_uvs.ndim != 2 or face_uvs.shape[1] != 3:
        raise ValueError(f"build_texel_map: face_uvs must have shape (F, 3), got {face_uvs.shape}")
    if R < 1 or gutter < 0:
        raise ValueError(f"build_texel_map: resolution must be >= 1 and gutter >= 0, got {R}, {gutter}")
    xy = uv_to_pixel(uvs, R, R)
    tri_img, bary_img = rasterize_ids(xy, face_uvs, R, R)
    covered = tri_img >= 0
    tri_flat = tri_img.reshape(-1)
    bary_flat = bary_img.reshape(-1, 2)
    inside_idx = np.flatnonzero(covered)
    if gutter > 0 and inside_idx.size:
        # nearest covered texel of every texel: OpenCV labels each zero pixel of the
        # input separately (DIST_LABEL_PIXEL) and every pixel with its nearest one's label
        dist, labels = cv2.distanceTransformWithLabels(
            (~covered).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
        labels = labels.reshape(-1)
        lab2flat = np.zeros(int(labels.max()) + 1, dtype=np.int64)
        lab2flat[labels[inside_idx]] = inside_idx
        gut_idx = np.flatnonzero((~covered).reshape(-1) & (dist.reshape(-1) <= gutter + 1e-3))
        nearest = lab2flat[labels[gut_idx]]
        del dist, labels
    else:
        gut_idx = np.zeros(0, dtype=np.int64)
        nearest = gut_idx
    texel = np.concatenate([inside_idx, gut_idx])
    order = np.argsort(texel, kind="stable")
    texel = texel[order]
    inside = np.concatenate([np.ones(inside_idx.size, bool), np.zeros(gut_idx.size, bool)])[order]
    src_flat = np.concatenate([inside_idx, nearest])[order]
    tri = tri_flat[src_flat].astype(np.int32)
    bary = bary_flat[texel].copy()
    if gut_idx.size:
        g = ~inside
        rows, cols = np.divmod(texel[g], R)
        pts = np.stack([cols, rows], axis=1).astype(np.float64)
        bary[g] = barycentric_of(pts, xy[face_uvs[tri[g]]]).astype(np.float32)
    # compact index of each texel's source (searchsorted: texel is sorted)
    src = np.searchsorted(texel, src_flat).astype(np.int32)
    return TexelMap(R, int(gutter), texel.astype(np.int32), tri, bary.astype(np.float32),
                    inside, src, layout_digest(uvs, face_uvs, R, gutter))


_MEMO: "OrderedDict[str, TexelMap]" = OrderedDict()
_MEMO_LOCK = threading.Lock()
#: Maps kept in memory per process (an 8K map is ~0.6 GB).
MEMO_SIZE = 3
#: The member name and schema of a texel map kept in a stage's memo.
MEMO_MEMBER = "texel_map.npz"
MEMO_SCHEMA = "texel_map"


def _recall(key: str) -> "TexelMap | None":
    with _MEMO_LOCK:
        tm = _MEMO.get(key)
        if tm is not None:
            _MEMO.move_to_end(key)
    return tm


def _remember(key: str, tm: TexelMap) -> None:
    with _MEMO_LOCK:
        _MEMO[key] = tm
        _MEMO.move_to_end(key)
        while len(_MEMO) > MEMO_SIZE:
            _MEMO.popitem(last=False)


def get_texel_map(uvs: np.ndarray, face_uvs: np.ndarray, resolution: int, gutter: int = 4,
                  memo=None) -> TexelMap:
    """:func:`build_texel_map`, memoised in-process by :func:`layout_digest` and, given
    ``memo`` (a stage's ``inputs.memo``, :class:`capture_pipeline.engine.stage.Memo`),
    kept there under that key as ``texel_map.npz``: every process, frame and subject with
    this layout reads it (memory-mapped when it is a local file) instead of rebuilding it.
    A map already in this process's memo is still handed to ``memo`` when it lacks it, so
    what an artifact references does not depend on what the process ran before."""
    key = layout_digest(uvs, face_uvs, resolution, gutter)
    tm = _recall(key)
    if memo is not None:
        built: list[TexelMap] = []

        def build() -> bytes:
            built.append(tm if tm is not None else build_texel_map(uvs, face_uvs, resolution, gutter))
            return built[0].to_bytes()

        m = memo.get(key, build, schema=MEMO_SCHEMA, name=MEMO_MEMBER, media_type="application/x-npz",
                     attrs={"resolution": int(resolution), "gutter": int(gutter), "layout_digest": key})
        if tm is None:
            tm = built[0] if built else _open_memoised(m, key)
    if tm is None:
        tm = build_texel_map(uvs, face_uvs, resolution, gutter)
    _remember(key, tm)
    return tm


def _open_memoised(m, key: str) -> "TexelMap | None":
    """The map in memoised bytes ``m``, or None (then built here) when they do not hold it."""
    try:
        tm = TexelMap.open(m.path) if m.path else TexelMap.from_bytes(m.bytes())
    except Exception:  # damaged bytes: `verify` reports them; this process builds its own
        return None
    return tm if tm.digest == key else None


def interpolate(tm: TexelMap, corner_values: np.ndarray, faces: np.ndarray, normalise: bool = False
                ) -> np.ndarray:
    """Barycentric interpolation of per-vertex values ``(V, C)`` at every listed texel of
    ``tm``, using the triangles' vertex indices ``faces (F, 3)`` -> ``(N, C)`` float32
    (``v2 + b0 (v0 - v2) + b1 (v1 - v2)``, compiled); with ``normalise`` each row is scaled
    to unit length (normals)."""
    vals = np.ascontiguousarray(corner_values, dtype=np.float32)
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or vals.ndim != 2:
        raise ValueError(f"interpolate: expected values (V, C) and faces (F, 3), got {vals.shape} "
                         f"and {faces.shape}")
    from capture_pipeline.geometry.texel_kernels import interpolate_texels  # numba, on first use

    out = np.empty((tm.tri.shape[0], vals.shape[1]), np.float32)
    interpolate_texels(np.ascontiguousarray(tm.tri, np.int32), np.ascontiguousarray(tm.bary, np.float32),
                 np.ascontiguousarray(faces, np.int64), vals, out, bool(normalise))
    return out
