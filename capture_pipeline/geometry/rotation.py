"""Rotations and rigid fits shared by the camera model and the calibration.

Arrays: rotation matrices ``(3, 3)`` (or stacks ``(k, 3, 3)``) float64; rotation vectors
``(3,)`` (axis times angle, radians; stacks ``(k, 3)``); points ``(N, 3)`` mm.  Cameras
follow docs/ARCHITECTURE.md: world-to-camera ``x_cam = R x_world + t``, camera axes x
right, y down (image rows), z forward.

- :func:`rodrigues` / :func:`rotmat`: OpenCV's Rodrigues formula (``cv2.Rodrigues``), and
  :func:`rotmats` with its derivatives ``dR / dr`` (what bundle adjustment needs).
- :func:`rotation_mean`: the chordal L2 mean (projection of the sum onto SO(3); Hartley,
  Trumpf, Dai & Li, "Rotation averaging", IJCV 2013, sec. 5.3).
- :func:`fit_rotation`: the least-squares rotation between two point sets (Kabsch 1976;
  the SVD with the determinant correction).
- :func:`look_at`: the world-to-camera pose of a camera aimed at a point.
"""

from __future__ import annotations

import cv2
import numpy as np


def rodrigues(R: np.ndarray) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` -> rotation vector ``(3,)`` (``cv2.Rodrigues``)."""
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].ravel()


def rotmat(r: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` -> rotation matrix ``(3, 3)`` (``cv2.Rodrigues``)."""
    return cv2.Rodrigues(np.asarray(r, np.float64).reshape(3, 1))[0]


def rotmats(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices ``(k, 3, 3)`` of rotation vectors ``(k, 3)`` and their
    derivatives ``dR[k, j] = dR / dr_j`` ``(k, 3, 3, 3)`` (OpenCV's Rodrigues)."""
    r = np.asarray(r, np.float64)
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"rotmats: rotation vectors must have shape (k, 3), got {r.shape}")
    R = np.empty((len(r), 3, 3))
    dR = np.empty((len(r), 3, 3, 3))
    for i, v in enumerate(r):  # one cv2 call per rotation (cameras, board poses: not per point)
        Ri, Ji = cv2.Rodrigues(v.reshape(3, 1))
        R[i], dR[i] = Ri, Ji.reshape(3, 3, 3)
    return R, dR


def rotation_mean(Rs: list[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotations (projection of their sum onto SO(3))."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def fit_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation ``R (3, 3)`` minimising ``sum |b_i - R a_i|^2`` over ``a, b (N, 3)``
    (Kabsch; no translation: centre the points first for a rigid fit)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"fit_rotation: expected two (N, 3) point sets, got {a.shape} and {b.shape}")
    U, _, Vt = np.linalg.svd(b.T @ a)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0)
            ) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``(R (3, 3), t (3,))`` of a camera at ``center`` looking at ``target``.

    ``up`` is the world direction that appears up in the image: a point above the target
    (along ``up``) projects above the image centre (smaller y; image y is down).  Camera
    axes: z towards the target, x = z x up (right), y = z x x (down).  A camera looking
    along ``up`` takes world x for its x axis' reference instead.
    """
    c = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ c
