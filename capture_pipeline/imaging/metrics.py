"""Image quality metrics: PSNR and SSIM, whole-image or over a mask.

Images are ``(H, W)`` or ``(H, W, C)`` arrays of one shape, compared in float64; masks
``(H, W)`` bool.  ``peak`` / ``data_range`` is the value range (1 for linear [0, 1]).

* PSNR (dB): ``10 log10(peak^2 / MSE)``, ``inf`` for equal images.
* SSIM: Wang, Bovik, Sheikh & Simoncelli, "Image quality assessment: from error
  visibility to structural similarity", IEEE TIP 2004, with their Gaussian window
  (sigma 1.5, 11 x 11 taps, borders reflected), population (co)variances,
  ``C1 = (0.01 L)^2`` and ``C2 = (0.03 L)^2``; per channel, then averaged over channels.
  This is ``skimage.metrics.structural_similarity(gaussian_weights=True, sigma=1.5,
  use_sample_covariance=False, data_range=L)``'s map (tests/capture_pipeline/imaging/test_metrics.py).
"""

from __future__ import annotations

import cv2
import numpy as np


def psnr(a: np.ndarray, b: np.ndarray, peak: float = 1.0) -> float:
    """PSNR (dB) of two arrays of one shape over all their elements."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray, peak: float = 1.0) -> float:
    """PSNR (dB) of ``(H, W[, C])`` images over the pixels where ``mask (H, W)`` is True."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    mask = np.asarray(mask, bool)
    if a.shape != b.shape or a.shape[:2] != mask.shape:
        raise ValueError(f"masked_psnr: shapes {a.shape}, {b.shape} and mask {mask.shape} differ")
    if not mask.any():
        raise ValueError("masked_psnr: empty mask")
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)


def ssim_map(a: np.ndarray, b: np.ndarray, data_range: float = 1.0, sigma: float = 1.5
             ) -> np.ndarray:
    """Per-pixel SSIM ``(H, W)`` float64 (mean over channels) of ``(H, W[, C])`` images."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim not in (2, 3):
        raise ValueError(f"ssim_map: expected two (H, W[, C]) images of one shape, got {a.shape}, {b.shape}")

    def blur(x):
        return cv2.GaussianBlur(x, (11, 11), sigma, borderType=cv2.BORDER_REFLECT)

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    ma, mb = blur(a), blur(b)
    va = blur(a * a) - ma * ma
    vb = blur(b * b) - mb * mb
    cov = blur(a * b) - ma * mb
    s = ((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2))
    return s.mean(axis=2) if s.ndim == 3 else s


def masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray, data_range: float = 1.0) -> float:
    """Mean SSIM over the pixels where ``mask`` is True (windows centred there; the
    images should be defined, e.g. gutter-filled, a few pixels around the mask)."""
    mask = np.asarray(mask, bool)
    s = ssim_map(a, b, data_range)
    if s.shape != mask.shape or not mask.any():
        raise ValueError(f"masked_ssim: mask {mask.shape} must be a non-empty (H, W) of the images")
    return float(s[mask].mean())
