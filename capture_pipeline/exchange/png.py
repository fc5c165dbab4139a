"""PNG decoding for camera frames: non-interlaced 8/16-bit grey, RGB and RGBA, straight
into a caller's array.

``decode_png(data, name, bgr=False, out=None)`` returns ``(H, W)`` grey or ``(H, W, C)``
(C = 3, 4; with ``bgr`` colour in OpenCV's order B, G, R (A)), ``uint8`` or native
``uint16``: the same array OpenCV's ``imdecode(..., IMREAD_UNCHANGED)`` gives, bit for bit
(tested).  Anything else PNG allows (palette, grey + alpha, which OpenCV expands to
four channels, bit depths below 8, Adam7 interlacing) returns None, for OpenCV.

Why not libpng (through OpenCV): a 4096x3000 RGB frame takes 0.28 s there, two thirds of
it zlib's inflate; libdeflate (the ``deflate`` package) inflates 2.3x faster and releases
the GIL, and the row filters are undone by a compiled kernel that writes the caller's
array directly (the texture stage decodes 24 frames into one stack without a copy).
Format: PNG Specification, 3rd edition (W3C 2025), sections 5 (chunks: CRC-32 of every
critical chunk checked) and 7.3/9 (scanlines, filter types 0-4, Paeth predictor);
zlib's Adler-32 is checked by libdeflate.
"""

from __future__ import annotations

