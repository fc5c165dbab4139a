"""PSNR and SSIM (capture_pipeline.imaging.metrics) against scikit-image's
``peak_signal_noise_ratio`` and ``structural_similarity`` (Gaussian window sigma 1.5,
population covariances, the same data range) on random and structured images, grey and
colour, whole and masked; plus closed-form answers."""

from __future__ import annotations

import numpy as np
import pytest
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from capture_pipeline.imaging.metrics import masked_psnr, masked_ssim, psnr, ssim_map


def _pairs():
    """(a, b, data_range): random noise images, and structured ones (ramps, a disc, bars)
    against a blurred, noisy, offset copy; grey and 3-channel; range 1 and 255."""
    rng = np.random.default_rng(0)
    H, W = 48, 61
    yy, xx = np.mgrid[0:H, 0:W] / 40.0
    disc = ((yy - 0.6) ** 2 + (xx - 0.7) ** 2 < 0.1).astype(float)
    bars = (np.sin(xx * 25) > 0).astype(float)
    s = np.stack([0.3 * xx + 0.2 * disc, 0.5 * bars + 0.1, 0.4 * yy * xx + 0.3 * disc], -1)
    s2 = np.clip(s * 0.95 + 0.02 + rng.normal(0, 0.03, s.shape), 0, 1)
    s2[10:20, 30:45] = s2[10:20, 30:45][:, ::-1]
    out = [(rng.random((H, W)), rng.random((H, W)), 1.0),
           (rng.random((H, W, 3)), rng.random((H, W, 3)), 1.0),
           (s, s2, 1.0), (s[..., 1], s2[..., 1], 1.0), (255 * s, 255 * s2, 255.0)]
    return out


def _skimage_map(a, b, data_range):
    """scikit-image's full SSIM map, averaged over channels as ssim_map does."""
    kw = dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=data_range,
              full=True)
    if a.ndim == 3:
        _, S = structural_similarity(a, b, channel_axis=2, **kw)
        return S.mean(axis=2)
    _, S = structural_similarity(a, b, **kw)
    return S


@pytest.mark.parametrize("case", range(5))
def test_ssim_map_equals_skimage(case):
    """ssim_map equals scikit-image's full SSIM map (float64 rounding), every pixel,
    borders included (both reflect them: OpenCV's BORDER_REFLECT is scipy's 'reflect');
    masked_ssim is that map's mean over the mask; scikit-image's scalar (its map's mean
    away from the 5-pixel border) is the map's mean there."""
    a, b, L = _pairs()[case]
    ours, ref = ssim_map(a, b, data_range=L), _skimage_map(a, b, L)
    assert ours.shape == a.shape[:2]
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    m = np.zeros(a.shape[:2], bool)
    m[5:-5, 5:-5] = True
    m[::7] = False
    assert masked_ssim(a, b, m, data_range=L) == pytest.approx(float(ref[m].mean()), abs=1e-9)
    inner = np.zeros_like(m)
    inner[5:-5, 5:-5] = True
    sk = structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                               data_range=L, channel_axis=2 if a.ndim == 3 else None)
    assert masked_ssim(a, b, inner, data_range=L) == pytest.approx(sk, abs=1e-9)


@pytest.mark.parametrize("case", range(5))
def test_psnr_equals_skimage(case):
    """psnr equals peak_signal_noise_ratio with the same data range; masked_psnr equals it
    on the masked pixels."""
    a, b, L = _pairs()[case]
    assert psnr(a, b, peak=L) == pytest.approx(peak_signal_noise_ratio(a, b, data_range=L), rel=1e-12)
    m = np.random.default_rng(case).random(a.shape[:2]) < 0.3
    ref = peak_signal_noise_ratio(a[m], b[m], data_range=L)
    assert masked_psnr(a, b, m, peak=L) == pytest.approx(ref, rel=1e-12)


def test_known_values():
    """A constant 0.01 error is 40 dB (peak 1), inside a mask as well; equal images have
    SSIM 1 and infinite PSNR; heavy noise lowers SSIM."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0.2, 0.8, (64, 64, 3))
    assert psnr(a, a + 0.01) == pytest.approx(40.0) and psnr(a, a) == float("inf")
    m = np.zeros((64, 64), bool)
    m[10:30, 10:30] = True
    assert masked_psnr(a, a + 0.01 * m[:, :, None], m) == pytest.approx(40.0)
    assert masked_ssim(a, a, m) == pytest.approx(1.0)
    assert ssim_map(a, a + rng.normal(0, 0.1, a.shape)).mean() < 0.9


def test_bad_shapes():
    """Mismatched images or masks raise ValueError naming what was expected."""
    with pytest.raises(ValueError, match=r"masked_psnr: shapes"):
        masked_psnr(np.zeros((4, 4, 3)), np.zeros((4, 5, 3)), np.ones((4, 4), bool))
    with pytest.raises(ValueError, match=r"masked_psnr: empty mask"):
        masked_psnr(np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4), bool))
    with pytest.raises(ValueError, match=r"ssim_map: expected two"):
        ssim_map(np.zeros((4, 4)), np.zeros((5, 4)))
    with pytest.raises(ValueError, match=r"masked_ssim: mask"):
        masked_ssim(np.zeros((16, 16)), np.zeros((16, 16)), np.ones((15, 16), bool))
