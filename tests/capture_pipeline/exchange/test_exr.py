"""capture_pipeline.exchange.exr against the OpenEXR library: files it writes read back
bit for bit by the OpenEXR bindings, files the bindings write (tiled and scanline; ZIP,
ZIPS, uncompressed) read bit for bit by it, incompressible chunks stored raw, the files
it leaves to the bindings, damaged files, and decoding into a caller's buffer."""

from __future__ import annotations

import io

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange import exr


def _bindings_write(planes: np.ndarray, names, comp: str, tile: int) -> bytes:
    import OpenEXR

    hdr = {"compression": getattr(OpenEXR, f"{comp}_COMPRESSION"),
           "type": OpenEXR.tiledimage if tile else OpenEXR.scanlineimage}
    if tile:
        t = OpenEXR.TileDescription()
        t.xSize = t.ySize = tile
        t.mode, t.roundingMode = OpenEXR.ONE_LEVEL, OpenEXR.ROUND_DOWN
        hdr["tiles"] = t
    buf = io.BytesIO()
    OpenEXR.File(hdr, {n: np.ascontiguousarray(planes[i]) for i, n in enumerate(names)}).write(buf)
    return buf.getvalue()


def _bindings_read(data: bytes) -> tuple[dict, dict]:
    import OpenEXR

    f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
    return f.header(), {k: np.asarray(v.pixels) for k, v in f.channels().items()}