import struct

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.jit import njit

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: colour type -> samples per pixel (0 grey, 2 RGB, 6 RGBA; 3 palette and 4 grey + alpha
#: are OpenCV's)
_CHANNELS = {0: 1, 2: 3, 6: 4}


@njit(cache=True, inline="always")
def _fix_row(dst, o, stride, bpp, nbytes, swap_rb):
    # one unfiltered row of PNG bytes -> native samples: big-endian 16-bit pairs swapped,
    # and with ``swap_rb`` the first and third sample of every pixel exchanged
    if nbytes == 2:
        for j in range(o, o + stride, 2):
            t = dst[j]
            dst[j] = dst[j + 1]
            dst[j + 1] = t
    if swap_rb and nbytes == 1:
        for p in range(o, o + stride, bpp):
            t = dst[p]
            dst[p] = dst[p + 2]
            dst[p + 2] = t
    elif swap_rb:
        for p in range(o, o + stride, bpp):
            for b in range(nbytes):
                t = dst[p + b]
                dst[p + b] = dst[p + 2 * nbytes + b]
                dst[p + 2 * nbytes + b] = t


@njit(cache=True)
def _unfilter(raw, h, stride, bpp, nbytes, swap_rb, dst):
    """Undo the row filters of ``raw`` (``h`` rows of a filter byte + ``stride`` bytes)
    into ``dst`` (``h * stride`` bytes, the output array's memory), then make each row
    native (:func:`_fix_row`) once the row below no longer needs its PNG bytes.  Returns
    -1, or the first row with an invalid filter type."""
    fix = nbytes == 2 or swap_rb
    zero = np.zeros(stride, np.uint8)
    for y in range(h):
        base = y * (stride + 1)
        ft = raw[base]
        row = raw[base + 1:base + 1 + stride]
        cur = dst[y * stride:(y + 1) * stride]
        prev = dst[(y - 1) * stride:y * stride] if y > 0 else zero
        if ft == 0:
            cur[:] = row
        elif ft == 1:  # Sub
            for i in range(bpp):
                cur[i] = row[i]
            for i in range(bpp, stride):
                cur[i] = (row[i] + cur[i - bpp]) & 0xFF
        elif ft == 2:  # Up
            for i in range(stride):
                cur[i] = (row[i] + prev[i]) & 0xFF
        elif ft == 3:  # Average
            for i in range(bpp):
                cur[i] = (row[i] + (prev[i] >> 1)) & 0xFF
            for i in range(bpp, stride):
                cur[i] = (row[i] + ((np.uint16(cur[i - bpp]) + prev[i]) >> 1)) & 0xFF
        elif ft == 4:  # Paeth
            for i in range(bpp):
                cur[i] = (row[i] + prev[i]) & 0xFF
            for i in range(bpp, stride):
                a = np.int32(cur[i - bpp])
                b = np.int32(prev[i])
                c = np.int32(prev[i - bpp])
                p = a + b - c
                pa = abs(p - a)
                pb = abs(p - b)
                pc = abs(p - c)
                pr = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                cur[i] = (row[i] + pr) & 0xFF
        else:
            return y
        if fix and y > 0:
            _fix_row(dst, (y - 1) * stride, stride, bpp, nbytes, swap_rb)
    if fix and h > 0:
        _fix_row(dst, (h - 1) * stride, stride, bpp, nbytes, swap_rb)
    return -1


def png_header(data: bytes, name: str = "<bytes>") -> tuple[int, int, int, int, int]:
    """``(width, height, bit_depth, colour_type, interlace)`` from a PNG's IHDR."""
    if data[:8] != _SIGNATURE or len(data) < 33 or data[12:16] != b"IHDR":
        raise InputError(f"{name}: not a PNG file (no PNG signature and IHDR chunk)")
    w, h, bd, ct, _cm, _fm, il = struct.unpack(">IIBBBBB", data[16:29])
    return w, h, bd, ct, il


def decode_png(data: bytes, name: str = "<bytes>", bgr: bool = False,
               out: np.ndarray | None = None) -> np.ndarray | None:
    """Decode a PNG (module docstring) into ``out`` when it has the image's shape and
    dtype (C-contiguous ``(H, W)`` or ``(H, W, C)``), else into a new array; None for the
    kinds of PNG left to OpenCV.  Damaged files raise :class:`InputError`."""
    import deflate

    w, h, bd, ct, il = png_header(data, name)
    if ct not in _CHANNELS or bd not in (8, 16) or il != 0:
        return None
    C = _CHANNELS[ct]
    nbytes = bd // 8
    stride = w * C * nbytes
    mv = memoryview(data)  # chunk slices without copies (a camera frame has thousands)
    idat = []
    pos = 8
    while pos + 12 <= len(data):
        n, typ = struct.unpack(">I4s", data[pos:pos + 8])
        end = pos + 12 + n
        if end > len(data):
            raise InputError(f"{name}: PNG chunk {typ!r} at byte {pos} runs past the end of the file")
        if not typ[0] & 0x20:  # critical chunk (IHDR, PLTE, IDAT, IEND): check its CRC
            crc = struct.unpack(">I", data[end - 4:end])[0]
            if deflate.crc32(mv[pos + 4:end - 4]) != crc:
                raise InputError(f"{name}: PNG chunk {typ!r} at byte {pos} fails its CRC check")
        if typ == b"IDAT":
            idat.append(mv[pos + 8:end - 4])
        elif typ == b"IEND":
            break
        pos = end
    if not idat:
        raise InputError(f"{name}: PNG file has no image data (IDAT)")
    try:
        raw = deflate.zlib_decompress(idat[0] if len(idat) == 1 else b"".join(idat),
                                      h * (stride + 1))
    except deflate.DeflateError as e:
        raise InputError(f"{name}: PNG image data is damaged or of the wrong size ({e})") from None
    shape = (h, w) if C == 1 else (h, w, C)
    dtype = np.uint8 if nbytes == 1 else np.uint16
    if out is None or out.shape != shape or out.dtype != dtype or not out.flags.c_contiguous:
        out = np.empty(shape, dtype)
    bad = _unfilter(np.frombuffer(raw, np.uint8), h, stride, C * nbytes, nbytes,
                    bool(bgr and C >= 3), out.reshape(-1).view(np.uint8))
    if bad >= 0:
        raise InputError(f"{name}: PNG row {bad} has an invalid filter type")
    return out


def encode_png_up(arr: np.ndarray, level: int = 1) -> bytes:
    """``(H, W)`` grey or ``(H, W, 3|4)`` RGB(A) ``uint8``/``uint16`` -> PNG bytes: every row
    with the Up filter (each byte minus the one above, vectorised) and one IDAT chunk
    deflated by libdeflate at ``level`` (1..12).  For per-frame previews: 3x faster than
    libpng's adaptive filters at zlib level 1, and smaller on photographs (1.25 MB
    against 1.33 MB for the 8K bench's 1024x1024 preview).  Deterministic, no metadata."""
    import deflate

    a = np.asarray(arr)
    if a.dtype not in (np.uint8, np.uint16) or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ValueError(f"encode_png_up: expected (H, W[, 3|4]) uint8/uint16, got {a.shape} {a.dtype}")
    h, w = a.shape[:2]
    C = 1 if a.ndim == 2 else a.shape[2]
    be = a.astype(">u2") if a.dtype == np.uint16 else a
    rows = np.ascontiguousarray(be).view(np.uint8).reshape(h, -1)
    filt = np.empty((h, rows.shape[1] + 1), np.uint8)
    filt[:, 0] = 2  # Up
    filt[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filt[1:, 1:])  # uint8 arithmetic wraps mod 256
    ct = {n: t for t, n in _CHANNELS.items()}[C]
    ihdr = struct.pack(">IIBBBBB", w, h, 8 * a.dtype.itemsize, ct, 0, 0, 0)

    def chunk(typ: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + typ + body + struct.pack(">I", deflate.crc32(typ + body))

    return (_SIGNATURE + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", deflate.zlib_compress(filt.tobytes(), int(level)))
            + chunk(b"IEND", b""))
