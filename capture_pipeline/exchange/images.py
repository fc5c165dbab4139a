"""Image files: PNG (8/16-bit), JPEG (8-bit) and OpenEXR (half/float RGB(A)).

Arrays are ``(H, W, C)`` with C in {1, 3, 4} (a ``(H, W)`` array is one channel), row 0
at the top, channels in standard RGB(A) order (OpenCV's BGR order is handled here and
never leaks out).  PNG/JPEG hold ``uint8``/``uint16`` values; EXR holds linear float
values, read back as ``float32``.  EXR files are written in memory by
:mod:`capture_pipeline.exchange.exr` (libdeflate on a few threads), tiled 64x64 (or
scanline) with ZIP compression and only the required header attributes (no
``DateTime``), so equal arrays give equal bytes; ZIP / ZIPS / uncompressed files are read
by it too, any other EXR by the OpenEXR bindings.  Codes are turned into linear values by
:mod:`capture_pipeline.imaging.colour` (transfer functions), not here.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np

from capture_pipeline.errors import InputError

PathLike = str | os.PathLike

_EXTS = (".png", ".jpg", ".jpeg", ".exr")


# ---------------------------------------------------------------- channel order

def _to_cv(arr: np.ndarray) -> np.ndarray:
    if arr.ndim == 2 or arr.shape[2] == 1:
        return arr
    if arr.shape[2] == 3:  # cv2.cvtColor: a third faster than numpy's reversed-slice copy
        return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_BGR2RGB)
    if arr.shape[2] == 4:
        return cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_BGRA2RGBA)
    raise ValueError(f"image: expected 1, 3 or 4 channels, got {arr.shape[2]}")


_from_cv = _to_cv  # the swap is its own inverse


def _check_image(arr: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (1, 3, 4)):
        raise ValueError(f"{what}: expected (H, W) or (H, W, 1|3|4) array, got {arr.shape}")
    return arr


# ---------------------------------------------------------------- PNG / JPEG

_PNG_STRATEGIES = {"default": 0, "huffman": 2}
#: Extra encoder flags per strategy: noisy frames get libpng's fast filter set (none, sub,
#: up; no average or Paeth), 1.5x faster to encode at 0.6 % more bytes on the simulator's
#: 1024x750 frames (44 -> 29 ms).
_PNG_FLAGS = {"default": [], "huffman": [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FAST_FILTERS]}


def encode_png(arr: np.ndarray, compression: int = 3, strategy: str = "default") -> bytes:
    """``uint8`` or ``uint16`` RGB(A)/grey array -> PNG bytes (deterministic, no metadata).

    ``strategy="huffman"`` (zlib Z_HUFFMAN_ONLY, libpng's fast filters) suits noisy camera
    frames, where string matching finds little: ~2x faster and ~20% smaller than the
    default there.
    """
    arr = _check_image(arr, "encode_png")
    if arr.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"encode_png: expected uint8 or uint16, got {arr.dtype}")
    if strategy not in _PNG_STRATEGIES:
        raise ValueError(f"encode_png: strategy must be one of {sorted(_PNG_STRATEGIES)}, got {strategy!r}")
    ok, buf = cv2.imencode(".png", _to_cv(arr), [cv2.IMWRITE_PNG_COMPRESSION, int(compression),
                                                cv2.IMWRITE_PNG_STRATEGY, _PNG_STRATEGIES[strategy],
                                                *_PNG_FLAGS[strategy]])
    if not ok:
        raise ValueError("encode_png: OpenCV failed to encode")
    return buf.tobytes()


def encode_jpeg(arr: np.ndarray, quality: int = 95) -> bytes:
    """``uint8`` RGB/grey array -> JPEG bytes."""
    arr = _check_image(arr, "encode_jpeg")
    if arr.dtype != np.uint8:
        raise ValueError(f"encode_jpeg: expected uint8, got {arr.dtype}")
    ok, buf = cv2.imencode(".jpg", _to_cv(arr), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("encode_jpeg: OpenCV failed to encode")
    return buf.tobytes()


def write_png(path: PathLike, arr: np.ndarray, compression: int = 3, strategy: str = "default") -> bytes:
    """Write a PNG file (see :func:`encode_png`); returns the bytes written."""
    data = encode_png(arr, compression, strategy)
    Path(path).write_bytes(data)
    return data


def write_jpeg(path: PathLike, arr: np.ndarray, quality: int = 95) -> bytes:
    """Write a JPEG file; returns the bytes written."""
    data = encode_jpeg(arr, quality)
    Path(path).write_bytes(data)
    return data


# ---------------------------------------------------------------- EXR
# Written and (ZIP, ZIPS, uncompressed) read by capture_pipeline.exchange.exr, in memory;
# other EXR files through the OpenEXR python bindings (v3 API: ``OpenEXR.File``).
# (OpenImageIO, used before, is a nanobind module that reports "nanobind: leaked N
# instances" at interpreter exit.)

_EXR_CHANNELS = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}


def encode_exr(arr: np.ndarray, pixel_type: str = "half") -> bytes:
    """Float RGB(A)/grey array -> bytes of a tiled (64x64, one level) ZIP-compressed EXR.

    Channels ``Y`` (grey), ``R G B`` or ``R G B A``; ``pixel_type`` ``"half"`` or
    ``"float"``.  The header holds only the required attributes (no ``DateTime``,
    no software name), so equal arrays give equal bytes.
    """
    arr = _check_image(arr, "write_exr")
    a = np.asarray(arr)
    if a.ndim == 2:
        a = a[:, :, None]
    return encode_exr_planes(np.moveaxis(a, 2, 0), _EXR_CHANNELS[a.shape[2]], pixel_type)


def encode_exr_planes(planes: np.ndarray, names: tuple, pixel_type: str = "half",
                      threads: int | None = None, tile: int = 64, level: int | None = None,
                      reuse: dict | None = None) -> bytes:
    """Channel planes ``(C, H, W)`` float named ``names`` -> bytes of a ZIP-compressed EXR,
    tiled ``tile x tile`` (one level; ``tile=0``: scanline, 16 lines a chunk), as
    :func:`encode_exr` (planes avoid an interleaved copy; float16 planes are written as
    they are).  Chunks are deflated at libdeflate ``level`` (default
    ``exchange.exr.LEVEL``) on ``threads`` threads (default: the CPUs this process may
    use); the bytes do not depend on the threads.  ``reuse``: chunks deflated before
    (:func:`capture_pipeline.exchange.exr.encode_chunks`), taken as they are."""
    from capture_pipeline.exchange import exr

    if pixel_type not in ("half", "float"):
        raise ValueError(f"write_exr: pixel_type must be 'half' or 'float', got {pixel_type!r}")
    if planes.ndim != 3 or len(names) != planes.shape[0]:
        raise ValueError(f"write_exr: planes {planes.shape} must be (C, H, W) with C = "
                         f"{len(names)} names")
    if pixel_type == "half" and planes.dtype != np.float16:
        # numpy's astype bits, compiled (capture_pipeline.imaging.half)
        from capture_pipeline.imaging.half import to_half

        planes = to_half(planes)
    elif pixel_type == "float":
        planes = np.asarray(planes, dtype=np.float32)
    return exr.encode(planes, tuple(names), tile=tile, level=exr.LEVEL if level is None else int(level),
                      threads=threads, reuse=reuse)


def write_exr(path: PathLike | None, arr: np.ndarray, pixel_type: str = "half") -> bytes:
    """Write a float RGB(A)/grey array as a tiled (64x64) ZIP-compressed EXR
    (:func:`encode_exr`); with ``path=None`` nothing is written.  Returns the bytes."""
    data = encode_exr(arr, pixel_type)
    if path is not None:
        Path(path).write_bytes(data)
    return data


def _exr_bindings(data: bytes, name: str) -> tuple[np.ndarray, list[str]]:
    """Any EXR through the OpenEXR bindings -> ``(planes (C, H, W), names in name order)``."""
    import OpenEXR

    try:
        f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
        chans = f.channels()
    except (RuntimeError, ValueError, TypeError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{name}: not a readable EXR file ({msg})") from None
    if not chans:
        raise InputError(f"{name}: EXR file has no channels")
    names = sorted(chans)
    planes = [np.asarray(chans[n].pixels) for n in names]
    if any(p.shape != planes[0].shape or p.ndim != 2 for p in planes):
        raise InputError(f"{name}: EXR channels {names} are subsampled or of unequal size")
    if len({p.dtype for p in planes}) > 1:
        planes = [p.astype(np.float32) for p in planes]
    return np.stack(planes), names


def decode_exr_planes(data: bytes, name: str = "<bytes>", out: np.ndarray | None = None, select=None
                      ) -> tuple[np.ndarray, list[str]]:
    """EXR bytes -> ``(planes (C, H, W), names)``, the channels in name order (``A B G R``)
    in the file's pixel type (float16 for half), decoded into ``out`` when it is a
    C-contiguous array of that shape and dtype (a stage reuses one buffer for every
    frame), else into a new array.  ``name`` is for errors; ``select``: the chunks to
    decode (:func:`capture_pipeline.exchange.exr.decode`; files the bindings read are
    decoded whole)."""
    from capture_pipeline.exchange import exr

    got = exr.decode(data, name, out=out, select=select)
    if got is not None:
        return got
    planes, names = _exr_bindings(data, name)
    if out is not None and out.shape == planes.shape and out.dtype == planes.dtype and out.flags.c_contiguous:
        out[...] = planes
        planes = out
    return planes, names


def decode_exr(data: bytes, name: str = "<bytes>") -> np.ndarray:
    """EXR bytes -> ``(H, W, C)`` float32: ``R G B (A)`` in that order when present, a
    single channel as is, else all channels in name order.  ``name`` is for errors."""
    planes, names = decode_exr_planes(data, name)
    order = list(range(len(names)))
    if {"R", "G", "B"} <= set(names):
        order = [names.index(c) for c in ("R", "G", "B")] + ([names.index("A")] if "A" in names else [])
    out = np.empty(planes.shape[1:] + (len(order),), np.float32)
    for k, i in enumerate(order):
        out[:, :, k] = planes[i]
    return out


def read_exr(path: PathLike) -> np.ndarray:
    """Read an EXR file -> ``(H, W, C)`` float32 (see :func:`decode_exr`)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"{p}: cannot read EXR file ({e.strerror})") from None
    return decode_exr(data, str(p))


