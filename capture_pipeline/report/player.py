"""The 4D player's compact per-frame data, and three.js as one classic script.

Vertices travel quantised: ``q = rint((x - base) / step)`` as int16 per axis, ``x (F, V, 3)``
float mm, ``base (V, 3)`` float32 mm (the subject's reference shape), ``step`` mm (a power of
two, so ``base + q * step`` is what the browser computes too); the quantisation error is at
most ``step / 2`` per axis.  A chunk of frames is packed as the frame-to-frame differences of
``q`` (its first frame against zero, so every chunk decodes alone; int16 arithmetic wraps,
which the browser's ``Int16Array`` does too, so the round trip is exact), their low bytes
then their high bytes (byte planes deflate better), deflated (RFC 1950 zlib, what the
browser's ``DecompressionStream('deflate')`` reads).

The page loads its data as classic ``<script>`` files that hand base64 strings to the
player (``file://`` pages may not ``fetch``, and an ``<img>`` of another file would taint a
WebGL texture): ``meta.js`` (topology, reference, pose, chunk list) and
``chunk_<k>.js`` (a chunk's packed vertices and its textures as JPEG data URLs).

:func:`classic_three` turns the vendored ES modules (``vendor/three/``: ``three.core.js``,
``three.module.js``, ``OrbitControls.js``, three.js r187 from npm, MIT, see ``LICENSE``)
into one classic script defining ``window.THREE``: Chromium loads no ES module from
``file://`` (the module fetch is a CORS request, and a file has no origin).  The transform
rewrites only the files' top-level ``import {..} from`` / ``export {..}`` statements and
refuses any other form.
"""

from __future__ import annotations

import base64
import json
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from capture_pipeline.errors import InputError

VENDOR = Path(__file__).with_name("vendor") / "three"
#: Vertex quantisation step (mm): 1/16 mm, error <= 0.031 mm, 30x below the tracker's
#: ~1 mm error and 13x below a pixel of the player's 512 px view of a 200 mm head; on the
#: demo's tracked subject 13.4 KB a frame deflated (1/64 mm: 24.7 KB); int16 then spans
#: +-2048 mm around the reference.
STEP_MM = 1.0 / 16.0
_I16 = np.iinfo(np.int16)


def quantise(vertices: np.ndarray, base: np.ndarray, step: float = STEP_MM) -> np.ndarray:
    """``(F, V, 3)`` int16 ``rint((vertices - base) / step)`` of ``vertices (F, V, 3)`` mm
    against ``base (V, 3)`` mm; InputError where an offset leaves the int16 range."""
    v = np.asarray(vertices, np.float64)
    b = np.asarray(base, np.float64)
    if v.ndim != 3 or v.shape[2] != 3 or b.shape != v.shape[1:]:
        raise InputError(f"player: vertices {v.shape} and base {b.shape} must be (F, V, 3) and (V, 3)")
    if not (np.isfinite(v).all() and np.isfinite(b).all()):
        raise InputError("player: vertices or base hold NaN or inf")
    q = np.rint((v - b) / step)
    if q.size and (q.min() < _I16.min or q.max() > _I16.max):
        raise InputError(f"player: an offset of {np.abs(v - b).max():.1f} mm from the base is beyond "
                         f"int16 x {step} mm = {_I16.max * step:.0f} mm")
    return q.astype(np.int16)


def dequantise(q: np.ndarray, base: np.ndarray, step: float = STEP_MM) -> np.ndarray:
    """``(F, V, 3)`` float32 ``base + q * step`` (what the player computes)."""
    return (np.asarray(base, np.float32)[None] + np.asarray(q, np.float32) * np.float32(step)).astype(np.float32)


def pack_frames(q: np.ndarray) -> bytes:
    """``q (n, V, 3)`` int16 -> deflated byte planes of its frame-to-frame differences."""
    q = np.asarray(q)
    if q.dtype != np.int16 or q.ndim != 3 or q.shape[2] != 3:
        raise InputError(f"player: packed frames must be (n, V, 3) int16, got {q.shape} {q.dtype}")
    d = np.diff(q, axis=0, prepend=np.zeros((1, *q.shape[1:]), np.int16))  # wraps mod 2^16
    u = d.astype("<i2").reshape(-1).view(np.uint8).reshape(-1, 2)
    return zlib.compress(np.ascontiguousarray(u.T).tobytes(), 9)


