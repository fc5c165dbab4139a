"""Gaussian pyramid levels (capture_pipeline.imaging.pyramid) against a numpy 5-tap binomial
blur + decimation, the level's position convention, and nearest-known filling
(capture_pipeline.imaging.fill)."""

from __future__ import annotations

import numpy as np

from capture_pipeline.imaging.fill import fill_nearest
from capture_pipeline.imaging.pyramid import lowpass_pyramid
from capture_pipeline.imaging.sampling import sample


def _reduce(img):
    """One level in numpy: [1 4 6 4 1] / 16 separably, borders reflected without repeating
    the edge pixel (numpy 'reflect' = OpenCV's BORDER_REFLECT_101), even pixels kept."""
    k = np.array([1, 4, 6, 4, 1], np.float64) / 16
    p = np.pad(img.astype(np.float64), ((2, 2), (2, 2), (0, 0)), mode="reflect")
    rows = sum(k[i] * p[i:i + p.shape[0] - 4] for i in range(5))
    both = sum(k[i] * rows[:, i:i + rows.shape[1] - 4] for i in range(5))
    return both[::2, ::2]


def test_levels_equal_the_binomial_reduction():
    """Each level is the 5-tap binomial blur of the previous one, decimated to its even
    pixels (float32 rounding), odd sizes rounding up; level 0 is the image itself."""
    rng = np.random.default_rng(0)
    img = rng.random((45, 62, 3)).astype(np.float32)
    assert lowpass_pyramid(img, 0) is img
    ref = img
    for level in (1, 2, 3):
        ref = _reduce(ref)
        got = lowpass_pyramid(img, level)
        assert got.shape == ref.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, ref, rtol=0, atol=2e-6)


def test_level_positions():
    """A level-2 pyramid of a ramp sampled at px / 4 returns the ramp (level pixel i is
    centred on full-resolution pixel 4 i)."""
    yy, xx = np.mgrid[0:64, 0:64].astype(np.float32)
    lo = lowpass_pyramid(np.stack([xx, yy, xx], -1), 2)
    assert lo.shape == (16, 16, 3)
    px = np.array([[20.0, 30.0], [33.5, 21.25]], np.float32)
    assert np.abs(sample(lo, px / 4)[:, :2] - px).max() < 0.05


def test_fill_nearest_copies_the_nearest_known_pixel():
    """Unknown pixels take their nearest known pixel's value; all or nothing known: as is."""
    vals = np.zeros((4, 4, 1), np.float32)
    known = np.zeros((4, 4), bool)
    vals[0, 0], vals[3, 3] = 1, 2
    known[0, 0] = known[3, 3] = True
    f = fill_nearest(vals, known)[:, :, 0]
    assert f[0, 1] == 1 and f[3, 2] == 2 and f[1, 1] == 1 and f[2, 3] == 2
    assert fill_nearest(vals, np.ones((4, 4), bool)) is vals
    assert fill_nearest(vals, np.zeros((4, 4), bool)) is vals
