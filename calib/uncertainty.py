"""Calibration uncertainty in pixels (after mrcal's "projection uncertainty").

- :func:`projection_uncertainty`: a ``(gy, gx)`` map of the 1-sigma projection error
  (px, worst direction) of a camera over its image, propagating the covariance of its
  intrinsics (``(9, 9)``: fx, fy, cx, cy, k1, k2, p1, p2, k3; marginal of the bundle
  adjustment's ``sigma^2 (J^T J)^-1``) through the projection of points at depth
  ``depth_mm`` seen along each grid pixel's ray.
- :func:`projection_difference`: how far two calibrations of the same camera put the
  same world point (unproject with A at ``depth_mm``, project with B), ``(gy, gx)`` px;
  used for cross-validation on two halves of the board poses.

Reference: D. Kogan, mrcal documentation, "Projection uncertainty" and "Cross-validation"
(https://mrcal.secretsauce.net/uncertainty.html).
"""

from __future__ import annotations

import cv2
import numpy as np


def grid_pixels(size: tuple[int, int], gx: int = 24, gy: int = 18) -> np.ndarray:
    """``(gy*gx, 2)`` pixel centres of a regular grid over a ``(W, H)`` image, row-major."""
    W, H = size
    u = (np.arange(gx) + 0.5) * W / gx - 0.5
    v = (np.arange(gy) + 0.5) * H / gy - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


def unproject(px: np.ndarray, K: np.ndarray, dist: np.ndarray, depth_mm: float) -> np.ndarray:
    """``(N, 2)`` pixels -> ``(N, 3)`` camera-frame points at ``z = depth_mm``."""
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    xn = cv2.undistortPoints(px.reshape(-1, 1, 2).astype(np.float64), K, np.asarray(dist, np.float64),
                             criteria=crit).reshape(-1, 2)
    return np.c_[xn, np.ones(len(xn))] * depth_mm


def projection_uncertainty(K: np.ndarray, dist: np.ndarray, cov_intr: np.ndarray, size: tuple[int, int],
                           depth_mm: float, gx: int = 24, gy: int = 18) -> np.ndarray:
    """``(gy, gx)`` worst-direction 1-sigma projection uncertainty in pixels."""
    px = grid_pixels(size, gx, gy)
    X = unproject(px, K, dist, depth_mm)
    _, J = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.asarray(dist, np.float64))
    Ji = J[:, 6:15].reshape(-1, 2, 9)
    C = np.einsum("nik,kl,njl->nij", Ji, cov_intr, Ji)
    # Largest eigenvalue of each symmetric 2x2.
    a, b, d = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
    lam = 0.5 * (a + d) + np.sqrt(np.maximum(0.25 * (a - d) ** 2 + b * b, 0.0))
    return np.sqrt(np.maximum(lam, 0.0)).reshape(gy, gx)


def projection_difference(camA: tuple, camB: tuple, size: tuple[int, int], depth_mm: float,
                          gx: int = 24, gy: int = 18) -> np.ndarray:
    """``(gy, gx)`` pixel distance between camera A's grid pixels and where camera B
    projects the world points A sees there (``cam = (K, dist, R, t)``, world-to-camera)."""
    KA, dA, RA, tA = camA
    KB, dB, RB, tB = camB
    px = grid_pixels(size, gx, gy)
    Xc = unproject(px, KA, dA, depth_mm)
    Xw = (Xc - tA) @ RA  # R^T (x - t), row form
    rv = cv2.Rodrigues(np.asarray(RB, np.float64))[0]
    q, _ = cv2.projectPoints(Xw, rv, np.asarray(tB, np.float64), KB, np.asarray(dB, np.float64))
    return np.linalg.norm(q.reshape(-1, 2) - px, axis=1).reshape(gy, gx)