def unpack_frames(data: bytes, n: int, n_vertices: int) -> np.ndarray:
    """Inverse of :func:`pack_frames`: ``(n, V, 3)`` int16 (the browser's decoder, in numpy)."""
    raw = np.frombuffer(zlib.decompress(data), np.uint8)
    if raw.size != 2 * n * n_vertices * 3:
        raise InputError(f"player: packed chunk holds {raw.size} bytes, expected {2 * n * n_vertices * 3}")
    planes = raw.reshape(2, -1)
    d = (planes[0].astype(np.uint16) | (planes[1].astype(np.uint16) << 8)).view(np.int16)
    return np.cumsum(d.reshape(n, n_vertices, 3), axis=0, dtype=np.int16)


def unweld(faces: np.ndarray, face_uvs: np.ndarray, uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One render vertex per distinct (vertex, UV) corner: ``vmap (N,)`` int32 mesh vertex
    of each, ``uv (N, 2)`` float32, ``index (F, 3)`` uint32 triangles over them (WebGL
    indexes positions and UVs together; seams need split vertices)."""
    faces = np.asarray(faces, np.int64)
    face_uvs = np.asarray(face_uvs, np.int64)
    if faces.shape != face_uvs.shape or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"player: faces {faces.shape} and face_uvs {face_uvs.shape} must both be (F, 3)")
    pairs = np.stack([faces.reshape(-1), face_uvs.reshape(-1)], axis=1)
    uniq, inv = np.unique(pairs, axis=0, return_inverse=True)
    return (uniq[:, 0].astype(np.int32), np.asarray(uvs, np.float32)[uniq[:, 1]],
            inv.reshape(-1, 3).astype(np.uint32))


def b64(data: bytes | np.ndarray) -> str:
    """Base64 of bytes, or of an array's little-endian bytes."""
    if isinstance(data, np.ndarray):
        data = np.ascontiguousarray(data).astype(data.dtype.newbyteorder("<")).tobytes()
    return base64.b64encode(data).decode("ascii")


def js_call(fn: str, payload: dict) -> bytes:
    """``<fn>(<payload as JSON>);``: a classic script handing data to the page."""
    return f"{fn}({json.dumps(payload, sort_keys=True, separators=(',', ':'))});\n".encode("utf-8")


# ------------------------------------------------------------------ three.js, classic

_IMPORT = re.compile(r"^import\s*\{([^}]*)\}\s*from\s*['\"][^'\"]+['\"]\s*;?[ \t]*$", re.M)
_EXPORT_FROM = re.compile(r"^export\s*\{([^}]*)\}\s*from\s*['\"][^'\"]+['\"]\s*;?[ \t]*$", re.M)
_EXPORT = re.compile(r"^export\s*\{([^}]*)\}\s*;?[ \t]*$", re.M)
_LEFT = re.compile(r"^\s*(import|export)\b", re.M)


def _names(spec: str, pattern: str) -> str:
    out = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        a, _, b = (s.strip() for s in part.partition(" as "))
        out.append(pattern.format(a=a, b=b or a))
    return ", ".join(out)


def esm_to_classic(src: str, name: str, namespace: str = "THREE") -> str:
    """One ES module whose only module syntax is top-level ``import {a, b as c} from '..'``
    (taken from ``window.<namespace>``), ``export {..} from '..'`` (dropped: the names are
    already there) and ``export {a, b as c}`` (assigned onto it), as a classic script: the
    module body inside a strict function.  ValueError on any other import or export."""
    body = _IMPORT.sub(lambda m: f"const {{ {_names(m.group(1), '{a}: {b}')} }} = {namespace};", src)
    body = _EXPORT_FROM.sub("", body)
    body = _EXPORT.sub(lambda m: f"Object.assign({namespace}, {{ {_names(m.group(1), '{b}: {a}')} }});", body)
    left = _LEFT.search(body)
    if left:
        line = body[:left.start()].count("\n") + 1
        raise ValueError(f"{name}: line {line}: module syntax the classic wrapper does not handle")
    return (f"/* {name}: the ES module wrapped as a classic script by capture_pipeline.report.player */\n"
            f"(function () {{\n'use strict';\n{body}\n}})();\n")


def classic_three(vendor: Path = VENDOR) -> str:
    """The vendored three.js core, renderer and OrbitControls as one classic script."""
    parts = ["window.THREE = window.THREE || {};\n"]
    for f in ("three.core.js", "three.module.js", "OrbitControls.js"):
        parts.append(esm_to_classic((vendor / f).read_text("utf-8"), f))
    return "".join(parts)


def three_version(vendor: Path = VENDOR) -> str:
    return json.loads((vendor / "VERSION.json").read_text("utf-8"))["version"]


# ------------------------------------------------------------------ a subject's player

@dataclass
class Player:
    """One subject's 4D player: ``vertices (F, V, 3)`` float32 mm in the display frame
    (the template's canonical frame) moved per frame by ``pose (F, 4, 4)``; ``faces``,
    ``face_uvs (F', 3)``, ``uvs (T, 2)`` the topology; ``reference (V, 3)`` mm the base the
    offsets are quantised against; ``textures`` one JPEG per frame (or none); ``audio`` a
    WAV whose time 0 is frame ``first_frame``'s start; ``gt (F, V, 3)`` the ground truth in
    the same display frame, or None."""

    owner: str
    fps: float
    first_frame: int
    faces: np.ndarray
    uvs: np.ndarray
    face_uvs: np.ndarray
    reference: np.ndarray
    vertices: np.ndarray
    pose: np.ndarray
    textures: list = field(default_factory=list)
    audio: bytes | None = None
    gt: np.ndarray | None = None
    gt_label: str = ""
    source: str = ""
    texture_source: str = ""

    @property
    def n_frames(self) -> int:
        return int(len(self.vertices))


def chunk_frames(fps: float) -> int:
    """Frames per data chunk: one second (the player starts after the first)."""
    return max(1, int(round(fps)))


def player_files(pl: Player) -> tuple[dict[str, bytes], dict]:
    """The player's data files (``meta.js``, ``chunk_<k>.js``, ``audio.wav``: names relative
    to its data folder) and their sizes: ``{"total", "topology", "per_frame", "audio",
    "audio_per_s", "n_frames", "fps", "projected_minute_60fps"}`` bytes.  The projection
    takes the measured bytes per frame (vertices + texture + pose) times 3600 frames plus
    the topology and a minute of audio: consecutive frames 1/60 s apart differ less than
    these, so it is an upper estimate."""
    F = pl.n_frames
    V = int(np.asarray(pl.reference).shape[0])
    if np.asarray(pl.vertices).shape != (F, V, 3) or np.asarray(pl.pose).shape != (F, 4, 4):
        raise InputError(f"player {pl.owner}: vertices {np.shape(pl.vertices)} / pose {np.shape(pl.pose)} "
                         f"must be ({F}, {V}, 3) / ({F}, 4, 4)")
    if pl.textures and len(pl.textures) != F:
        raise InputError(f"player {pl.owner}: {len(pl.textures)} textures for {F} frames")
    vmap, uv, index = unweld(pl.faces, pl.face_uvs, pl.uvs)
    q = quantise(pl.vertices, pl.reference)
    gq = gbase = None
    if pl.gt is not None:
        gbase = np.asarray(pl.gt, np.float32).mean(axis=0)
        gq = quantise(pl.gt, gbase)
    n = chunk_frames(pl.fps)
    files: dict[str, bytes] = {}
    chunks = []
    per_frame = 0
    for k, a in enumerate(range(0, F, n)):
        b = min(a + n, F)
        payload = {"k": k, "start": a, "n": b - a, "verts": b64(pack_frames(q[a:b])),
                   "pose": b64(np.asarray(pl.pose[a:b], np.float32)),
                   "gt": b64(pack_frames(gq[a:b])) if gq is not None else None,
                   "tex": [("data:image/jpeg;base64," + b64(t)) for t in pl.textures[a:b]]}
        name = f"chunk_{k:04d}.js"
        files[name] = js_call("CP_PLAYER.chunk", payload)
        per_frame += len(files[name])
        chunks.append({"file": name, "start": a, "n": b - a})
    meta = {"owner": pl.owner, "fps": pl.fps, "first_frame": pl.first_frame, "n_frames": F,
            "n_vertices": V, "step": STEP_MM, "chunks": chunks, "vmap": b64(vmap.astype(np.uint32)),
            "uv": b64(uv.astype(np.float32)), "index": b64(index.astype(np.uint32)),
            "base": b64(np.asarray(pl.reference, np.float32)), "textured": bool(pl.textures),
            "gt_base": b64(gbase) if gbase is not None else None, "gt_label": pl.gt_label,
            "audio": "audio.wav" if pl.audio else None}
    files["meta.js"] = js_call("CP_PLAYER.meta", meta)
    if pl.audio:
        files["audio.wav"] = bytes(pl.audio)
    audio = len(pl.audio or b"")
    audio_per_s = audio / (F / pl.fps) if audio else 0.0
    topology = len(files["meta.js"])
    sizes = {"n_frames": F, "fps": pl.fps, "n_vertices": V, "total": sum(len(v) for v in files.values()),
             "topology": topology, "per_frame": per_frame / F, "audio": audio, "audio_per_s": audio_per_s,
             "texture_per_frame": sum(len(t) for t in pl.textures) * 4 / 3 / F if pl.textures else 0.0,
             "projected_minute_60fps": topology + 3600 * per_frame / F + 60 * audio_per_s}
    return files, sizes
