"""The PNG decoder (capture_pipeline/exchange/png.py) against libpng (OpenCV's imdecode)
as the reference: every filter type, bit depth and channel count it handles, bit for
bit; in-place decoding; the fallbacks; damaged files."""

import struct
import zlib

import cv2
import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange import images as im
from capture_pipeline.exchange.png import decode_png

_COLOUR_TYPE = {1: 0, 2: 4, 3: 2, 4: 6}


def _chunk(typ: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + typ + body + struct.pack(">I", zlib.crc32(typ + body))


def _filter(rows: np.ndarray, bpp: int, ft: np.ndarray) -> np.ndarray:
    """PNG-filter ``rows (H, stride)`` uint8 with filter type ``ft[y]`` per row (the
    encoder's side of PNG spec section 9, vectorised over the original bytes)."""
    x = rows.astype(np.int32)
    a = np.zeros_like(x)
    a[:, bpp:] = x[:, :-bpp]
    b = np.zeros_like(x)
    b[1:] = x[:-1]
    c = np.zeros_like(x)
    c[1:, bpp:] = x[:-1, :-bpp]
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
    pred = np.stack([np.zeros_like(x), a, b, (a + b) // 2, paeth])  # types 0..4
    out = (x - pred[ft, np.arange(len(x))]) % 256
    return np.concatenate([ft[:, None], out], axis=1).astype(np.uint8)


def _png(img: np.ndarray, ft: np.ndarray, chunks: int = 1) -> bytes:
    """A PNG of ``img`` (H, W[, C]) uint8/uint16 (RGB order) with the given row filters,
    its image data split over ``chunks`` IDAT chunks."""
    h, w = img.shape[:2]
    C = 1 if img.ndim == 2 else img.shape[2]
    be = img.astype(img.dtype.newbyteorder(">")) if img.dtype == np.uint16 else img
    rows = np.ascontiguousarray(be).view(np.uint8).reshape(h, -1)
    z = zlib.compress(_filter(rows, C * img.dtype.itemsize, ft).tobytes(), 6)
    cut = np.linspace(0, len(z), chunks + 1).astype(int)
    ihdr = struct.pack(">IIBBBBB", w, h, 8 * img.dtype.itemsize, _COLOUR_TYPE[C], 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"tEXt", b"k\x00v")
            + b"".join(_chunk(b"IDAT", z[cut[i]:cut[i + 1]]) for i in range(chunks))
            + _chunk(b"IEND", b""))


def _image(dtype, C, h=23, w=31, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    hi = np.iinfo(dtype).max
    # smooth ramps plus noise: the predictors see both small and wrapped-around residuals
    yy, xx = np.mgrid[0:h, 0:w]
    base = (yy * 7 + xx * 13)[:, :, None] * (hi // 500) + rng.integers(0, hi // 8, (h, w, C))
    img = (base % (hi + 1)).astype(dtype)
    return img[:, :, 0] if C == 1 else img


def _libpng(data: bytes, bgr: bool) -> np.ndarray:
    ref = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if ref.ndim == 3 and ref.shape[2] >= 3 and not bgr:
        ref = ref[:, :, [2, 1, 0, 3][:ref.shape[2]]]
    return ref


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("C", [1, 3, 4])
@pytest.mark.parametrize("bgr", [False, True])
def test_every_filter_matches_libpng(dtype, C, bgr):
    """Rows filtered with types 0-4 (each type on its own rows and mixed, the first row
    too, where 'up' is zero) decode to libpng's output bit for bit, in both channel
    orders, with the image data split over several IDAT chunks."""
    img = _image(dtype, C)
    ft = np.arange(img.shape[0]) % 5
    ft[0] = 4  # Paeth on the first row: up and up-left are zero
    data = _png(img, ft, chunks=3)
    got = decode_png(data, "t.png", bgr=bgr)
    ref = _libpng(data, bgr)
    assert got.dtype == ref.dtype == dtype and got.shape == ref.shape
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(_libpng(data, False), img)  # the test's encoder is right


@pytest.mark.parametrize("level", [0, 1, 9])
def test_libpng_encoded_files(level):
    """PNGs as libpng writes them (its adaptive per-row filter choice, OpenCV's writer)
    decode exactly as libpng reads them back."""
    img = _image(np.uint8, 3, h=64, w=97, seed=1)
    ok, enc = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, level])
    data = enc.tobytes()
    np.testing.assert_array_equal(decode_png(data, bgr=True), _libpng(data, True))
    np.testing.assert_array_equal(im.decode_image(data, ".png"), img[:, :, ::-1])


def test_decodes_in_place_and_copies_otherwise():
    """``out`` of the image's shape is filled and returned (no new array); of another
    shape, a new array comes back and ``out`` is untouched."""
    img = _image(np.uint8, 3)
    data = _png(img, np.full(img.shape[0], 3))
    out = np.zeros_like(img)
    assert im.decode_image(data, ".png", out=out) is out
    np.testing.assert_array_equal(out, img)
    other = np.zeros((img.shape[0], img.shape[1], 4), np.uint8)
    got = im.decode_image(data, ".png", out=other)
    assert got is not other and not other.any()
    np.testing.assert_array_equal(got, img)


def test_other_kinds_go_to_opencv():
    """Palette, 1-bit and grey + alpha PNGs (left to OpenCV): decode_png says None and
    decode_image still returns libpng's pixels."""
    import io

    from PIL import Image

    ga = _png(_image(np.uint16, 2), np.arange(23) % 5)
    assert decode_png(ga) is None
    np.testing.assert_array_equal(im.decode_image(ga, ".png"), _libpng(ga, False))
    rng = np.random.default_rng(2)
    for mode, arr in (("P", rng.integers(0, 16, (9, 11), dtype=np.uint8)),
                      ("1", rng.integers(0, 2, (9, 11), dtype=np.uint8) * 255)):
        pil = Image.fromarray(arr, "L").convert(mode)
        buf = io.BytesIO()
        pil.save(buf, "PNG")
        data = buf.getvalue()
        assert decode_png(data) is None
        np.testing.assert_array_equal(im.decode_image(data, ".png"), _libpng(data, False))


def test_damaged_files_are_input_errors():
    img = _image(np.uint8, 3)
    data = bytearray(_png(img, np.zeros(img.shape[0], int)))
    bad_crc = bytes(data[:-20]) + bytes([data[-20] ^ 1]) + bytes(data[-19:])  # inside IDAT
    with pytest.raises(InputError, match="cam03.png: PNG chunk b'IDAT' at byte .* fails its CRC"):
        decode_png(bad_crc, "cam03.png")
    with pytest.raises(InputError, match="cam03.png: PNG chunk .* runs past the end"):
        decode_png(bytes(data[:-30]), "cam03.png")
    rows = _filter(np.ascontiguousarray(img).reshape(img.shape[0], -1), 3, np.zeros(img.shape[0], int))
    rows[4, 0] = 7  # filter type 7 does not exist
    z = zlib.compress(rows.tobytes())
    ihdr = struct.pack(">IIBBBBB", img.shape[1], img.shape[0], 8, 2, 0, 0, 0)
    bad_ft = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", z) + _chunk(b"IEND", b"")
    with pytest.raises(InputError, match="cam03.png: PNG row 4 has an invalid filter type"):
        decode_png(bad_ft, "cam03.png")
    short = (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", z[:-9] + zlib.compress(b"")[-4:])
             + _chunk(b"IEND", b""))
    with pytest.raises(InputError, match="cam03.png: PNG image data is damaged"):
        decode_png(short, "cam03.png")
    with pytest.raises(InputError, match="cam03.png: not a PNG file"):
        decode_png(b"GIF89a" + bytes(40), "cam03.png")


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("C", [1, 3, 4])
def test_encode_png_up_round_trips(dtype, C):
    """The preview writer's files read back exactly, through libpng and through
    decode_png, and the same array gives the same bytes."""
    from capture_pipeline.exchange.png import encode_png_up

    img = _image(dtype, C, h=40, w=29, seed=3)
    data = encode_png_up(img)
    assert data == encode_png_up(img.copy())
    np.testing.assert_array_equal(_libpng(data, False), img)
    np.testing.assert_array_equal(decode_png(data), img)
    with pytest.raises(ValueError, match="expected"):
        encode_png_up(img.astype(np.float32))
