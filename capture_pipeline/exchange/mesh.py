"""Wavefront OBJ meshes with separate position and texture-coordinate indices.

A mesh here is: ``vertices`` ``(V, 3)`` float (mm in this project), ``faces`` ``(F, 3)``
int32 into ``vertices``, optionally ``uvs`` ``(T, 2)`` float32 (OBJ convention, origin
bottom-left) and ``face_uvs`` ``(F, 3)`` int32 into ``uvs`` (same corner order as
``faces``).  A vertex on a UV seam has one position and several UVs, which is why the two
index arrays are separate, as in the OBJ ``f a/ta b/tb c/tc`` statement (1-based).

Writers return bytes (deterministic text, fixed decimals); readers take bytes.
Polygons with more than three corners are fan-triangulated on reading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture_pipeline.errors import InputError


@dataclass(frozen=True)
class ObjMesh:
    """An OBJ mesh as arrays (see the module docstring for shapes)."""

    vertices: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray | None = None
    face_uvs: np.ndarray | None = None


def _block(prefix: str, arr: np.ndarray, fmt: str) -> str:
    """Rows of ``arr`` as ``"<prefix> <fmt> <fmt> ...\n"`` lines.

    One ``%`` over the whole array (a C loop) instead of one per row: the same text as
    ``numpy.savetxt`` with this format, ~3x faster.
    """
    if len(arr) == 0:
        return ""
    row = prefix + " " + " ".join([fmt] * arr.shape[1]) + "\n"
    return (row * len(arr)) % tuple(arr.ravel().tolist())


#: The ``vt`` and ``f`` text of recently written topologies: a mesh sequence shares one
#: template, so only its ``v`` block changes from frame to frame.
_TOPOLOGY_TEXT: dict[bytes, str] = {}


def _topology_text(t: np.ndarray, ft: np.ndarray, f: np.ndarray) -> str:
    import hashlib

    h = hashlib.blake2b(digest_size=20)
    for a in (t, ft, f):
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    key = h.digest()
    text = _TOPOLOGY_TEXT.get(key)
    if text is None:
        inter = np.stack([f + 1, ft + 1], axis=2).reshape(len(f), 6)
        faces_text = ("f %d/%d %d/%d %d/%d\n" * len(inter)) % tuple(inter.ravel().tolist()) if len(inter) else ""
        text = _block("vt", t, "%.6f") + faces_text
        if len(_TOPOLOGY_TEXT) >= 4:
            _TOPOLOGY_TEXT.pop(next(iter(_TOPOLOGY_TEXT)))
        _TOPOLOGY_TEXT[key] = text
    return text


def write_obj(vertices: np.ndarray, faces: np.ndarray, uvs: np.ndarray | None = None,
              face_uvs: np.ndarray | None = None, *, decimals: int = 5,
              header: str | None = None) -> bytes:
    """Encode a triangle mesh (optionally with UVs) as OBJ bytes."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"write_obj: vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"write_obj: faces must be (F, 3), got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("write_obj: face index out of range of vertices")
    parts = []
    if header:
        parts.append("".join(f"# {line}\n" for line in header.splitlines()))
    parts.append(_block("v", v, f"%.{decimals}f"))
    if (uvs is None) != (face_uvs is None):
        raise ValueError("write_obj: uvs and face_uvs must be given together")
    if uvs is not None:
        t = np.asarray(uvs, dtype=np.float64)
        ft = np.asarray(face_uvs, dtype=np.int64)
        if t.ndim != 2 or t.shape[1] != 2:
            raise ValueError(f"write_obj: uvs must be (T, 2), got {t.shape}")
        if ft.shape != f.shape:
            raise ValueError(f"write_obj: face_uvs shape {ft.shape} != faces shape {f.shape}")
        if ft.size and (ft.min() < 0 or ft.max() >= len(t)):
            raise ValueError("write_obj: face_uvs index out of range of uvs")
        parts.append(_topology_text(t, ft, f))
    else:
        parts.append(_block("f", f + 1, "%d"))
    return "".join(parts).encode("ascii")


def _parse_floats(lines: list[str], n: int, what: str, name: str) -> np.ndarray:
    if not lines:
        return np.zeros((0, n), dtype=np.float64)
    try:
        rows = [ln.split()[1:n + 1] for ln in lines]
        arr = np.array(rows, dtype=np.float64)
    except ValueError:
        raise InputError(f"{name}: malformed '{what}' line (expected {n} numbers)") from None
    if arr.ndim != 2 or arr.shape[1] != n:
        raise InputError(f"{name}: malformed '{what}' line (expected {n} numbers)")
    return arr


def read_obj(data: bytes, name: str = "<obj>") -> ObjMesh:
    """Decode OBJ bytes (``v``, ``vt``, ``f`` statements; others are ignored)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{name}: OBJ is not UTF-8/ASCII text") from None
    v_lines, vt_lines, f_lines = [], [], []
    for ln in text.splitlines():
        if ln.startswith("v "):
            v_lines.append(ln)
        elif ln.startswith("vt "):
            vt_lines.append(ln)
        elif ln.startswith("f "):
            f_lines.append(ln)
    vertices = _parse_floats(v_lines, 3, "v", name)
    uvs = _parse_floats(vt_lines, 2, "vt", name) if vt_lines else None
    pos_idx, uv_idx = [], []
    has_uv = None
    for k, ln in enumerate(f_lines):
        corners = ln.split()[1:]
        if len(corners) < 3:
            raise InputError(f"{name}: face {k} has {len(corners)} corners, expected >= 3")
        pi, ti = [], []
        for c in corners:
            fields = c.split("/")
            try:
                pi.append(int(fields[0]))
                ti.append(int(fields[1]) if len(fields) > 1 and fields[1] else 0)
            except ValueError:
                raise InputError(f"{name}: face {k}: malformed corner {c!r}") from None
        this_uv = all(t != 0 for t in ti)
        if has_uv is None:
            has_uv = this_uv
        elif has_uv != this_uv:
            raise InputError(f"{name}: face {k}: some faces have texture indices, others not")
        for j in range(1, len(pi) - 1):  # fan triangulation
            pos_idx.append((pi[0], pi[j], pi[j + 1]))
            uv_idx.append((ti[0], ti[j], ti[j + 1]))
    faces = np.array(pos_idx, dtype=np.int64).reshape(-1, 3)
    # negative indices are relative to the end (OBJ spec)
    faces = np.where(faces < 0, faces + len(vertices), faces - 1)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise InputError(f"{name}: face index out of range (have {len(vertices)} vertices)")
    face_uvs = None
    if has_uv:
        if uvs is None:
            raise InputError(f"{name}: faces reference texture coordinates but there are no 'vt'")
        ft = np.array(uv_idx, dtype=np.int64).reshape(-1, 3)
        ft = np.where(ft < 0, ft + len(uvs), ft - 1)
        if ft.size and (ft.min() < 0 or ft.max() >= len(uvs)):
            raise InputError(f"{name}: texture index out of range (have {len(uvs)} 'vt')")
        face_uvs = ft.astype(np.int32)
    return ObjMesh(vertices=vertices.astype(np.float32), faces=faces.astype(np.int32),
                   uvs=None if uvs is None else uvs.astype(np.float32), face_uvs=face_uvs)
