"""Reading capture frames through an ingest artifact (``capture_index`` schema).

``FrameReader(ingest_view).read(cam_id, frame)`` -> ``(H, W, 3)`` float32 linear RGB
(the capture's transfer function undone; *not* colour-corrected: that is the rig's
colour matrix, applied by the stages that blend views).  Frames are located by digest,
so they come from the raw capture folder or, with ``copy_raw``, from the store.
"""

from __future__ import annotations

import io

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.exchange.images import decode_image
from capture_pipeline.imaging.colour import decode_lut, to_linear


class FrameReader:
    """Random access to a capture's frames by (camera id, frame number)."""

    def __init__(self, ingest_view):
        self.view = ingest_view
        a = ingest_view.attrs
        self.transfer = a.get("transfer", "srgb")
        self.bit_depth = int(a.get("bit_depth", 8))
        self.n_frames = int(a["n_frames"])
        self.cameras = list(a["cameras"])
        self.resolution = tuple(a["resolution"])
        self.index = ingest_view.json("index.json")
        self._chunk_cache: dict[int, dict] = {}

    def _chunk(self, frame: int) -> dict:
        for start, stop, member in self.index["chunks"]:
            if start <= frame < stop:
                if start not in self._chunk_cache:
                    self._chunk_cache = {start: self.view.json(member)}
                return self._chunk_cache[start]
        raise InputError(f"frame {frame}: outside the capture's 0..{self.n_frames - 1}")

    def entry(self, cam: str, frame: int):
        """``[rel, digest, size]`` of a frame file, or None when the frame was dropped."""
        if cam not in self.index["cameras"]:
            raise InputError(f"camera {cam}: not in this capture (cameras: {', '.join(self.cameras)})")
        cam_info = self.index["cameras"][cam]
        if cam_info["kind"] == "video":
            return cam_info
        rows = self._chunk(frame)[cam]
        return rows[frame - self._chunk_start(frame)]

    def _chunk_start(self, frame: int) -> int:
        for start, stop, _m in self.index["chunks"]:
            if start <= frame < stop:
                return start
        raise InputError(f"frame {frame}: outside the capture")

    def available(self, cam: str, frame: int) -> bool:
        return self.entry(cam, frame) is not None

    def decodes_bgr(self, cam: str, frame: int) -> bool:
        """Whether :meth:`read_raw` is fastest with ``bgr=True``: the file is decoded by
        OpenCV (JPEG, video), whose order is B, G, R; PNG and EXR decode as R, G, B."""
        e = self.entry(cam, frame)
        if e is None or isinstance(e, dict):
            return e is not None
        return e[0].rsplit(".", 1)[-1].lower() not in ("png", "exr")

    def read_raw(self, cam: str, frame: int, bgr: bool = False,
                 out: np.ndarray | None = None) -> np.ndarray:
        """The decoded file (uint8/uint16/float32), no transfer undone; ``bgr``: colour
        channels in OpenCV's B, G, R order (no channel-swap copy); ``out``: decoded into
        when it has the frame's shape and dtype (then returned, see ``decode_image``)."""
        e = self.entry(cam, frame)
        if e is None:
            raise InputError(f"camera {cam} frame {frame}: dropped by the recorder")
        if isinstance(e, dict):  # a video stream
            img = _video_frame(self.view, e["digest"], e["ext"], frame)
            return np.ascontiguousarray(img[:, :, ::-1]) if bgr and img.ndim == 3 else img
        rel, digest, _size = e
        return decode_image(self.view.blob(digest), "." + rel.rsplit(".", 1)[-1],
                            f"camera {cam} frame {frame} ({rel})", bgr=bgr, out=out)

    def read(self, cam: str, frame: int) -> np.ndarray:
        return to_linear(self.read_raw(cam, frame), self.transfer)

    def decode_table(self, dtype) -> np.ndarray:
        """The table ``lut[code]`` -> float32 linear that :meth:`read` applies to
        :meth:`read_raw`'s uint8 (256 entries) or uint16 (65536) images."""
        return decode_table(np.dtype(dtype), self.transfer)


def decode_table(dtype: np.dtype, transfer: str) -> np.ndarray:
    """Decoding table of uint8/uint16 codes under ``transfer`` ("srgb" or "linear")."""
    bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(np.dtype(dtype))
    if bits is None:
        raise ValueError(f"decode_table: only uint8/uint16 images have one, got {dtype}")
    return decode_lut(bits, transfer)


def _video_frame(view, digest: str, ext: str, frame: int) -> np.ndarray:
    frames = _decode_video(view, digest)
    if frame >= len(frames):
        raise InputError(f"video {digest[:12]}: has {len(frames)} frames, frame {frame} requested")
    return frames[frame]


_VIDEO_CACHE: dict[str, list] = {}


def _decode_video(view, digest: str) -> list:
    """All frames of a (small) video (blob ``digest`` of the ingest ``view``) as RGB uint8
    arrays, cached per process by digest: the last video decoded is kept."""
    if digest not in _VIDEO_CACHE:
        _VIDEO_CACHE.clear()
        _VIDEO_CACHE[digest] = decode_video_bytes(view.blob(digest), digest[:12])
    return _VIDEO_CACHE[digest]


def decode_video_bytes(data: bytes, name: str) -> list:
    import av

    try:
        with av.open(io.BytesIO(data)) as c:
            return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    except (av.error.FFmpegError, ValueError) as exc:
        raise InputError(f"video {name}: cannot be decoded ({exc})") from None
