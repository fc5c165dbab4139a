"""Projecting texel positions into calibrated cameras, in float32 for large point sets.

Points ``(N, 3)`` float32 in world mm; pixels ``(N, 2)`` float32 in full-resolution image
coordinates (pixel centres at integers); depths ``(N,)`` float32 ``z_cam`` in mm.  The
camera model is :mod:`capture_pipeline.geometry.camera`'s (OpenCV pinhole + k1, k2, p1, p2, k3,
world-to-camera ``x_cam = R x + t``); this module evaluates the same formulas in float32
(about 1e-3 px from the float64 reference at 4096 px) because texel counts reach 10^7.

:class:`RigCamera` parses one camera of a ``rig.json`` (schema "rig", v1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from capture_pipeline.geometry.camera import camera_center
from capture_pipeline.errors import InputError


@dataclass(frozen=True)
class RigCamera:
    id: str
    K: np.ndarray          # (3, 3) float64
    dist: np.ndarray       # (5,) float64
    R: np.ndarray          # (3, 3) float64
    t: np.ndarray          # (3,) float64
    size: tuple[int, int]  # (W, H) pixels
    colour: np.ndarray     # (3, 4) linear camera RGB -> common linear RGB

    @property
    def center(self) -> np.ndarray:
        return camera_center(self.R, self.t)

    @property
    def focal(self) -> float:
        return float(np.sqrt(self.K[0, 0] * self.K[1, 1]))


def parse_rig(rig: dict, where: str = "rig.json") -> dict[str, RigCamera]:
    """``rig.json`` document -> ``{camera id: RigCamera}`` (checked shapes, one-line errors)."""
    cams = rig.get("cameras") if isinstance(rig, dict) else None
    if not isinstance(cams, dict) or not cams:
        raise InputError(f"{where}: expected a non-empty 'cameras' object")
    out = {}
    for cid, c in cams.items():
        try:
            K = np.asarray(c["K"], dtype=np.float64).reshape(3, 3)
            dist = np.zeros(5)
            d = np.asarray(c.get("dist", [0] * 5), dtype=np.float64).ravel()
            dist[: min(5, d.size)] = d[:5]
            R = np.asarray(c["R"], dtype=np.float64).reshape(3, 3)
            t = np.asarray(c["t"], dtype=np.float64).reshape(3)
            W, H = (int(v) for v in c["image_size"])
            M = c.get("colour_matrix")
            M = np.hstack([np.eye(3), np.zeros((3, 1))]) if M is None else \
                np.asarray(M, dtype=np.float64).reshape(3, 4)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"{where}: camera {cid}: bad or missing field ({exc}); expected "
                             "K 3x3, dist [5], R 3x3, t [3], image_size [W, H], colour_matrix 3x4"
                             ) from None
        out[cid] = RigCamera(cid, K, dist, R, t, (W, H), M)
    return out


def project(P: np.ndarray, cam: RigCamera) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` world points -> ``(N, 2)`` float32 distorted pixels and ``(N,)`` depths.

    Points at or behind the camera plane, and points whose normalised radius is beyond
    twice the image's half diagonal, get NaN pixels (their depth is still returned): the
    distortion polynomial is only fitted inside the image, and far outside it can fold
    points back into the frame (or overflow float32).
    """
    P = np.asarray(P, dtype=np.float32)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"project: points must have shape (N, 3), got {P.shape}")
    R = cam.R.astype(np.float32)
    t = cam.t.astype(np.float32)
    X, Y, Z = P[:, 0].copy(), P[:, 1].copy(), P[:, 2].copy()  # contiguous columns
    # (N, 3) @ (3, 3) is slow in numpy; three fused-by-hand rows are several times faster
    xc = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
    yc = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
    z = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(z > 0, np.float32(1.0) / z, np.float32(np.nan))
    x = xc * iz
    y = yc * iz
    W, H = cam.size
    r2_max = np.float32((W / cam.K[0, 0]) ** 2 + (H / cam.K[1, 1]) ** 2)  # (2 x half diagonal)^2
    with np.errstate(over="ignore", invalid="ignore"):
        r2 = x * x + y * y
        far = ~(r2 <= r2_max)  # NaN compares False: NaN stays NaN
    x[far] = np.nan
    y[far] = np.nan
    r2[far] = np.nan
    k1, k2, p1, p2, k3 = (np.float32(v) for v in cam.dist)
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy2 = 2 * x * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2
    K = cam.K.astype(np.float32)
    px = np.empty((len(P), 2), dtype=np.float32)
    px[:, 0] = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    px[:, 1] = K[1, 1] * yd + K[1, 2]
    return px, z


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` float32 (outward for CCW faces)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertex_normals: expected vertices (V, 3) and faces (F, 3), got "
                         f"{v.shape} and {f.shape}")
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return n.astype(np.float32)