# ---------------------------------------------------------------- generic

def decode_image(data: bytes, ext: str, name: str = "<bytes>", bgr: bool = False,
                 out: np.ndarray | None = None) -> np.ndarray:
    """Decode image bytes of type ``ext`` (".png", ".jpg", ".jpeg", ".exr").

    PNG/JPEG -> ``uint8``/``uint16`` RGB(A) or ``(H, W)`` grey; EXR -> ``float32`` ``(H, W, C)``.
    ``bgr``: colour channels in OpenCV's order B, G, R (A) instead (saves the swap's copy
    of every pixel).  ``out``: an array the image is decoded into when it has the image's
    shape and dtype (then it is returned; PNG is decoded in place, other types copied),
    else a new array is returned.  ``name`` is only used in error messages.
    """
    ext = ext.lower() if ext.startswith(".") else "." + ext.lower()
    if ext not in _EXTS:
        raise InputError(f"{name}: unsupported image type {ext!r}, expected one of {_EXTS}")
    if ext == ".exr":
        img = decode_exr(data, name)
        img = _to_cv(img) if bgr and img.ndim == 3 and img.shape[2] in (3, 4) else img
        return _into(img, out)
    if ext == ".png" and data[:8] == b"\x89PNG\r\n\x1a\n":
        from capture_pipeline.exchange.png import decode_png

        img = decode_png(data, name, bgr=bgr, out=out)
        if img is not None:
            return img
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{name}: not a decodable {ext} image")
    return _into(img if bgr else _from_cv(img), out)


def _into(img: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    if out is not None and out.shape == img.shape and out.dtype == img.dtype:
        out[...] = img
        return out
    return img


def read_image(path: PathLike) -> np.ndarray:
    """Read a PNG/JPEG/EXR file (see :func:`decode_image` for what comes back)."""
    p = Path(path)
    if p.suffix.lower() == ".exr":
        return read_exr(p)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(f"{p}: cannot read image ({e.strerror})") from None
    return decode_image(data, p.suffix, str(p))
