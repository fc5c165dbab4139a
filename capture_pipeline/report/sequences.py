"""Per-frame views of stored artifacts for the report: the frame scrubber's strips and the
4D player's data (:mod:`capture_pipeline.report.player` packs it).  Read from members the
stages already store; nothing of the pipeline is recomputed, only drawn and re-encoded.

Strips (:class:`capture_pipeline.report.html.Strip`), one image and one value per series
per frame, capture frame numbers:

- ``texture``: ``previews/<frame>.png`` (re-encoded as ``STRIP_SIZE`` JPEG); from
  ``stats/<start>.npy`` the share of the head's texels (those seen in any frame) seen by
  one / two or more cameras and their mean coverage; the mean absolute change of the
  preview from the previous frame (sRGB levels, the flicker a reviewer sees);
- ``blend``: ``previews``; from ``alpha/<start>.npy`` the mean blend alpha over texels the
  capture reaches in any frame; the preview change;
- ``track``: the tracked mesh's wireframe over the camera that saw most of it (the
  ingest's frame, the rig's camera); ``residual`` before/after, ``blink`` left/right, the
  cameras seeing >= 5 % of the face (``views``);
- ``align``: the aligned mesh put back in the world (``world = s R canonical + t``) over
  the same camera; ``residual.npy``, rotation and translation from the median pose.

Images are ``(H, W, 3)`` uint8 sRGB before encoding; vertices float32 mm; angles degrees.
"""

from __future__ import annotations

import io
import math

import cv2
import numpy as np

from capture_pipeline.errors import CorruptError, InputError, PipelineError, StoreError
from capture_pipeline.store import Store

#: Width of a scrubber frame and of the player's texture (px): half the stages' 1024
#: previews, ~25-40 KB a JPEG; a one-minute 60 FPS take stays ~100-150 MB of texture.
STRIP_SIZE = 512
PLAYER_TEXTURE = 512
JPEG_QUALITY = 85
#: Every n-th mesh edge is drawn over a camera image (all of them turn the face solid).
EDGE_STRIDE = 3


def jpeg(rgb: np.ndarray, width: int, quality: int = JPEG_QUALITY) -> bytes:
    """``(H, W, 3)`` uint8 -> JPEG at ``width`` (area-averaged; never enlarged)."""
    from capture_pipeline.exchange.images import encode_jpeg

    h, w = rgb.shape[:2]
    if w > width:
        rgb = cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    return encode_jpeg(np.ascontiguousarray(rgb), quality)


