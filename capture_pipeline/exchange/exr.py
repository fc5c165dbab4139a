"""OpenEXR files with ZIP compression (tiled or scanline), written and read without the
OpenEXR library.

Arrays: channel planes ``(C, H, W)`` of ``float16`` (EXR ``HALF``) or ``float32``
(``FLOAT``), row 0 at the top, one plane per channel, channels named by ``names`` (the file
stores them sorted by name, as the format requires).

Why not the OpenEXR bindings here: at 8192 x 8192 their tiled ZIP read returns fresh
arrays (on this project's VMs fresh memory costs up to ~3.5 s per GB in page faults) that
``images.decode_exr`` then stacked and converted to float32, and zlib's deflate at
OpenEXR's level writes a half RGB frame in 4-6 s on two cores.  Here the chunks are
(in)flated by libdeflate (the ``deflate`` package, which releases the GIL) on a few
threads, and the format's byte reordering and predictor are undone by compiled kernels
straight into a caller's planes, so a stage reuses one buffer for every frame.

Format (OpenEXR, "OpenEXR File Layout" and "Technical Introduction", openexr.com): magic
``76 2f 31 01``, version 2 (flag 0x200 for a single-part tiled file), a header of
``name\\0 type\\0 size value`` attributes ending with ``\\0`` (written: ``channels``,
``compression``, ``dataWindow``, ``displayWindow``, ``lineOrder`` INCREASING_Y,
``pixelAspectRatio``, ``screenWindowCenter``, ``screenWindowWidth``, and ``tiles`` for a
tiled file: the required ones, no date, so equal planes give equal bytes), the offset
table (one little-endian uint64 per chunk) and the chunks: ``int32 y, int32 size, data``
(scanline: 16 lines for ZIP, 1 for ZIPS and none) or ``int32 tx, ty, level x, level y,
size, data`` (one tile of a one-level tiled file, tiles row by row); a chunk's data is
its lines, each line its channels in name order.  ZIP (the
format's "zlib compression, in blocks of 16 scan lines"): the chunk's bytes split into
the even-indexed bytes followed by the odd-indexed ones, then each byte replaced by
``(b[i] - b[i - 1] + 128) mod 256`` (the first kept), then zlib; a chunk whose zlib
stream would not be smaller than its raw bytes is stored raw, and readers take a chunk
whose size equals the raw size as raw (the reference implementation's rule, read in its
``ImfZip.cpp``; nothing here is copied from it).  Files the reader does not handle
(multi-part, deep, mip/rip-mapped or oblong tiles, other compressions, uint, mixed or
subsampled channels) give ``None`` to the caller, which falls back to the OpenEXR
bindings.
"""

from __future__ import annotations

import struct
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from capture_pipeline.errors import InputError
from capture_pipeline.jit import njit

MAGIC = b"\x76\x2f\x31\x01"
#: compression id -> scanlines per chunk (NO_COMPRESSION, ZIPS, ZIP)
_LINES = {0: 1, 2: 1, 3: 16}
ZIP = 3
#: pixel type id (HALF, FLOAT) <-> numpy dtype
_TYPES = {1: np.dtype(np.float16), 2: np.dtype(np.float32)}
#: libdeflate level for the chunks (1..12): on the 8K blend bench's half RGB frame level 4
#: costs 2.4-2.5 CPU-s for 42.6 MiB, level 1 1.8-1.9 CPU-s for 44.9 MiB
LEVEL = 4


# ---------------------------------------------------------------- compiled byte passes