def _planes(shape, dtype, seed=0) -> np.ndarray:
    """Half smooth (compressible), half random bits (incompressible: those chunks are
    stored raw), so both chunk kinds occur."""
    rng = np.random.default_rng(seed)
    a = np.empty(shape, dtype)
    C, H, W = shape
    a[:, : H // 2] = np.linspace(0, 2, W, dtype=np.float32)[None, None]
    bits = np.uint16 if dtype == np.float16 else np.uint32
    a[:, H // 2:] = rng.integers(0, np.iinfo(bits).max, (C, H - H // 2, W), dtype=bits).view(dtype)
    return a


CASES = [((3, 70, 131), np.float16, ("R", "G", "B")), ((4, 130, 64), np.float16, ("R", "G", "B", "A")),
         ((2, 33, 200), np.float32, ("Z", "X")), ((1, 1, 5), np.float16, ("Y",))]


@pytest.mark.parametrize("shape,dtype,names", CASES)
@pytest.mark.parametrize("tile", [64, 0, 16])
def test_written_files_read_by_the_bindings_and_back(shape, dtype, names, tile):
    """Our bytes, read by the OpenEXR bindings: the header's type, tiles and ZIP, every
    channel bit for bit; read by exr.decode: the same planes, channels in name order; the
    bytes are the same on 1 and 3 threads; deflate levels 1 and 12 read back the same."""
    import OpenEXR

    a = _planes(shape, dtype)
    data = exr.encode(a, names, tile=tile)
    assert data == exr.encode(a, names, tile=tile, threads=1) == exr.encode(a, names, tile=tile, threads=3)
    hdr, ch = _bindings_read(data)
    assert hdr["type"] == (OpenEXR.tiledimage if tile else OpenEXR.scanlineimage)
    assert hdr["compression"] == OpenEXR.ZIP_COMPRESSION and "DateTime" not in hdr
    if tile:
        assert (hdr["tiles"].xSize, hdr["tiles"].ySize) == (tile, tile)
    for i, n in enumerate(names):
        assert ch[n].dtype == dtype and np.array_equal(ch[n].view(np.uint8), a[i].view(np.uint8)), n
    planes, got = exr.decode(data)
    assert got == sorted(names)
    for i, n in enumerate(names):
        assert np.array_equal(planes[got.index(n)].view(np.uint8), a[i].view(np.uint8)), n
    for level in (1, 12):
        p2, _ = exr.decode(exr.encode(a, names, tile=tile, level=level))
        assert np.array_equal(p2.view(np.uint8), planes.view(np.uint8))


def test_raw_chunks_occur_and_smooth_data_compresses():
    """The random half of the test planes cannot be deflated smaller, so its chunks are
    stored raw (the file is larger than the smooth half's share); the smooth half shrinks
    at least 10x."""
    a = _planes((3, 128, 128), np.float16)
    smooth = exr.encode(np.ascontiguousarray(a[:, :64]), ("R", "G", "B"), tile=64)
    both = exr.encode(a, ("R", "G", "B"), tile=64)
    assert len(smooth) < a[:, :64].nbytes / 10
    assert len(both) - len(smooth) >= a[:, 64:].nbytes  # raw chunks plus their headers


@pytest.mark.parametrize("comp", ["ZIP", "ZIPS", "NO"])
@pytest.mark.parametrize("tile", [64, 0, 32])
def test_files_of_the_bindings_read_bit_for_bit(comp, tile):
    """Files the OpenEXR bindings write (tiled or scanline, ZIP / ZIPS / none, half and
    float): exr.decode gives their planes bit for bit."""
    for shape, dtype, names in CASES[:3]:
        a = _planes(shape, dtype, seed=1)
        planes, got = exr.decode(_bindings_write(a, names, comp, tile))
        for i, n in enumerate(names):
            assert np.array_equal(planes[got.index(n)].view(np.uint8), a[i].view(np.uint8)), (comp, tile, n)


def test_other_files_left_to_the_bindings_and_buffer_reuse():
    """PIZ-compressed files are not decoded here (None: the caller uses the bindings);
    decoding into a matching C-contiguous buffer returns that buffer, a mismatched one is
    left alone."""
    a = _planes((3, 40, 40), np.float16)
    assert exr.decode(_bindings_write(a, ("R", "G", "B"), "PIZ", 0)) is None
    data = exr.encode(a, ("R", "G", "B"))
    buf = np.zeros((3, 40, 40), np.float16)
    planes, _ = exr.decode(data, out=buf)
    assert planes is buf and np.array_equal(buf[2].view(np.uint16), a[0].view(np.uint16))  # B G R order
    wrong = np.zeros((3, 40, 40), np.float32)
    planes, _ = exr.decode(data, out=wrong)
    assert planes is not wrong and not wrong.any()


@pytest.mark.parametrize("tile", [64, 0, 16])
def test_reused_chunks_give_the_same_bytes_and_selected_chunks_decode_alone(tile):
    """encode with chunks deflated earlier by encode_chunks (from other planes equal over
    those chunks) writes the same bytes as encoding everything; decode with ``select``
    inflates the named chunks only and leaves the rest of the buffer as it was."""
    a = _planes((3, 70, 131), np.float16)
    rects = exr.chunk_rects(a.shape, tile)
    keep = np.arange(len(rects)) % 3 == 1
    other = np.zeros_like(a)
    for r0, r1, x0, x1 in rects[keep]:
        other[:, r0:r1, x0:x1] = a[:, r0:r1, x0:x1]
    reuse = exr.encode_chunks(other, ("R", "G", "B"), tile, 4, np.flatnonzero(keep))
    data = exr.encode(a, ("R", "G", "B"), tile=tile, level=4)
    assert exr.encode(a, ("R", "G", "B"), tile=tile, level=4, reuse=reuse) == data
    buf = np.full_like(a, 7.0)
    got, names = exr.decode(data, out=buf, select=lambda r: np.array_equal(r, rects) and ~keep)
    assert got is buf and names == ["B", "G", "R"]
    ref, seven = a[::-1].view(np.uint16), np.float16(7.0).view(np.uint16)
    for (r0, r1, x0, x1), k in zip(rects, keep):
        block = got[:, r0:r1, x0:x1].view(np.uint16)  # bits: the random half holds NaNs
        assert (block == seven).all() if k else np.array_equal(block, ref[:, r0:r1, x0:x1])
    with pytest.raises(ValueError, match="select gave"):
        exr.decode(data, select=lambda r: np.ones(3, bool))


def test_damaged_files_raise_input_errors():
    """Not an EXR, a truncated file, a chunk whose zlib stream is corrupted: one line each
    naming the file."""
    a = _planes((3, 64, 64), np.float16)
    a[:, 32:] = 0.25  # every chunk deflated
    data = exr.encode(a, ("R", "G", "B"), tile=0)
    with pytest.raises(InputError, match=r"^x.exr: not a readable EXR file \(no OpenEXR magic number\)$"):
        exr.decode(b"garbage!", "x.exr")
    with pytest.raises(InputError, match=r"^x.exr: EXR chunk \d+ "):
        exr.decode(data[: len(data) - 40], "x.exr")
    bad = bytearray(data)
    bad[-20:-10] = b"\xff" * 10
    with pytest.raises(InputError, match=r"^x.exr: EXR chunk 3 does not inflate"):
        exr.decode(bytes(bad), "x.exr")


def test_encode_refuses_bad_planes():
    """Wrong dimensions, dtype, names or deflate level: ValueError naming what was expected."""
    with pytest.raises(ValueError, match=r"must be \(C, H, W\) with C = 2 distinct names"):
        exr.encode(np.zeros((3, 4, 4), np.float16), ("R", "G"))
    with pytest.raises(ValueError, match="float16 or float32, got float64"):
        exr.encode(np.zeros((1, 4, 4)), ("Y",))
    with pytest.raises(ValueError, match=r"level must be in 1..12, got 0"):
        exr.encode(np.zeros((1, 4, 4), np.float16), ("Y",), level=0)
