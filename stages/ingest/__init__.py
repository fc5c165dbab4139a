"""Ingest: validate a raw subject capture and index its frames and audio.

Input: the raw capture folder (docs/capture-format.md): ``capture.json``,
``cameras/<cam_id>/<frame:06d>.png|.jpg|.exr`` (or one video per camera) and
``audio.wav``.  Output (schema ``capture_index`` v1):

- ``index.json``: per camera its storage kind and extension, and the list of chunk
  members ``[start, stop, "index/<start:06d>.json"]``;
- ``index/<start:06d>.json``: per camera, per frame of the chunk ``[rel, digest, size]``
  or ``null`` for a dropped frame (raw files are referenced by BLAKE3 digest, not
  copied, unless ``copy_raw``);
- ``audio/original.wav`` (the recording, by reference), ``audio/audio_16k.npy``
  (float32 mono 16 kHz, for speech encoders), ``capture.json``; with ``audio =
  "optional"`` and no audio file (stills, photographs) neither audio member is written;
- attrs: fps, n_frames, resolution, cameras, missing_cameras, transfer, bit_depth,
  audio sample rate / channels / offset (``audio: null`` without audio).

Rules (each failure names the camera, the frame and the rule): every declared camera
present (unless ``min_cameras`` allows fewer), the same frame count everywhere save the
declared dropped frames, every frame decodable at the declared resolution, audio 48 kHz
(1-2 channels, 16/24-bit) whose duration after the offset matches frame_count / fps
within ``AUDIO_SYNC_TOLERANCE_FRAMES`` (an audio file that is there is checked the same
whether ``audio`` is "required" or "optional").
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

import numpy as np

from capture_pipeline.engine import progress
from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Chunked, Raw, Result, Stage, field_doc
from capture_pipeline.errors import InputError
from capture_pipeline.thresholds import AUDIO_SYNC_TOLERANCE_FRAMES, CHUNK_FRAMES

VERSION = "1"

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr")
VIDEO_EXTS = (".mp4", ".mkv", ".mov")
_FRAME_RE = re.compile(r"^(\d{6})\.(png|jpg|jpeg|exr)$", re.IGNORECASE)


@dataclass(frozen=True)
class Config:
    """Ingest options."""

    min_cameras: int = field_doc(0, "accept a capture with at least this many of the declared "
                                    "cameras (0 = all declared cameras are required)")
    decode: str = field_doc("full", "'full' decodes every frame (finds any corrupt file); "
                                    "'header' checks file structure and size only (fast)")
    copy_raw: bool = field_doc(False, "copy raw frames and audio into the store instead of "
                                      "referencing them by hash")
    sample_rate: int = field_doc(48000, "expected audio sample rate in Hz")
    chunk_frames: int = field_doc(CHUNK_FRAMES, "frames per index chunk")
    thumbnails: int = field_doc(256, "width of the per-camera thumbnails in the QA contact sheet")
    audio: str = field_doc("required", "'required': the capture must have its audio file; "
                                       "'optional': a capture without one (stills, photographs) "
                                       "is indexed without audio, and the stages that need audio "
                                       "(export) refuse it, naming the subject")

    def __post_init__(self) -> None:
        if self.decode not in ("full", "header"):
            raise ValueError(f"decode: expected 'full' or 'header', found '{self.decode}'")
        if self.min_cameras < 0 or self.chunk_frames < 1:
            raise ValueError("min_cameras must be >= 0 and chunk_frames >= 1")
        if self.audio not in ("required", "optional"):
            raise ValueError(f"audio: expected 'required' or 'optional', found '{self.audio}'")


@dataclass
class Layout:
    """What the folder structure says, before any frame is decoded."""

    meta: dict
    fps: float
    n_frames: int
    width: int
    height: int
    cameras: list[str]
    missing: list[str]
    kind: dict          # cam -> "images" | "video"
    files: dict         # cam -> {frame: rel} (images) or rel (video)
    dropped: dict       # cam -> set of frames


def _found(v) -> str:
    return f"{v!r} ({type(v).__name__})"


def _req(meta: dict, key: str, types, where: str, expected: str):
    if key not in meta:
        raise InputError(f"{where}: missing field '{key}'")
    v = meta[key]
    if not isinstance(v, types) or isinstance(v, bool):
        raise InputError(f"{where}: field '{key}' must be {expected}, found {_found(v)}")
    return v


def _opt_int(d: dict, key: str, default: int, where: str, field: str) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int):
        raise InputError(f"{where}: field '{field}' must be an integer, found {_found(v)}")
    return v


def _audio_meta(meta: dict, where: str) -> tuple[str, int]:
    """capture.json ``audio``: (file, offset_samples), type-checked."""
    a = meta.get("audio", {})
    if a is None:
        a = {}
    if not isinstance(a, dict):
        raise InputError(f"{where}: field 'audio' must be an object {{\"file\", \"offset_samples\"}},"
                         f" found {_found(a)}")
    rel = a.get("file", "audio.wav")
    if not isinstance(rel, str) or not rel:
        raise InputError(f"{where}: field 'audio.file' must be a file name, found {_found(rel)}")
    return rel, _opt_int(a, "offset_samples", 0, where, "audio.offset_samples")


def layout(raw, cfg: Config) -> Layout:
    """Check capture.json and the folder structure (cheap: no decoding)."""
    where = f"{raw.location}/capture.json"
    if not raw.exists("capture.json"):
        raise InputError(f"{where}: missing (every capture folder needs one)")
    try:
        meta = json.loads(raw.read_bytes("capture.json"))
    except ValueError as exc:
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{where}: expected a JSON object")
    fps = _req(meta, "fps", (int, float), where, "a number")
    if not (math.isfinite(fps) and fps > 0):
        raise InputError(f"{where}: field 'fps' must be positive, found {fps!r}")
    fps = float(fps)
    n = _req(meta, "frame_count", int, where, "an integer")
    if n <= 0:
        raise InputError(f"{where}: field 'frame_count' must be positive, found {n!r}")
    res = _req(meta, "resolution", list, where, "[W, H] (a list of two positive integers)")
    if len(res) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in res):
        raise InputError(f"{where}: field 'resolution' must be [W, H], two positive integers, found {res!r}")
    cams_meta = _req(meta, "cameras", list, where, "a list of cameras")
    ids = []
    for i, c in enumerate(cams_meta):
        cid = c.get("id") if isinstance(c, dict) else c
        if not isinstance(cid, str) or not cid:
            raise InputError(f"{where}: cameras[{i}] has no 'id'")
        ids.append(cid)
    if len(set(ids)) != len(ids):
        raise InputError(f"{where}: camera ids are not unique")
    transfer = meta.get("transfer", "srgb")
    if transfer not in ("srgb", "linear"):
        raise InputError(f"{where}: field 'transfer' must be 'srgb' or 'linear', found {transfer!r}")
    dropped_meta = meta.get("dropped_frames", {}) or {}
    if not isinstance(dropped_meta, dict):
        raise InputError(f"{where}: field 'dropped_frames' must map camera ids to frame lists,"
                         f" found {_found(dropped_meta)}")
    _opt_int(meta, "bit_depth", 8, where, "bit_depth")
    subject = meta.get("subject", "")
    if not isinstance(subject, str):
        raise InputError(f"{where}: field 'subject' must be a string, found {_found(subject)}")
    _audio_meta(meta, where)

    by_cam: dict[str, list[str]] = {}
    for rel in raw.files():
        parts = rel.split("/")
        if len(parts) == 3 and parts[0] == "cameras":
            by_cam.setdefault(parts[1], []).append(parts[2])
    present, missing = [], []
    for cid in ids:
        (present if cid in by_cam else missing).append(cid)
    undeclared = sorted(set(by_cam) - set(ids))
    if undeclared:
        raise InputError(f"{raw.location}/cameras/{undeclared[0]}: camera not declared in capture.json")
    need = len(ids) if cfg.min_cameras == 0 else cfg.min_cameras
    if len(present) < need:
        raise InputError(f"{raw.location}: camera {missing[0]} is missing (cameras/{missing[0]}/ not found;"
                         f" {len(present)} of {len(ids)} present, {need} required)")
    kind, files, dropped = {}, {}, {}
    for cid in present:
        names = by_cam[cid]
        vids = [x for x in names if x.lower().endswith(VIDEO_EXTS)]
        drop = dropped_meta.get(cid, [])
        if not isinstance(drop, list) or not all(isinstance(f, int) and not isinstance(f, bool) for f in drop):
            raise InputError(f"{where}: field 'dropped_frames.{cid}' must be a list of frame numbers,"
                             f" found {drop!r}")
        dropped[cid] = set(drop)
        if vids:
            if len(vids) > 1 or len(names) > 1:
                raise InputError(f"{raw.location}/cameras/{cid}: expected one video file or an image"
                                 f" sequence, found {len(names)} files")
            kind[cid], files[cid] = "video", f"cameras/{cid}/{vids[0]}"
            continue
        frames: dict[int, str] = {}
        for x in sorted(names):
            m = _FRAME_RE.match(x)
            if not m:
                raise InputError(f"{raw.location}/cameras/{cid}/{x}: not a frame file"
                                 f" (expected NNNNNN.png|.jpg|.exr)")
            frames[int(m.group(1))] = f"cameras/{cid}/{x}"
        extra = sorted(f for f in frames if f >= n)
        if extra:
            raise InputError(f"camera {cid}: frame {extra[0]} beyond frame_count {n}"
                             f" ({len(frames)} frames found, {n} declared)")
        absent = [f for f in range(n) if f not in frames and f not in dropped[cid]]
        if absent:
            raise InputError(f"camera {cid}: frame {absent[0]} is missing and not listed in dropped_frames"
                             f" ({len(frames)} frames found, {n} declared)")
        kind[cid], files[cid] = "images", frames
    return Layout(meta, fps, n, res[0], res[1], present, missing, kind, files, dropped)


def _check_header(data: bytes, rel: str, cam: str, frame: int, w: int, h: int) -> None:
    ext = rel.rsplit(".", 1)[-1].lower()
    if ext == "png":
        if len(data) < 33 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[-8:-4] != b"IEND":
            raise InputError(f"camera {cam} frame {frame} ({rel}): PNG is truncated or corrupt")
        pw, ph = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        if (pw, ph) != (w, h):
            raise InputError(f"camera {cam} frame {frame} ({rel}): resolution {pw}x{ph}, declared {w}x{h}")
    elif ext in ("jpg", "jpeg"):
        if data[:2] != b"\xff\xd8" or data[-2:] != b"\xff\xd9":
            raise InputError(f"camera {cam} frame {frame} ({rel}): JPEG is truncated or corrupt")


def _check_frame(raw, rel: str, cam: str, frame: int, L: Layout, cfg: Config):
    from capture_pipeline.exchange.images import decode_image

    data = raw.read_bytes(rel)
    _check_header(data, rel, cam, frame, L.width, L.height)
    if cfg.decode == "header":
        return None
    try:
        img = decode_image(data, "." + rel.rsplit(".", 1)[-1], f"camera {cam} frame {frame} ({rel})")
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"camera {cam} frame {frame} ({rel}): cannot be decoded ({exc})") from None
    if img.shape[1] != L.width or img.shape[0] != L.height:
        raise InputError(f"camera {cam} frame {frame} ({rel}): resolution {img.shape[1]}x{img.shape[0]},"
                         f" declared {L.width}x{L.height}")
    return img


def n_frames(inputs, cfg: Config) -> int:
    raw = inputs["capture"]
    L = layout(raw, cfg)
    _audio(raw, L, cfg)  # fail fast, before any chunk runs
    return L.n_frames


def run_chunk(inputs, cfg: Config, frames: range) -> Result:
    raw = inputs["capture"]
    L = layout(raw, cfg)
    out = Result(schema="capture_index")
    rows: dict[str, list] = {}
    label = f"ingest frames {frames.start}-{frames.stop - 1}"
    for cid in progress.track(L.cameras, label, unit="cameras"):
        if L.kind[cid] == "video":
            continue
        col = []
        for f in frames:
            rel = L.files[cid].get(f)
            if rel is None:
                col.append(None)
                continue
            _check_frame(raw, rel, cid, f, L, cfg)
            col.append([rel, raw.digest(rel), raw.size(rel)])
            if cfg.copy_raw:
                out.file(f"raw/{rel}", raw.read_bytes(rel))
        rows[cid] = col
    if frames.start == 0:  # videos are validated once, by the first chunk
        for cid in L.cameras:
            if L.kind[cid] == "video":
                _check_video(raw, L.files[cid], cid, L, cfg)
                if cfg.copy_raw:
                    out.file(f"raw/{L.files[cid]}", raw.read_bytes(L.files[cid]))
    out.json(f"index/{frames.start:06d}.json", rows)
    return out


def _check_video(raw, rel: str, cam: str, L: Layout, cfg: Config) -> None:
    from capture_pipeline.schemas.capture import decode_video_bytes

    frames = decode_video_bytes(raw.read_bytes(rel), f"camera {cam} ({rel})")
    expect = L.n_frames - len(L.dropped[cam])
    if len(frames) != expect:
        raise InputError(f"camera {cam} ({rel}): video has {len(frames)} frames, expected {expect}")
    h, w = frames[0].shape[:2]
    if (w, h) != (L.width, L.height):
        raise InputError(f"camera {cam} ({rel}): resolution {w}x{h}, declared {L.width}x{L.height}")


def _audio(raw, L: Layout, cfg: Config):
    from capture_pipeline.exchange.audio import read_wav

    rel, offset = _audio_meta(L.meta, f"{raw.location}/capture.json")
    if not raw.exists(rel):
        if cfg.audio == "optional":
            return None
        raise InputError(f"{raw.location}/{rel}: audio file missing (a capture without audio: "
                         f"set ingest.audio = \"optional\")")
    samples, sr, depth = read_wav(raw.read_bytes(rel), f"{raw.location}/{rel}")
    if sr != cfg.sample_rate:
        raise InputError(f"{raw.location}/{rel}: sample rate {sr} Hz, expected {cfg.sample_rate} Hz")
    if samples.shape[1] not in (1, 2) or depth not in (16, 24):
        raise InputError(f"{raw.location}/{rel}: {samples.shape[1]} channel(s) at {depth} bit;"
                         f" expected 1-2 channels of 16 or 24 bit PCM")
    video_s = L.n_frames / L.fps
    audio_s = (samples.shape[0] - offset) / sr
    diff_frames = (audio_s - video_s) * L.fps
    if abs(diff_frames) > AUDIO_SYNC_TOLERANCE_FRAMES:
        word = "short" if diff_frames < 0 else "long"
        raise InputError(f"{raw.location}/{rel}: audio too {word}: {audio_s:.3f} s after the offset of"
                         f" {offset} samples, video is {video_s:.3f} s ({diff_frames:+.2f} frames,"
                         f" tolerance {AUDIO_SYNC_TOLERANCE_FRAMES})")
    return rel, samples, sr, depth, offset, diff_frames


def finalize(inputs, cfg: Config, chunks) -> Result:
    from capture_pipeline.exchange.audio import to_16k_mono

    raw = inputs["capture"]
    L = layout(raw, cfg)
    audio = _audio(raw, L, cfg)
    rel, samples, sr, depth, offset, diff = audio if audio is not None else (None,) * 6
    out = Result(schema="capture_index", attrs={
        "fps": L.fps, "n_frames": L.n_frames, "resolution": [L.width, L.height],
        "cameras": L.cameras, "missing_cameras": L.missing,
        "transfer": L.meta.get("transfer", "srgb"), "bit_depth": int(L.meta.get("bit_depth", 8)),
        "audio": None if audio is None else {
            "sample_rate": sr, "channels": int(samples.shape[1]), "bit_depth": depth,
            "offset_samples": offset, "samples": int(samples.shape[0])},
        "subject": L.meta.get("subject", ""), "chunk_frames": cfg.chunk_frames,
    })
    cams = {}
    for cid in L.cameras:
        if L.kind[cid] == "video":
            r = L.files[cid]
            cams[cid] = {"kind": "video", "rel": r, "digest": raw.digest(r), "ext": "." + r.rsplit(".", 1)[-1]}
        else:
            exts = sorted({v.rsplit(".", 1)[-1].lower() for v in L.files[cid].values()})
            cams[cid] = {"kind": "images", "ext": "." + exts[0] if exts else ""}
    chunk_list = [[c.manifest["provenance"]["chunk"][0], c.manifest["provenance"]["chunk"][1],
                   f"index/{c.manifest['provenance']['chunk'][0]:06d}.json"] for c in chunks]
    out.json("index.json", {"cameras": cams, "chunks": chunk_list})
    if audio is not None and cfg.copy_raw:
        out.file("audio/original.wav", raw.read_bytes(rel))
    elif audio is not None:
        out.ref("audio/original.wav", raw.digest(rel), raw.size(rel))
    out.ref("capture.json", raw.digest("capture.json"), raw.size("capture.json"))
    if audio is not None:
        # audio sample s belongs to frame floor(s * fps / sr); keep the part from frame 0 on
        a16 = to_16k_mono(samples[offset:] if offset >= 0 else np.pad(samples, ((-offset, 0), (0, 0))), sr)
        out.array("audio/audio_16k.npy", a16, units="linear PCM [-1, 1], 16 kHz")
    n_dropped = sum(len(v) for v in L.dropped.values())
    out.metric("cameras", len(L.cameras), threshold=float(len(L.cameras) + len(L.missing)),
               compare=">=", headline=True, label="cameras present")
    out.metric("frames", L.n_frames, headline=True)
    out.metric("duration_s", round(L.n_frames / L.fps, 4), unit="s")
    out.metric("dropped_frames", n_dropped, label="dropped frames (all cameras)")
    if audio is None:
        out.metric("audio", "none", label="no audio file (ingest.audio = optional): stills; "
                                          "the export refuses this subject", headline=True)
    else:
        out.metric("audio_video_diff_frames", round(diff, 4), threshold=AUDIO_SYNC_TOLERANCE_FRAMES,
                   unit="frames", label="audio minus video duration", headline=True)
    out.table("cameras", [{"camera": c, "storage": cams[c]["kind"], "dropped": len(L.dropped[c]),
                           "status": "present"} for c in L.cameras]
              + [{"camera": c, "storage": "", "dropped": "", "status": "MISSING"} for c in L.missing],
              caption="cameras of the capture")
    out.figure("contact_sheet", _contact_sheet(raw, L, cfg), caption="frame 0 of every camera")
    if audio is not None:
        out.figure("audio", _audio_plot(samples, sr, offset, L), caption="audio waveform with the video span")
    return out


def _contact_sheet(raw, L: Layout, cfg: Config) -> bytes:
    import cv2

    from capture_pipeline.exchange.images import decode_image, encode_png

    tw = cfg.thumbnails
    th = max(1, round(tw * L.height / L.width))
    tiles = []
    for cid in L.cameras:
        if L.kind[cid] == "video":
            from capture_pipeline.schemas.capture import decode_video_bytes

            img = decode_video_bytes(raw.read_bytes(L.files[cid]), cid)[0]
        else:
            f0 = min(L.files[cid]) if L.files[cid] else None
            if f0 is None:
                continue
            rel = L.files[cid][f0]
            img = decode_image(raw.read_bytes(rel), "." + rel.rsplit(".", 1)[-1], rel)
        if img.dtype != np.uint8:
            img = np.clip(img.astype(np.float32) / (65535.0 if img.dtype == np.uint16 else 1.0), 0, 1)
            img = (img ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
        if img.ndim == 2:
            img = np.repeat(img[:, :, None], 3, axis=2)
        t = cv2.resize(img[..., :3], (tw, th), interpolation=cv2.INTER_AREA)
        cv2.putText(t, cid, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1, cv2.LINE_AA)
        tiles.append(t)
    cols = int(np.ceil(np.sqrt(len(tiles) * 1.5)))
    rows = int(np.ceil(len(tiles) / cols))
    sheet = np.zeros((rows * th, cols * tw, 3), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = t
    return encode_png(sheet)


def _audio_plot(samples: np.ndarray, sr: int, offset: int, L: Layout) -> bytes:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mono = samples.mean(axis=1)
    step = max(1, len(mono) // 4000)
    env = np.abs(mono[: len(mono) // step * step].reshape(-1, step)).max(axis=1)
    t = (np.arange(len(env)) * step) / sr
    fig, ax = plt.subplots(figsize=(8, 2.2), dpi=100)
    ax.fill_between(t, -env, env, color="#4a7", lw=0)
    ax.axvspan(offset / sr, offset / sr + L.n_frames / L.fps, color="#48c", alpha=0.15, label="video")
    ax.set_xlabel("s")
    ax.legend(loc="upper right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


STAGE = register(Stage(
    name="ingest", level="subject", inputs=(Raw("capture"),), config=Config, version=VERSION,
    chunked=Chunked(n_frames=n_frames, run_chunk=run_chunk, finalize=finalize, chunk_frames=CHUNK_FRAMES),
    doc="validate a raw capture; index frames per camera and chunk; audio at 16 kHz", module=__name__,
))