@njit(cache=True)
def _pack(src, order, r0, r1, q0, q1, out):
    """One chunk: rows ``r0..r1``, byte pairs ``q0..q1`` of every channel ``order[c]`` of
    ``src (C, H, W')`` (``uint16`` pairs, low byte first) -> ``out`` (its lines x channels
    x pairs, reordered and predicted, module doc): the low bytes (each minus the previous
    low byte + 128), then the high bytes (the first minus the last low byte), one pass.
    Serial: the writer's threads each run it on their own chunks."""
    C = order.shape[0]
    half = (r1 - r0) * C * (q1 - q0)  # low bytes first, then as many high bytes
    j = 0
    pl = np.int32(128)  # the first byte is kept: b - 128 + 128
    ph = np.int32(128)
    for y in range(r0, r1):
        for c in range(C):
            ch = order[c]
            for q in range(q0, q1):
                v = np.int32(src[ch, y, q])
                lo = v & 255
                hi = v >> 8
                out[j] = np.uint8((lo - pl + 128) & 255)
                out[j + half] = np.uint8((hi - ph + 128) & 255)
                pl = lo
                ph = hi
                j += 1
    # the first high byte follows the last low byte
    out[half] = np.uint8((np.int32(src[order[0], r0, q0] >> 8) - pl + 128) & 255)


@njit(cache=True)
def _unpack(raw, predicted, r0, r1, q0, q1, dst):
    """The inverse of :func:`_pack` for one chunk's bytes ``raw`` into ``dst (C, H, W' * 2)``
    (bytes; each pair's low byte first); with ``predicted`` False the chunk holds raw
    scanline bytes (stored, not compressed) and is copied.  Serial (the reader's
    threads)."""
    C = dst.shape[0]
    j = 0
    if not predicted:
        for y in range(r0, r1):
            for c in range(C):
                for q in range(2 * q0, 2 * q1):
                    dst[c, y, q] = raw[j]
                    j += 1
        return
    acc = np.int32(128)  # the first byte is kept as it is
    for y in range(r0, r1):
        for c in range(C):
            for q in range(q0, q1):
                acc = (acc + np.int32(raw[j]) - 128) & 255
                dst[c, y, 2 * q] = np.uint8(acc)
                j += 1
    for y in range(r0, r1):
        for c in range(C):
            for q in range(q0, q1):
                acc = (acc + np.int32(raw[j]) - 128) & 255
                dst[c, y, 2 * q + 1] = np.uint8(acc)
                j += 1


# ---------------------------------------------------------------- header

