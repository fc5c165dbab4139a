"""Round trips of the image writers (PNG 8/16, JPEG, EXR half/float) and the sRGB curve."""

import hashlib

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange import images as im


def _rgb(dtype, h=37, w=53, c=3, seed=0):
    rng = np.random.default_rng(seed)
    hi = np.iinfo(dtype).max
    return rng.integers(0, hi + 1, size=(h, w, c), dtype=np.int64).astype(dtype)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("c", [3, 4])
def test_png_roundtrip_exact_and_rgb_order(tmp_path, dtype, c):
    a = _rgb(dtype, c=c)
    data = im.write_png(tmp_path / "a.png", a)
    b = im.read_image(tmp_path / "a.png")
    assert b.dtype == dtype and b.shape == a.shape
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(im.decode_image(data, ".png"), a)


def test_png_channel_order_is_rgb_on_disk(tmp_path):
    import cv2
    a = np.zeros((4, 4, 3), np.uint8)
    a[..., 0] = 200  # red
    im.write_png(tmp_path / "r.png", a)
    bgr = cv2.imread(str(tmp_path / "r.png"))
    assert bgr[0, 0, 2] == 200 and bgr[0, 0, 0] == 0  # OpenCV sees red in its last channel


def test_png_is_deterministic():
    a = _rgb(np.uint8)
    assert im.encode_png(a) == im.encode_png(a.copy())


def test_jpeg_roundtrip_close(tmp_path):
    # smooth image: JPEG at q=95 keeps it within a few code values
    y, x = np.mgrid[0:64, 0:80]
    a = np.stack([x * 3, y * 3, (x + y) * 1.5], -1).astype(np.uint8)
    im.write_jpeg(tmp_path / "a.jpg", a, quality=95)
    b = im.read_image(tmp_path / "a.jpg")
    assert b.shape == a.shape and b.dtype == np.uint8
    assert np.abs(b.astype(int) - a).mean() < 2.0


@pytest.mark.parametrize("pixel_type,tol", [("half", 1e-3), ("float", 0.0)])
@pytest.mark.parametrize("c", [3, 4])
def test_exr_roundtrip(tmp_path, pixel_type, tol, c):
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 4, size=(70, 131, c)).astype(np.float32)  # not a tile multiple
    data = im.write_exr(tmp_path / "a.exr", a, pixel_type)
    assert data == (tmp_path / "a.exr").read_bytes()
    b = im.read_image(tmp_path / "a.exr")
    assert b.shape == a.shape and b.dtype == np.float32
    np.testing.assert_allclose(b, a, rtol=tol, atol=0)
    np.testing.assert_array_equal(im.decode_image(data, "exr"), b)


def test_exr_in_memory_deterministic_tiled_no_datetime(tmp_path):
    """Equal arrays give byte-identical EXRs (in memory and on disk); the file is tiled
    64x64, ZIP, half, and carries no DateTime (the header is read back independently)."""
    import OpenEXR
    a = np.random.default_rng(2).uniform(size=(100, 90, 3)).astype(np.float32)
    d1 = im.write_exr(None, a)
    d2 = im.write_exr(tmp_path / "y.exr", a.copy())
    assert hashlib.sha256(d1).digest() == hashlib.sha256(d2).digest()
    assert (tmp_path / "y.exr").read_bytes() == d1
    (tmp_path / "x.exr").write_bytes(d1)
    f = OpenEXR.File(str(tmp_path / "x.exr"), separate_channels=True)
    hdr = f.header()
    assert hdr["type"] == OpenEXR.tiledimage
    assert (hdr["tiles"].xSize, hdr["tiles"].ySize) == (64, 64)
    assert hdr["compression"] == OpenEXR.ZIP_COMPRESSION
    assert "DateTime" not in hdr and "capDate" not in hdr
    assert sorted(f.channels()) == ["B", "G", "R"]
    assert all(ch.pixels.dtype == np.float16 for ch in f.channels().values())


def test_exr_planes_equal_the_interleaved_writer():
    """encode_exr_planes((C, H, W)) writes the same bytes as encode_exr((H, W, C)) (the
    texture stage writes planes), whatever the deflate thread count; bad shapes refused."""
    a = np.random.default_rng(4).uniform(0, 2, size=(130, 200, 4)).astype(np.float32)
    planes = np.ascontiguousarray(np.moveaxis(a, 2, 0))
    ref = im.encode_exr(a)
    assert im.encode_exr_planes(planes, ("R", "G", "B", "A"), threads=0) == ref
    assert im.encode_exr_planes(planes, ("R", "G", "B", "A"), threads=2) == ref
    assert im.encode_exr_planes(planes, ("R", "G", "B", "A"), threads=5) == ref
    with pytest.raises(ValueError, match=r"planes \(4, 130, 200\) must be \(C, H, W\) with C = 3"):
        im.encode_exr_planes(planes, ("R", "G", "B"))


def test_exr_single_channel_roundtrip_and_name_order(tmp_path):
    """A (H, W) array is stored as channel Y and read back as (H, W, 1), exactly for
    half-representable values."""
    a = (np.arange(12 * 7, dtype=np.float32).reshape(12, 7) / 8.0)
    b = im.decode_image(im.write_exr(None, a), ".exr")
    assert b.shape == (12, 7, 1)
    np.testing.assert_array_equal(b[..., 0], a)


def test_exr_no_leak_message_at_exit(tmp_path):
    """Writing and reading EXRs leaves nothing on stderr at interpreter exit (OpenImageIO's
    nanobind module used to report leaked instances there)."""
    import subprocess
    import sys
    code = ("import numpy as np; from capture_pipeline.exchange.images import write_exr, read_exr; "
            f"write_exr({str(tmp_path / 'a.exr')!r}, np.zeros((8, 8, 4), np.float32)); "
            f"read_exr({str(tmp_path / 'a.exr')!r})")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stderr == ""


def test_corrupt_exr_raises_input_error(tmp_path):
    """A truncated or garbage EXR is an InputError naming the file, not a crash."""
    data = im.write_exr(None, np.ones((80, 80, 3), np.float32))
    with pytest.raises(InputError, match="cut.exr"):
        im.decode_image(data[: len(data) // 2], ".exr", "cut.exr")
    (tmp_path / "g.exr").write_bytes(b"garbage")
    with pytest.raises(InputError, match="g.exr: not a readable EXR"):
        im.read_image(tmp_path / "g.exr")


def test_bad_bytes_raise_input_error():
    with pytest.raises(InputError, match="broken.png"):
        im.decode_image(b"not an image", ".png", "broken.png")
    with pytest.raises(InputError, match="unsupported"):
        im.decode_image(b"", ".bmp")
