"""Calibration uncertainty in pixels (after mrcal's "projection uncertainty").

- :func:`projection_uncertainty`: a ``(gy, gx)`` map of the 1-sigma projection error
  (px, worst direction) of a camera over its image, propagating the covariance of its
  intrinsics (``(9, 9)``: fx, fy, cx, cy, k1, k2, p1, p2, k3; marginal of the bundle
  adjustment's ``sigma^2 (J^T J)^-1``) through the projection of points at depth
  ``depth_mm`` seen along each grid pixel's ray.
- :func:`projection_uncertainty_frames`: the same map as mrcal defines it, for a point
  fixed relative to the observed board poses (full covariance of the camera's
  intrinsics, extrinsics and every board pose); what the stage reports.  The
  intrinsics-only marginal counts principal-point shifts that a small camera rotation
  compensates: on the synthetic 24-camera rig (long lenses) it reads 0.9-2.6 px where
  this one reads 0.04-0.15 px (mrcal on the same detections: <= 0.03 px, rms-stdev).
- :func:`projection_difference_implied`: the same after fitting the rotation implied
  between the two solves' camera frames (mrcal's ``projection_diff``): what the stage's
  cross-validation reports.
- :func:`projection_difference`: how far two calibrations of the same camera put the
  same world point (unproject with A at ``depth_mm``, project with B), ``(gy, gx)`` px;
  used for cross-validation on two halves of the board poses.

Reference: D. Kogan, mrcal documentation, "Projection uncertainty" and "Cross-validation"
(https://mrcal.secretsauce.net/uncertainty.html).
"""

from __future__ import annotations

import cv2
import numpy as np

from capture_pipeline.geometry.camera import unproject
from capture_pipeline.geometry.rotation import fit_rotation


def grid_pixels(size: tuple[int, int], gx: int = 24, gy: int = 18) -> np.ndarray:
    """``(gy*gx, 2)`` pixel centres of a regular grid over a ``(W, H)`` image, row-major."""
    W, H = size
    u = (np.arange(gx) + 0.5) * W / gx - 0.5
    v = (np.arange(gy) + 0.5) * H / gy - 0.5
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu.ravel(), vv.ravel()], axis=1)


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


def projection_uncertainty_frames(ba, c: int, size: tuple[int, int], depth_mm: float,
                                  gx: int = 24, gy: int = 18) -> np.ndarray:
    """``(gy, gx)`` worst-direction 1-sigma projection uncertainty (px) of camera ``c`` as
    mrcal defines it: for a point seen along each grid pixel at ``depth_mm``, held fixed
    relative to the *board poses* (the physical objects the calibration observed), not
    relative to the arbitrary gauge.  Following mrcal's "Projection uncertainty" (the
    reference frame is the mean of the frames' transforms), the point is mapped into every
    board pose's frame with the solution, mapped back with the perturbed poses and
    averaged, ``p' = mean_i T_i'(T_i^-1 p)``, then projected by the perturbed camera; the
    full covariance ``sigma^2 (J^T W J)^-1`` of the camera's intrinsics, its extrinsics and
    every board pose is propagated through this (from its block form,
    :class:`calib.bundle.Covariance`).  A shift of the principal point that a
    small rotation of the camera compensates therefore does not count as uncertainty
    (the intrinsics-only marginal, :func:`projection_uncertainty`, does count it)."""
    L = ba.layout
    px = grid_pixels(size, gx, gy)
    K, d = ba.K[c], np.asarray(ba.dist[c], np.float64)
    R, t = ba.R[c], ba.t[c]
    Xc = unproject(px, K, d, depth_mm)                  # camera frame
    p = (Xc - t) @ R                                    # world (gauge) frame
    n = len(px)
    poses = sorted(L["pose"])
    cols, blocks = [], []
    # intrinsics (free subset) and the camera's own extrinsics
    rc = cv2.Rodrigues(np.asarray(R, np.float64))[0]
    _, J = cv2.projectPoints(p, rc, np.asarray(t, np.float64), K, d)
    J = J.reshape(n, 2, -1)
    free = np.where(L["free"])[0]
    cols.append(L["intr"][c] + np.arange(len(free)))
    blocks.append(J[:, :, 6 + free])
    if c in L["extr"]:
        cols.append(L["extr"][c] + np.arange(6))
        blocks.append(J[:, :, 0:6])
    # through the board poses: dq/dp' = dq/dX_cam R, p' = mean_i (R_i b_i + tau_i)
    _, Jc = cv2.projectPoints(Xc, np.zeros(3), np.zeros(3), K, d)
    dq_dp = np.einsum("nij,jk->nik", Jc.reshape(n, 2, -1)[:, :, 3:6], R)   # (n, 2, 3)
    N = len(poses)
    for q in poses:
        Rq, tq = ba.board[q]
        b = (p - tq) @ Rq                                # the point in board q's frame
        rq = cv2.Rodrigues(np.asarray(Rq, np.float64))[0]
        jac = cv2.Rodrigues(rq)[1].reshape(3, 3, 3)      # [j, row, col] = dR[row, col] / dr_j
        dRb = np.einsum("jrc,nc->nrj", jac, b) / N       # (n, 3, 3) d p' / d r_q
        cols.append(L["pose"][q] + np.arange(6))
        blocks.append(np.concatenate([np.einsum("nik,nkj->nij", dq_dp, dRb), dq_dp / N], axis=2))
    idx = np.concatenate(cols)
    Jq = np.concatenate(blocks, axis=2)                  # (n, 2, m)
    C = ba.cov.quadratic(Jq, idx)                        # J cov J^T per grid point
    a, bb, dd = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
    lam = 0.5 * (a + dd) + np.sqrt(np.maximum(0.25 * (a - dd) ** 2 + bb * bb, 0.0))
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


def projection_difference_implied(intrA: tuple, intrB: tuple, size: tuple[int, int], depth_mm: float,
                                  gx: int = 24, gy: int = 18) -> np.ndarray:
    """``(gy, gx)`` pixel difference between two calibrations' intrinsics ``(K, dist)`` of
    one camera after fitting the rotation implied between their camera frames, as mrcal's
    ``projection_diff`` does for cross-validation: neither solve's camera frame is
    physically pinned, so a principal-point shift that a small rotation undoes is no
    difference.  Rays of a grid of pixels under A and under B are aligned by the
    least-squares rotation (Kabsch), then A's points at ``depth_mm`` projected by B."""
    KA, dA = intrA
    KB, dB = intrB
    px = grid_pixels(size, gx, gy)
    Xa = unproject(px, KA, dA, depth_mm)
    Xb = unproject(px, KB, dB, depth_mm)
    a = Xa / np.linalg.norm(Xa, axis=1, keepdims=True)
    b = Xb / np.linalg.norm(Xb, axis=1, keepdims=True)
    R = fit_rotation(a, b)   # b ~ R a
    q, _ = cv2.projectPoints(Xa @ R.T, np.zeros(3), np.zeros(3), KB, np.asarray(dB, np.float64))
    return np.linalg.norm(q.reshape(-1, 2) - px, axis=1).reshape(gy, gx)
