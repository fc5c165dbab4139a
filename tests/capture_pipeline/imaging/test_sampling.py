"""Image sampling (capture_pipeline.imaging.sampling): the remap-based, the plane gather and
the compiled per-element samplers, each against ``cv2.remap`` (INTER_LINEAR / INTER_CUBIC,
BORDER_REPLICATE).

OpenCV quantises the fractions of float maps to 1/32 pixel (INTER_TAB_SIZE): on positions
of that grid its weights are exact, so the exact-fraction samplers must agree with it to
float32 rounding there; elsewhere they differ by at most the 1/64-pixel position error
times the image's slope."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture_pipeline.imaging.sampling import bilinear3, cubic3, sample, sample_plane
from capture_pipeline.jit import njit

MODES = {False: cv2.INTER_LINEAR, True: cv2.INTER_CUBIC}


def _remap(img, px, cubic=False):
    """cv2.remap at ``px (N, 2)`` as one row of maps."""
    mx = np.ascontiguousarray(px[:, 0].astype(np.float32)[None])
    my = np.ascontiguousarray(px[:, 1].astype(np.float32)[None])
    out = cv2.remap(img, mx, my, MODES[cubic], borderMode=cv2.BORDER_REPLICATE)
    return out.reshape((len(px),) + img.shape[2:])


def _image(rng, H=37, W=53, C=3):
    """Smooth content plus noise (slopes up to ~1 per pixel)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    base = np.stack([np.sin(xx / 5 + c) * np.cos(yy / 7 - c) for c in range(C)], -1)
    return (0.5 + 0.3 * base + 0.2 * rng.random((H, W, C))).astype(np.float32)


def _positions(rng, H, W, n=20_000, grid=True):
    """Positions inside and up to 3 pixels outside the image; on the 1/32 grid if ``grid``."""
    p = rng.uniform([-3, -3], [W + 2, H + 2], (n, 2))
    return (np.round(p * 32) / 32 if grid else p).astype(np.float32)


@njit(cache=False)
def _run3(img, lut, px, cubic, out):
    for i in range(px.shape[0]):
        if cubic:
            r, g, b = cubic3(img, lut, px[i, 0], px[i, 1])
        else:
            r, g, b = bilinear3(img, lut, px[i, 0], px[i, 1])
        out[i, 0] = r
        out[i, 1] = g
        out[i, 2] = b


def _compiled(img, lut, px, cubic):
    out = np.empty((len(px), 3), np.float32)
    _run3(img, lut, px, cubic, out)
    return out


@pytest.mark.parametrize("cubic", [False, True])
def test_sample_is_cv2_remap_of_the_list(cubic):
    """sample equals cv2.remap at the same positions, for more samples than one map row
    (4096), colour and grey images; NaN positions sample pixel (0, 0); no samples, none."""
    rng = np.random.default_rng(0)
    img = _image(rng)
    px = _positions(rng, *img.shape[:2], n=10_000, grid=False)
    assert np.array_equal(sample(img, px, cubic), _remap(img, px, cubic))
    assert np.array_equal(sample(img[:, :, 1].copy(), px, cubic), _remap(img[:, :, 1].copy(), px, cubic))
    nan = sample(img, np.array([[np.nan, np.nan]], np.float32), cubic)
    assert np.array_equal(nan, _remap(img, np.zeros((1, 2), np.float32), cubic))
    assert sample(img, np.zeros((0, 2), np.float32)).shape == (0, 3)


def test_sample_is_bilinear_on_a_ramp():
    """Bilinear sampling of a linear ramp returns the ramp at fractional positions (pixel
    centres at integers, OpenCV convention) to OpenCV's 1/32-pixel quantisation."""
    H, W = 40, 50
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    img = np.stack([xx, yy, xx + 2 * yy], -1)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [W - 1, H - 1], (10000, 2)).astype(np.float32)
    out = sample(img, px)
    assert out.shape == (10000, 3) and out.dtype == np.float32
    assert np.abs(out[:, 0] - px[:, 0]).max() < 2e-2 and np.abs(out[:, 1] - px[:, 1]).max() < 2e-2


def test_sample_plane_half_and_float():
    """sample_plane: float32 planes are sample's (cv2.remap); half-float planes gather in
    float32 with exact fractions: equal to cv2.remap of the plane as float32 to float32
    rounding on the 1/32 grid, within the quantisation's slope bound off it."""
    rng = np.random.default_rng(1)
    p32 = _image(rng, C=1)[:, :, 0]
    p16 = p32.astype(np.float16)
    ref32 = p16.astype(np.float32)
    on = _positions(rng, *p32.shape)
    assert np.array_equal(sample_plane(p32, on), sample(p32, on))
    got = sample_plane(p16, on)
    assert got.dtype == np.float32 and got.shape == (len(on),)
    np.testing.assert_allclose(got, _remap(ref32, on), rtol=0, atol=2e-6)
    off = _positions(rng, *p32.shape, grid=False)
    slope = max(np.abs(np.diff(ref32, axis=0)).max(), np.abs(np.diff(ref32, axis=1)).max())
    assert np.abs(sample_plane(p16, off) - _remap(ref32, off)).max() <= 2 * slope / 64 + 1e-6
    with pytest.raises(ValueError, match=r"plane must be \(H, W\)"):
        sample_plane(np.zeros((4, 4, 3), np.float16), on)


@pytest.mark.parametrize("cubic", [False, True])
@pytest.mark.parametrize("dtype", [np.float32, np.uint8, np.uint16])
def test_compiled_samples_equal_cv2_remap(cubic, dtype):
    """bilinear3 / cubic3 (taps decoded through the table for integer images) equal
    cv2.remap of the decoded image (INTER_LINEAR / INTER_CUBIC, BORDER_REPLICATE) to
    float32 rounding on the 1/32 grid, inside and outside the image, and within the
    1/64-pixel quantisation's slope bound anywhere."""
    rng = np.random.default_rng(2)
    f = _image(rng)
    if dtype == np.float32:
        img, lut, lin = f, np.zeros(1, np.float32), f
    else:
        top = np.iinfo(dtype).max
        img = np.rint(f * top).astype(dtype)
        lut = (np.arange(top + 1) / top).astype(np.float32) ** 2  # any monotone decoding
        lin = lut[img]
    on = _positions(rng, *img.shape[:2])
    np.testing.assert_allclose(_compiled(img, lut, on, cubic), _remap(lin, on, cubic), rtol=0, atol=4e-6)
    off = _positions(rng, *img.shape[:2], grid=False)
    slope = max(np.abs(np.diff(lin, axis=0)).max(), np.abs(np.diff(lin, axis=1)).max())
    bound = (2.0 if not cubic else 4.0) * slope / 64 + 1e-5
    assert np.abs(_compiled(img, lut, off, cubic) - _remap(lin, off, cubic)).max() <= bound