def _decode_rgb(data: bytes, what: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"{what}: not a decodable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def frame_members(view, folder: str) -> dict[int, str]:
    """``{frame: member}`` of ``<folder>/<frame:06d>.<ext>`` members."""
    out = {}
    for m in view.members():
        if m.startswith(folder + "/"):
            stem = m[len(folder) + 1:].split(".")[0]
            if stem.isdigit():
                out[int(stem)] = m
    return dict(sorted(out.items()))


def chunk_series(view, prefix: str) -> np.ndarray:
    """A per-chunk member ``<prefix>/<start>.npy`` concatenated in frame order."""
    names = sorted(m for m in view.members() if m.startswith(prefix + "/") and m.endswith(".npy"))
    if not names:
        raise InputError(f"artifact {view.id[:12]}: no '{prefix}/' members")
    return np.concatenate([np.asarray(view.array(m)) for m in names])


def preview_change(images: list[np.ndarray]) -> list[float | None]:
    """Mean absolute difference (sRGB levels 0..255) of each ``(H, W, 3)`` uint8 image from
    the one before; None for the first."""
    out: list[float | None] = [None]
    for a, b in zip(images, images[1:]):
        out.append(float(np.mean(np.abs(b.astype(np.int16) - a.astype(np.int16)))))
    return out[:len(images)]


def _series(label: str, unit: str, values) -> dict:
    vals = [None if v is None or not math.isfinite(float(v)) else round(float(v), 6) for v in values]
    return {"label": label, "unit": unit, "values": vals}


def _previews(store: Store, view, label: str) -> tuple[list[int], list[np.ndarray]]:
    frames, imgs = [], []
    for f, m in frame_members(view, "previews").items():
        data = view.read_verified(m, label)
        frames.append(f)
        imgs.append(_decode_rgb(data, f"{label} member '{m}'"))
    return frames, imgs


def texture_strip(store: Store, artifact_id: str, fps: float, label: str):
    """The texture stage's strip (see the module docstring)."""
    from capture_pipeline.report.html import Strip

    view = store.view(artifact_id)
    frames, imgs = _previews(store, view, label)
    stats = chunk_series(view, "stats").astype(np.float32)          # (F, S, S, 3)
    if len(stats) != len(frames):
        raise InputError(f"{label}: {len(stats)} stats frames but {len(frames)} previews")
    vc, cov = stats[..., 0], stats[..., 2]
    head = (vc > 0).any(axis=0)
    n = max(int(head.sum()), 1)
    series = {
        "seen": _series("head texels seen by a camera", "share", (vc[:, head] > 0).sum(axis=1) / n),
        "multi": _series("head texels seen by two or more cameras", "share", (vc[:, head] >= 2).sum(axis=1) / n),
        "coverage": _series("mean coverage of the head texels", "alpha", cov[:, head].mean(axis=1)),
        "change": _series("preview change from the previous frame", "sRGB levels", preview_change(imgs)),
    }
    return Strip(frames=frames, fps=fps, images=[jpeg(i, STRIP_SIZE) for i in imgs], series=series,
                 caption="the texture's preview per frame (magenta: island texels no camera saw)")


def blend_strip(store: Store, artifact_id: str, fps: float, label: str):
    """The blend stage's strip."""
    from capture_pipeline.report.html import Strip

    view = store.view(artifact_id)
    frames, imgs = _previews(store, view, label)
    alpha = chunk_series(view, "alpha").astype(np.float32)           # (F, S, S)
    if len(alpha) != len(frames):
        raise InputError(f"{label}: {len(alpha)} alpha frames but {len(frames)} previews")
    reach = (alpha > 0).any(axis=0)
    series = {
        "alpha": _series("mean blend alpha where the capture reaches", "alpha",
                         alpha[:, reach].mean(axis=1) if reach.any() else np.zeros(len(alpha))),
        "change": _series("preview change from the previous frame", "sRGB levels", preview_change(imgs)),
    }
    return Strip(frames=frames, fps=fps, images=[jpeg(i, STRIP_SIZE) for i in imgs], series=series,
                 caption="the blended texture's preview per frame")


# ------------------------------------------------------------------ meshes over images

def mesh_edges(faces: np.ndarray, stride: int = EDGE_STRIDE) -> np.ndarray:
    """``(E, 2)`` every ``stride``-th unique undirected edge of ``faces (F, 3)``."""
    f = np.asarray(faces, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)[::stride]


def wireframe(rgb: np.ndarray, scale: float, cam, vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The mesh ``vertices (V, 3)`` mm projected by ``cam`` (a ``RigCamera``) and its
    ``edges (E, 2)`` drawn over ``rgb`` (the camera image resized by ``scale``)."""
    px, _ = cam.project(np.asarray(vertices, np.float32))
    p = px[edges] * np.float32(scale)                                   # (E, 2, 2)
    ok = np.isfinite(p).all(axis=(1, 2))
    out = rgb.copy()
    lines = np.round(p[ok] * 4).astype(np.int32)                        # 2 fractional bits
    cv2.polylines(out, list(lines), False, (60, 255, 110), 1, cv2.LINE_AA, shift=2)
    return cv2.addWeighted(out, 0.7, rgb, 0.3, 0)


class _Images:
    """A camera's frames from the ingest artifact, shrunk to ``width`` and as 8-bit sRGB."""

    def __init__(self, store: Store, ingest_id: str, cam: str, width: int):
        from capture_pipeline.schemas.capture import FrameReader

        self.reader = FrameReader(store.view(ingest_id))
        self.cam, self.width = cam, width

    def __call__(self, frame: int) -> tuple[np.ndarray, float]:
        from capture_pipeline.imaging.colour import to_srgb8

        raw = self.reader.read_raw(self.cam, frame)
        h, w = raw.shape[:2]
        s = min(1.0, self.width / w)
        if s < 1:
            raw = cv2.resize(raw, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        if raw.dtype == np.uint8 and self.reader.transfer == "srgb":
            img = raw
        else:
            lin = self.reader.decode_table(raw.dtype)[raw] if raw.dtype != np.float32 else raw
            img = to_srgb8(np.clip(lin, 0, 1))
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(img[:, :, :3]), s


def _rig(store: Store, rig_id: str) -> dict:
    from capture_pipeline.schemas.rig import parse_rig

    return parse_rig(store.view(rig_id).json("rig.json"), f"artifact {rig_id[:12]} rig.json")


def _overlay_strip(store, frames, verts, faces, ingest_id, rig_id, cam_id, width):
    rig = _rig(store, rig_id)
    if cam_id not in rig:
        raise InputError(f"rig {rig_id[:12]}: no camera {cam_id!r} to draw the mesh over")
    images = _Images(store, ingest_id, cam_id, width)
    edges = mesh_edges(faces)
    out = []
    for f, v in zip(frames, verts):
        img, s = images(f)
        out.append(jpeg(wireframe(img, s, rig[cam_id], v, edges), width))
    return out


def track_strip(store: Store, artifact_id: str, fps: float, label: str, ingest_id: str, rig_id: str):
    """The track stage's strip: the tracked mesh over its best camera, per frame."""
    from capture_pipeline.report.html import Strip
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    view = store.view(artifact_id)
    ms = MeshSequence(view)
    residual, blink, views = (chunk_series(view, p) for p in ("residual", "blink", "views"))
    cams = list(view.attrs.get("cameras", []))
    cam = cams[int(np.argmax(views.mean(axis=0)))] if cams else None
    frames = [ms.first_frame + k for k in range(ms.n_frames)]
    verts = [ms.vertices(k) for k in range(ms.n_frames)]
    images = _overlay_strip(store, frames, verts, ms.faces, ingest_id, rig_id, cam, STRIP_SIZE)
    series = {
        "residual_end": _series("photometric residual after the refinement", "per unit weight", residual[:, 1]),
        "residual_start": _series("photometric residual before the refinement", "per unit weight", residual[:, 0]),
        "blink_L": _series("eye closure applied, left", "weight", blink[:, 0]),
        "blink_R": _series("eye closure applied, right", "weight", blink[:, 1]),
        "views": _series("cameras seeing >= 5% of the tracked face", "cameras", (views >= 0.05).sum(axis=1)),
    }
    return Strip(frames=frames, fps=fps, images=images, series=series,
                 caption=f"the tracked mesh (every {EDGE_STRIDE}rd edge) over camera {cam}")


def align_world(view) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``R (F, 3, 3)``, ``t (F, 3)`` mm, ``s (F,)`` and the canonical vertices ``(F, V, 3)``
    float32 mm of an align artifact."""
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    ms = MeshSequence(view)
    R = np.asarray(view.array("pose/R.npy"), np.float64)
    t = np.asarray(view.array("pose/t.npy"), np.float64)
    s = np.asarray(view.array("pose/scale.npy"), np.float64)
    V = np.stack([ms.vertices(k) for k in range(ms.n_frames)])
    if not (len(R) == len(t) == len(s) == len(V)):
        raise InputError(f"artifact {view.id[:12]}: pose of {len(R)} frames for {len(V)} meshes")
    return R, t, s, V


def align_strip(store: Store, artifact_id: str, fps: float, label: str, ingest_id: str, rig_id: str,
                cam: str | None):
    """The align stage's strip: each frame put back in the world by its pose, over ``cam``."""
    from scipy.spatial.transform import Rotation

    from capture_pipeline.report.html import Strip
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    view = store.view(artifact_id)
    ms = MeshSequence(view)
    R, t, s, V = align_world(view)
    world = s[:, None, None] * np.einsum("fij,fvj->fvi", R, V.astype(np.float64)) + t[:, None, :]
    residual = np.asarray(view.array("residual.npy"), np.float64)
    Rm = Rotation.from_matrix(R).mean()
    ang = np.degrees((Rotation.from_matrix(R) * Rm.inv()).magnitude())
    tm = np.median(t, axis=0)
    frames = [ms.first_frame + k for k in range(ms.n_frames)]
    if cam is None:
        cam = sorted(_rig(store, rig_id))[0]
    images = _overlay_strip(store, frames, world.astype(np.float32), ms.faces, ingest_id, rig_id, cam,
                            STRIP_SIZE)
    series = {
        "residual": _series("stable-region RMS to the subject's reference", "mm", residual),
        "rotation": _series("head rotation from the mean pose", "deg", ang),
        "translation": _series("head translation from the median", "mm", np.linalg.norm(t - tm, axis=1)),
    }
    return Strip(frames=frames, fps=fps, images=images, series=series,
                 caption=f"the aligned mesh put back by its pose (world = s R canonical + t) over camera {cam}")


# ------------------------------------------------------------------ the site's strips

def _inputs(pages) -> dict[str, str]:
    """Slot -> artifact id over the pages' provenance (the subject's ingest and rig)."""
    out: dict[str, str] = {}
    for p in pages:
        for slot, aid in ((p.provenance or {}).get("inputs") or {}).items():
            if isinstance(aid, str) and slot not in out:
                out[slot] = aid
    return out


def _fps(store: Store, ingest_id: str | None) -> float:
    if ingest_id and store.has_blob(ingest_id):
        return float(store.view(ingest_id).attrs.get("fps", 30.0))
    return 30.0


def add_strips(store: Store, pages: list) -> None:
    """Give every done texture, blend, track and align page its :class:`Strip`; a strip
    that cannot be made leaves the page without one and its ``strip_error`` set."""
    by_owner: dict[str, list] = {}
    for p in pages:
        if p.level == "subject":
            by_owner.setdefault(p.owner, []).append(p)
    for owner, ps in by_owner.items():
        ins = _inputs(ps)
        ingest, rig = ins.get("ingest"), ins.get("rig")
        fps = _fps(store, ingest)
        track_cam = None
        for p in sorted(ps, key=lambda q: q.stage != "track"):     # track first: align reuses its camera
            if p.status not in ("done", "stale") or not p.artifact_id or not store.has_blob(p.artifact_id):
                continue
            label = f"{p.level}/{p.owner}/{p.stage}"
            try:
                if p.stage == "texture":
                    p.strip = texture_strip(store, p.artifact_id, fps, label)
                elif p.stage == "blend":
                    p.strip = blend_strip(store, p.artifact_id, fps, label)
                elif p.stage == "track" and ingest and rig:
                    p.strip = track_strip(store, p.artifact_id, fps, label, ingest, rig)
                    track_cam = p.strip.caption.rsplit(" ", 1)[-1]
                elif p.stage == "align" and ingest and rig:
                    p.strip = align_strip(store, p.artifact_id, fps, label, ingest, rig, track_cam)
            except (PipelineError, CorruptError, StoreError, OSError, ValueError) as exc:
                p.strip_error = f"{label}: no frame scrubber: {exc}"


# ------------------------------------------------------------------ the player's data

def subject_audio(store: Store, ingest_id: str, first_frame: int, n_frames: int, fps: float) -> bytes | None:
    """16-bit PCM WAV of the capture's 16 kHz audio over frames ``[first, first + n)``
    (``audio/audio_16k.npy`` starts at frame 0's start); None without audio."""
    from capture_pipeline.exchange.audio import write_wav

    view = store.view(ingest_id)
    if "audio/audio_16k.npy" not in view.members():
        return None
    a = np.asarray(view.array("audio/audio_16k.npy"), np.float32).reshape(-1)
    s0, s1 = round(first_frame * 16000 / fps), round((first_frame + n_frames) * 16000 / fps)
    clip = np.zeros(s1 - s0, np.float32)
    part = a[s0:s1]
    clip[:len(part)] = part
    return write_wav(None, clip, 16000, 16)


def _gt_vertices(store: Store, pages: list, align_inputs: dict, n: int, first: int):
    """The simulator's true meshes ``(n, V, 3)`` mm in the world, and what they are: raw
    ``gt_tracking`` (``tracking.npz`` ``vertices``) of a tracked subject, or the imported
    meshes of a subject whose meshes are the simulator's (import_meshes); else None."""
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    for p in pages:
        gt = ((p.provenance or {}).get("inputs") or {}).get("gt_tracking")
        if isinstance(gt, str) and store.has_blob(gt):
            m = store.get_manifest(gt)["members"]
            names = [k for k in m if k.endswith(".npz")]
            if names:
                with np.load(io.BytesIO(store.get_blob(m[names[0]]["digest"]))) as d:
                    G = np.asarray(d["vertices"], np.float32)
                if len(G) >= first + n:
                    return G[first:first + n], "the simulator's true meshes (gt_tracking)"
    src = align_inputs.get("meshes")
    if isinstance(src, str) and store.has_blob(src):
        man = store.get_manifest(src)
        if man.get("provenance", {}).get("stage") == "import_meshes":
            ms = MeshSequence(store.view(src))
            return (np.stack([ms.vertices(k) for k in range(min(n, ms.n_frames))]),
                    "the imported meshes (on a synthetic capture: the simulator's true meshes)")
    return None, ""


def add_players(store: Store, pages: list) -> None:
    """Put each subject's 4D player on its align page (see :func:`player_for`); one that
    cannot be made sets the page's ``strip_error`` instead."""
    for p in pages:
        if p.level == "subject" and p.stage == "align":
            try:
                p.player = player_for(store, p.owner, pages)
            except (PipelineError, CorruptError, StoreError, OSError, ValueError) as exc:
                p.strip_error = "; ".join(filter(None, [p.strip_error, f"no 4D player: {exc}"]))


def player_for(store: Store, owner: str, pages: list):
    """The 4D player of a subject whose align artifact is stored (and, when there, its
    blend's textures and the capture's audio); None when align is not done."""
    from capture_pipeline.report.player import Player

    by = {p.stage: p for p in pages if p.owner == owner and p.level == "subject"}
    al = by.get("align")
    if al is None or al.status not in ("done", "stale") or not al.artifact_id or not store.has_blob(al.artifact_id):
        return None
    view = store.view(al.artifact_id)
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    ms = MeshSequence(view)
    R, t, s, V = align_world(view)
    ins = _inputs(list(by.values()))
    fps = _fps(store, ins.get("ingest"))
    # display frame: the canonical frame, each frame moved by its pose relative to the
    # mean pose (the head stays upright and centred, and moves as it was captured)
    from scipy.spatial.transform import Rotation

    Rm = Rotation.from_matrix(R).mean().as_matrix()
    tm = np.median(t, axis=0)
    sm = float(np.median(s))
    pose = np.zeros((len(R), 4, 4), np.float32)
    pose[:, :3, :3] = (s[:, None, None] / sm) * np.einsum("ji,fjk->fik", Rm, R)   # Rm^T R_f s_f / sm
    pose[:, :3, 3] = np.einsum("ji,fj->fi", Rm, t - tm) / sm
    pose[:, 3, 3] = 1
    textures = []
    bl = by.get("blend")
    tex_source = ""
    if bl is not None and bl.status in ("done", "stale") and bl.artifact_id and store.has_blob(bl.artifact_id):
        bv = store.view(bl.artifact_id)
        pv = frame_members(bv, "previews")
        want = [ms.first_frame + k for k in range(ms.n_frames)]
        if all(f in pv for f in want):
            label = f"subject/{owner}/blend"
            textures = [jpeg(_decode_rgb(bv.read_verified(pv[f], label), label), PLAYER_TEXTURE) for f in want]
            tex_source = label
    gt, gt_label = _gt_vertices(store, list(by.values()), ins, ms.n_frames, ms.first_frame)
    gt_disp = None
    if gt is not None and len(gt) == ms.n_frames and gt.shape[1] == ms.n_vertices:
        gt_disp = (np.einsum("ji,fvj->fvi", Rm, gt.astype(np.float64) - tm) / sm).astype(np.float32)
    audio = subject_audio(store, ins["ingest"], ms.first_frame, ms.n_frames, fps) if ins.get("ingest") else None
    return Player(owner=owner, fps=fps, first_frame=ms.first_frame, faces=ms.faces, uvs=ms.uvs,
                  face_uvs=ms.face_uvs, reference=np.asarray(view.array("reference.npy"), np.float32),
                  vertices=V, pose=pose, textures=textures, audio=audio, gt=gt_disp, gt_label=gt_label,
                  source=f"subject/{owner}/align", texture_source=tex_source)
