"""Camera model shared by every stage: OpenCV pinhole + (k1, k2, p1, p2, k3) distortion.

Conventions (see docs/ARCHITECTURE.md): world units millimetres; extrinsics are
world-to-camera, ``x_cam = R @ x_world + t``; camera axes x right, y down, z forward;
pixel centres at integer coordinates (OpenCV).  Arrays: points ``(N, 3)`` float64,
pixels ``(N, 2)``, ``K`` ``(3, 3)``, ``dist`` ``(5,)``, ``R`` ``(3, 3)``, ``t`` ``(3,)``.

Reference: OpenCV "Camera Calibration and 3D Reconstruction", the distortion model of
``cv2.projectPoints`` (Brown-Conrady radial k1, k2, k3 + tangential p1, p2).
"""

from __future__ import annotations

import numpy as np


def _check(name: str, a: np.ndarray, shape: tuple) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    return a


def world_to_camera(X: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(N, 3)`` world points -> ``(N, 3)`` camera-frame points."""
    X = _check("X", X, (None, 3))
    return X @ _check("R", R, (3, 3)).T + _check("t", t, (3,))


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates, ``C = -R^T t``."""
    return -_check("R", R, (3, 3)).T @ _check("t", t, (3,))


def distort(xn: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV distortion to ``(N, 2)`` normalised image coordinates."""
    xn = _check("xn", xn, (None, 2))
    d = np.zeros(5)
    dd = np.asarray(dist, dtype=np.float64).ravel()
    d[: min(5, dd.size)] = dd[:5]
    k1, k2, p1, p2, k3 = d
    x, y = xn[:, 0], xn[:, 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistort(xd: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort` by fixed-point iteration (as ``cv2.undistortPoints``)."""
    xd = _check("xd", xd, (None, 2))
    xn = xd.copy()
    for _ in range(iterations):
        err = distort(xn, dist) - xd
        xn = xn - err
    return xn


def project(X: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Project ``(N, 3)`` world points; returns ``(N, 2)`` pixels and ``(N,)`` depths (z_cam).

    Points behind the camera get NaN pixels.
    """
    K = _check("K", K, (3, 3))
    Xc = world_to_camera(X, R, t)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = Xc[:, :2] / z[:, None]
    xn[z <= 0] = np.nan
    xd = distort(xn, dist)
    uv = xd @ K[:2, :2].T + K[:2, 2]
    return uv, z


def pixel_rays(uv: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Back-project ``(N, 2)`` pixels to world rays: ``(origin (3,), unit directions (N, 3))``."""
    K = _check("K", K, (3, 3))
    uv = _check("uv", uv, (None, 2))
    xd = (uv - K[:2, 2]) @ np.linalg.inv(K[:2, :2]).T
    xn = undistort(xd, dist)
    d_cam = np.concatenate([xn, np.ones((len(xn), 1))], axis=1)
    d_world = d_cam @ _check("R", R, (3, 3))
    d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
    return camera_center(R, t), d_world


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0)
            ) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R, t)`` of a camera at ``center`` looking at ``target``.

    ``up`` is the world direction that should appear up in the image (image y is down).
    """
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, -np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ c


def scale_intrinsics(K: np.ndarray, s: float) -> np.ndarray:
    """Intrinsics of the same lens on an image resized by ``s`` (pixel-centre convention)."""
    K = _check("K", K, (3, 3)).copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return K