def _attr(name: str, typ: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + typ.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _header(names: list[str], ptype: int, H: int, W: int, tile: int) -> bytes:
    chl = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", ptype, 0, 1, 1) for n in names) + b"\0"
    box = struct.pack("<iiii", 0, 0, W - 1, H - 1)
    attrs = [_attr("channels", "chlist", chl),
             _attr("compression", "compression", bytes([ZIP])),
             _attr("dataWindow", "box2i", box),
             _attr("displayWindow", "box2i", box),
             _attr("lineOrder", "lineOrder", b"\0"),
             _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
             _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
             _attr("screenWindowWidth", "float", struct.pack("<f", 1.0))]
    if tile:  # ONE_LEVEL, ROUND_DOWN
        attrs.append(_attr("tiles", "tiledesc", struct.pack("<IIB", tile, tile, 0)))
    version = 2 | (0x200 if tile else 0)
    return MAGIC + struct.pack("<I", version) + b"".join(attrs) + b"\0"


def _workers(threads: int | None) -> int:
    import os

    if threads is not None:
        return max(1, int(threads))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _rects(H: int, W: int, lines: int, tile: int) -> np.ndarray:
    """``(n, 4)`` int64 ``r0, r1, x0, x1`` of every chunk in file order: scanline blocks of
    ``lines`` rows, or ``tile x tile`` tiles row by row (ONE_LEVEL, INCREASING_Y)."""
    if not tile:
        r0 = np.arange(0, H, lines)
        return np.stack([r0, np.minimum(r0 + lines, H), np.zeros_like(r0), np.full_like(r0, W)], 1).astype(np.int64)
    ty, tx = np.meshgrid(np.arange(0, H, tile), np.arange(0, W, tile), indexing="ij")
    ty, tx = ty.reshape(-1), tx.reshape(-1)
    return np.stack([ty, np.minimum(ty + tile, H), tx, np.minimum(tx + tile, W)], 1).astype(np.int64)


# ---------------------------------------------------------------- write

def _check(planes: np.ndarray, names, tile: int, level: int) -> None:
    if planes.ndim != 3 or len(names) != planes.shape[0] or len(set(names)) != len(names):
        raise ValueError(f"exr.encode: planes {planes.shape} must be (C, H, W) with C = {len(names)} "
                         "distinct names")
    if planes.dtype not in (np.float16, np.float32):
        raise ValueError(f"exr.encode: planes must be float16 or float32, got {planes.dtype}")
    if not all(isinstance(n, str) and n and "\0" not in n and len(n) < 32 for n in names):
        raise ValueError(f"exr.encode: channel names must be 1-31 characters, got {list(names)}")
    if not 1 <= int(level) <= 12:
        raise ValueError(f"exr.encode: level must be in 1..12, got {level}")
    if tile < 0 or planes.shape[1] == 0 or planes.shape[2] == 0:
        raise ValueError(f"exr.encode: tile must be >= 0 and the planes non-empty, got {tile}, {planes.shape}")


def chunk_rects(shape: tuple, tile: int = 64) -> np.ndarray:
    """``(n, 4)`` int64 ``r0, r1, x0, x1`` of the chunks :func:`encode` writes for planes of
    ``shape (C, H, W)`` (file order: ZIP's 16-line blocks, or tiles row by row)."""
    return _rects(int(shape[1]), int(shape[2]), _LINES[ZIP], tile)


def encode(planes: np.ndarray, names: tuple | list, tile: int = 64, level: int = LEVEL,
           threads: int | None = None, reuse: dict | None = None) -> bytes:
    """Planes ``(C, H, W)`` float16 or float32 named ``names`` -> bytes of a ZIP-compressed
    EXR, tiled ``tile x tile`` (one level), or scanline with ``tile = 0`` (module doc).
    The bytes depend on the planes, names, ``tile`` and ``level`` only, not on ``threads``
    (the deflate threads: default the CPUs this process may use).  ``reuse``: chunk index
    -> its bytes from :func:`encode_chunks` of planes equal to these over that chunk (same
    names, tile and level), taken as they are instead of deflated again."""
    planes = np.asarray(planes)
    _check(planes, names, tile, level)
    C, H, W = planes.shape
    rects = chunk_rects(planes.shape, tile)
    reuse = reuse or {}
    todo = [k for k in range(len(rects)) if k not in reuse]
    done = encode_chunks(planes, names, tile, level, todo, threads)
    chunks = [reuse[k] if k in reuse else done[k] for k in range(len(rects))]
    pp = planes.dtype.itemsize // 2
    order = sorted(range(C), key=lambda i: names[i])
    head = _header([names[i] for i in order], 1 if pp == 1 else 2, H, W, tile)
    table = np.cumsum([len(head) + 8 * len(chunks)] + [len(c) for c in chunks[:-1]]).astype("<u8")
    return head + table.tobytes() + b"".join(chunks)


def encode_chunks(planes: np.ndarray, names: tuple | list, tile: int, level: int, which,
                  threads: int | None = None) -> dict:
    """Chunk index -> the bytes :func:`encode` writes for that chunk (its header, size and
    deflated data), for the chunks ``which`` (indices into :func:`chunk_rects`)."""
    import deflate

    planes = np.asarray(planes)
    _check(planes, names, tile, level)
    C = planes.shape[0]
    order = np.array(sorted(range(C), key=lambda i: names[i]), np.int64)
    src = np.ascontiguousarray(planes)
    pp = src.dtype.itemsize // 2  # byte pairs per sample
    pairs = src.view(np.uint16).reshape(C, src.shape[1], src.shape[2] * pp)
    rects = chunk_rects(src.shape, tile)
    which = [int(k) for k in which]
    if not which:
        return {}
    per = max(1, len(which) // (16 * _workers(threads)))  # chunks per task
    sel = rects[which]
    largest = int(((sel[:, 1] - sel[:, 0]) * (sel[:, 3] - sel[:, 2])).max()) * C * pp * 2

    def one(i0: int) -> list[tuple[int, bytes]]:
        outs = []
        scratch = np.empty(largest, np.uint8)
        for k in which[i0:i0 + per]:
            r0, r1, x0, x1 = (int(v) for v in rects[k])
            body = scratch[:(r1 - r0) * (x1 - x0) * C * pp * 2]
            _pack(pairs, order, r0, r1, x0 * pp, x1 * pp, body)
            z = deflate.zlib_compress(body, int(level))
            if len(z) >= len(body):  # stored raw: the chunk's scanline bytes as they are
                z = np.ascontiguousarray(np.moveaxis(src[order, r0:r1, x0:x1], 1, 0)).tobytes()
            head = struct.pack("<iiii", x0 // tile, r0 // tile, 0, 0) if tile else struct.pack("<i", r0)
            outs.append((k, head + struct.pack("<i", len(z)) + z))
        return outs

    with ThreadPoolExecutor(max_workers=_workers(threads)) as ex:
        return dict(c for part in ex.map(one, range(0, len(which), per)) for c in part)


# ---------------------------------------------------------------- read

def _parse_header(data: bytes, name: str) -> dict | None:
    if len(data) < 8 or data[:4] != MAGIC:
        raise InputError(f"{name}: not a readable EXR file (no OpenEXR magic number)")
    version = struct.unpack("<I", data[4:8])[0]
    if version & 0xFF != 2 or version & (0x800 | 0x1000):
        return None  # deep or multi-part: the OpenEXR bindings read it
    pos, attrs = 8, {}
    try:
        while data[pos] != 0:
            e1 = data.index(b"\0", pos)
            e2 = data.index(b"\0", e1 + 1)
            n = struct.unpack("<i", data[e2 + 1:e2 + 5])[0]
            attrs[data[pos:e1].decode("latin-1")] = (data[e1 + 1:e2].decode("latin-1"),
                                                     data[e2 + 5:e2 + 5 + n])
            pos = e2 + 5 + n
            if n < 0 or pos > len(data):
                raise ValueError
    except (ValueError, IndexError, struct.error):
        raise InputError(f"{name}: not a readable EXR file (damaged header)") from None
    need = ("channels", "compression", "dataWindow") + (("tiles",) if version & 0x200 else ())
    if any(k not in attrs for k in need):
        raise InputError(f"{name}: not a readable EXR file (header lacks one of {need})")
    comp = attrs["compression"][1][0]
    if comp not in _LINES:
        return None
    tile = 0
    if version & 0x200:
        xs, ys, mode = struct.unpack("<IIB", attrs["tiles"][1][:9])
        if xs != ys or mode & 15 != 0 or xs == 0:
            return None  # mip/rip maps or oblong tiles
        tile = xs
    x0, y0, x1, y1 = struct.unpack("<iiii", attrs["dataWindow"][1])
    chl, chans, p = attrs["channels"][1], [], 0
    while p < len(chl) and chl[p] != 0:
        e = chl.index(b"\0", p)
        ptype, _lin, xsub, ysub = struct.unpack("<iB3xii", chl[e + 1:e + 17])
        chans.append((chl[p:e].decode("latin-1"), ptype, xsub, ysub))
        p = e + 17
    if not chans:
        raise InputError(f"{name}: EXR file has no channels")
    if any(c[1] not in _TYPES or (c[2], c[3]) != (1, 1) for c in chans) or len({c[1] for c in chans}) != 1:
        return None  # uint, subsampled or mixed pixel types: the OpenEXR bindings read it
    return {"start": pos + 1, "compression": comp, "H": y1 - y0 + 1, "W": x1 - x0 + 1, "y0": y0,
            "tile": tile, "names": [c[0] for c in chans], "dtype": _TYPES[chans[0][1]]}


def decode(data: bytes, name: str = "<bytes>", out: np.ndarray | None = None,
           threads: int | None = None, select=None) -> tuple[np.ndarray, list[str]] | None:
    """EXR bytes -> ``(planes (C, H, W), names)``: the file's channels in its (name) order,
    float16 for HALF and float32 for FLOAT, decoded into ``out`` when it is a C-contiguous
    array of that shape and dtype, else into a new one.  ``None`` for the files left to
    the OpenEXR bindings (module doc); a damaged file raises :class:`InputError`.

    ``select(rects) -> (n,) bool``, given the chunks' rectangles ``(n, 4)`` int64 ``r0, r1,
    x0, x1`` (rows and columns, half-open), names the chunks to inflate; the others' texels
    are left as ``out`` holds them (0 in a new array); their headers are still checked."""
    import deflate

    h = _parse_header(data, name)
    if h is None:
        return None
    C, H, W, dt, tile = len(h["names"]), h["H"], h["W"], h["dtype"], h["tile"]
    if H <= 0 or W <= 0:
        raise InputError(f"{name}: EXR data window {W} x {H} is empty")
    lines = _LINES[h["compression"]]
    rects = _rects(H, W, lines, tile)
    n = len(rects)
    start = h["start"]
    if start + 8 * n > len(data):
        raise InputError(f"{name}: not a readable EXR file (truncated offset table)")
    offsets = np.frombuffer(data, "<u8", n, start).astype(np.int64)
    if out is None or out.shape != (C, H, W) or out.dtype != dt or not out.flags.c_contiguous:
        out = np.empty((C, H, W), dt) if select is None else np.zeros((C, H, W), dt)
    wanted = None if select is None else np.asarray(select(rects), bool)
    if wanted is not None and wanted.shape != (n,):
        raise ValueError(f"exr.decode: select gave {wanted.shape}, expected ({n},) for {name}")
    pp = dt.itemsize // 2
    dst = out.view(np.uint8).reshape(C, H, W * pp * 2)
    mv = memoryview(data)
    zipped = h["compression"] != 0
    ntx = (W + tile - 1) // tile if tile else 1
    per = max(1, n // (16 * _workers(threads)))

    def one(k0: int) -> list[int]:
        idx = []
        for k in range(k0, min(n, k0 + per)):
            o = int(offsets[k])
            hl = 20 if tile else 8
            if o < 0 or o + hl > len(data):
                raise InputError(f"{name}: EXR chunk {k} lies past the end of the file")
            if tile:
                tx, ty, lx, ly, size = struct.unpack("<iiiii", data[o:o + 20])
                j = ty * ntx + tx
                ok = lx == 0 and ly == 0 and 0 <= tx < ntx and 0 <= j < n
            else:
                y, size = struct.unpack("<ii", data[o:o + 8])
                r = y - h["y0"]
                j = r // lines
                ok = 0 <= r < H and r % lines == 0
            if not ok or size < 0 or o + hl + size > len(data):
                raise InputError(f"{name}: EXR chunk {k} is damaged (its header or size)")
            r0, r1, x0, x1 = (int(v) for v in rects[j])
            raw_n = (r1 - r0) * (x1 - x0) * C * dt.itemsize
            if wanted is not None and not wanted[j]:
                idx.append(j)
                continue
            body = mv[o + hl:o + hl + size]
            if zipped and size < raw_n:
                try:
                    body = deflate.zlib_decompress(body, raw_n)
                except deflate.DeflateError as e:
                    raise InputError(f"{name}: EXR chunk {k} does not inflate ({e})") from None
                if len(body) != raw_n:
                    raise InputError(f"{name}: EXR chunk {k} inflates to {len(body)} bytes, expected {raw_n}")
                _unpack(np.frombuffer(body, np.uint8), True, r0, r1, x0 * pp, x1 * pp, dst)
            elif size == raw_n:
                _unpack(np.frombuffer(body, np.uint8), False, r0, r1, x0 * pp, x1 * pp, dst)
            else:
                raise InputError(f"{name}: EXR chunk {k} holds {size} bytes, expected {raw_n}")
            idx.append(j)
        return idx

    with ThreadPoolExecutor(max_workers=_workers(threads)) as ex:
        seen = sorted(j for part in ex.map(one, range(0, n, per)) for j in part)
    if seen != list(range(n)):
        raise InputError(f"{name}: EXR offset table names some blocks twice and others never")
    return out, list(h["names"])
