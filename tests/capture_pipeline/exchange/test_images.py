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
    import OpenImageIO as oiio
    a = np.random.default_rng(2).uniform(size=(100, 90, 3)).astype(np.float32)
    d1 = im.write_exr(None, a)
    d2 = im.write_exr(None, a)
    assert hashlib.sha256(d1).digest() == hashlib.sha256(d2).digest()
    (tmp_path / "x.exr").write_bytes(d1)
    inp = oiio.ImageInput.open(str(tmp_path / "x.exr"))
    spec = inp.spec()
    inp.close()
    assert spec.tile_width == 64 and spec.tile_height == 64
    assert spec.format == oiio.TypeDesc("half")
    assert spec.getattribute("compression") == "zip"
    assert spec.getattribute("DateTime") is None


def test_srgb_curve_reference_points_and_inverse():
    # IEC 61966-2-1: 0.0031308 -> 0.04045 (the toe), 0.5 -> 0.7353569, 0.18 -> 0.4613561
    lin = np.array([0.0, 0.0031308, 0.18, 0.5, 1.0], np.float32)
    enc = im.srgb_encode(lin)
    np.testing.assert_allclose(enc, [0.0, 0.04045, 0.4613561, 0.7353569, 1.0], atol=2e-5)
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    np.testing.assert_allclose(im.srgb_decode(im.srgb_encode(x)), x, atol=1e-5)
    lut = im.srgb_decode_lut(8)
    assert lut.shape == (256,) and lut[0] == 0 and abs(lut[255] - 1) < 1e-6
    assert np.all(np.diff(lut) > 0)


def test_bad_bytes_raise_input_error():
    with pytest.raises(InputError, match="broken.png"):
        im.decode_image(b"not an image", ".png", "broken.png")
    with pytest.raises(InputError, match="unsupported"):
        im.decode_image(b"", ".bmp")
