"""The camera model every stage calls: OpenCV pinhole + (k1, k2, p1, p2, k3) distortion.

Conventions (see docs/ARCHITECTURE.md): world units millimetres; extrinsics are
world-to-camera, ``x_cam = R @ x_world + t``; camera axes x right, y down, z forward;
pixel centres at integer coordinates (OpenCV).  Arrays: points ``(N, 3)``, pixels
``(N, 2)``, depths ``(N,)`` = ``z_cam`` mm, ``K`` ``(3, 3)`` px, ``dist`` ``(5,)``
(``(4,)`` is taken as k3 = 0), ``R`` ``(3, 3)``, ``t`` ``(3,)`` mm, image ``size`` ``(W, H)``.

The model (OpenCV, "Camera Calibration and 3D Reconstruction", ``cv2.projectPoints``;
Brown-Conrady radial k1, k2, k3 + tangential p1, p2): ``x = X_c / Z_c``, ``y = Y_c / Z_c``,
``r^2 = x^2 + y^2``,

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + s y_d + cx,  v = fy y_d + cy

The distortion is written once, :func:`distort_xy`, for scalars or arrays of any float
type (no typed literals: ``2 x`` is ``x + x``, the 1 is the caller's ``one``), and compiled
as :data:`distort_xy_jit` for kernels that inline it per element
(stages/texture/kernels.py).  On top of it:

- :func:`project`: float64, NaN pixels behind the camera; optionally the Jacobians of
  the pixels w.r.t. the point, the extrinsics (rotation vector, t) and the intrinsics
  (fx, fy, cx, cy, k1, k2, p1, p2, k3), in ``cv2.projectPoints``' order;
  :func:`pinhole_pixels` is the camera-frame core with its Jacobians that bundle
  adjustment (calib/bundle.py) chains with its own pose derivatives;
- :func:`project32`: float32 for 10^7 texel positions (about 1e-3 px from the float64
  path at 4096 px), NaN beyond twice the image's half diagonal, where the polynomial
  was never fitted and can fold points back into the frame or overflow float32;
- :func:`undistort`, :func:`pixel_rays`, :func:`unproject`: the inverse direction;
- :func:`world_to_camera`, :func:`camera_center`, :func:`scale_intrinsics`;
  rotations (Rodrigues, look_at) are in :mod:`capture_pipeline.geometry.rotation`.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from capture_pipeline.geometry.rotation import rodrigues, rotmats

# ---------------------------------------------------------------- the formula


def distort_xy(x, y, k1, k2, p1, p2, k3, one=1):
    """OpenCV distortion of normalised coordinates ``x, y`` (scalars or equal-shape
    arrays, any float type): ``(x_d, y_d, r^2, radial)``, the radial factor being
    ``1 + k1 r^2 + k2 r^4 + k3 r^6``.  ``one`` is 1 in the coordinates' type (a plain 1
    for numpy, whose Python scalars take the array's type; ``np.float32(1)`` inside a
    float32 kernel, where numba would otherwise widen to float64).  Doubling is written
    ``x + x`` for the same reason; it is exact, so ``(x + x) * y`` is bit-equal to
    ``2 * (x * y)``."""
    r2 = x * x + y * y
    radial = one + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy2 = (x + x) * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + (x + x) * x)
    yd = y * radial + p1 * (r2 + (y + y) * y) + p2 * xy2
    return xd, yd, r2, radial


def __getattr__(name: str):
    """``distort_xy_jit``: :func:`distort_xy` compiled for per-element use inside numba
    kernels (inlined), made on first use so that importing the camera model (every stage,
    the CLI's no-op rerun) does not import numba.  Numba's on-disk cache of a kernel that
    inlines it is keyed on the kernel's own file: after editing :func:`distort_xy`, clear
    the ``__pycache__/*.nbi`` of its callers."""
    if name == "distort_xy_jit":
        from capture_pipeline.jit import njit

        globals()[name] = njit(cache=True, inline="always")(distort_xy)
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# ---------------------------------------------------------------- checks


def _check(name: str, a: np.ndarray, shape: tuple, dtype=np.float64) -> np.ndarray:
    a = np.asarray(a, dtype=dtype)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    return a


def _dist5(dist: np.ndarray) -> np.ndarray:
    """``(k1, k2, p1, p2, k3)`` float64 from 4 or 5 OpenCV coefficients (more only when
    the extra ones are 0: this model has no k4..k6, s1..s4, tau)."""
    dd = np.asarray(dist, dtype=np.float64).ravel()
    if dd.size < 4 or np.any(dd[5:] != 0):
        raise ValueError(f"dist: expected (k1, k2, p1, p2[, k3]), got {dd.size} coefficients"
                         + (" with nonzero terms beyond k3" if dd.size > 5 else ""))
    d = np.zeros(5)
    d[: min(5, dd.size)] = dd[:5]
    return d


# ---------------------------------------------------------------- frames


def world_to_camera(X: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(N, 3)`` world points -> ``(N, 3)`` camera-frame points."""
    X = _check("X", X, (None, 3))
    return X @ _check("R", R, (3, 3)).T + _check("t", t, (3,))


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates, ``C = -R^T t``."""
    return -_check("R", R, (3, 3)).T @ _check("t", t, (3,))


def scale_intrinsics(K: np.ndarray, s: float) -> np.ndarray:
    """Intrinsics of the same lens on an image resized by ``s`` (pixel-centre convention)."""
    K = _check("K", K, (3, 3)).copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return K


# ---------------------------------------------------------------- float64 projection


def distort(xn: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV distortion to ``(N, 2)`` normalised image coordinates."""
    xn = _check("xn", xn, (None, 2))
    xd, yd, _, _ = distort_xy(xn[:, 0], xn[:, 1], *_dist5(dist))
    return np.stack([xd, yd], axis=1)


class Jacobians(NamedTuple):
    """Derivatives of projected pixels ``(N, 2, k)``: w.r.t. the world point (k = 3), the
    extrinsics ``(rvec, t)`` (k = 6) and the intrinsics ``(fx, fy, cx, cy, k1, k2, p1, p2,
    k3)`` (k = 9); ``cv2.projectPoints``' jacobian is ``[extrinsics, intrinsics]``."""

    point: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray


def pinhole_pixels(a, b, intr, iz=None):
    """The camera-frame core of :func:`project`, elementwise over broadcastable arrays:
    normalised coordinates ``a = X_c / Z_c``, ``b = Y_c / Z_c`` and intrinsics ``intr`` =
    ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` (no skew) -> pixels ``(u, v)``.

    With ``iz = 1 / Z_c`` also the derivatives: ``J_intr``, nine ``(du, dv)`` pairs (one
    per intrinsic, in ``intr``'s order; 0 and 1 are plain numbers), and ``G``, the 2 x 3
    nested tuple ``G[i][k] = d(u, v)_i / dX_c[k]``; returns ``(u, v, J_intr, G)``."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3 = intr
    xd, yd, r2, rad = distort_xy(a, b, k1, k2, p1, p2, k3)
    u = fx * xd + cx
    v = fy * yd + cy
    if iz is None:
        return u, v
    aa, bb, ab = a * a, b * b, a * b
    r4 = r2 * r2
    J_intr = ((xd, 0), (0, yd), (1, 0), (0, 1), (fx * a * r2, fy * b * r2),
              (fx * a * r4, fy * b * r4), (fx * 2 * ab, fy * (r2 + 2 * bb)),
              (fx * (r2 + 2 * aa), fy * 2 * ab), (fx * a * r4 * r2, fy * b * r4 * r2))
    # through the normalised, distorted coordinates: d x_d / d(a, b), d y_d / d(a, b)
    drad = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    dxa = fx * (rad + 2 * aa * drad + 2 * p1 * b + 6 * p2 * a) * iz
    dxb = (2 * ab * drad + 2 * p1 * a + 2 * p2 * b) * iz
    dyb = fy * (rad + 2 * bb * drad + 6 * p1 * b + 2 * p2 * a) * iz
    G = ((dxa, fx * dxb, -(dxa * a + fx * dxb * b)), (fy * dxb, dyb, -(fy * dxb * a + dyb * b)))
    return u, v, J_intr, G


def project(X: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray,
            jacobians: bool = False):
    """Project ``(N, 3)`` world points; returns ``(N, 2)`` pixels and ``(N,)`` depths (z_cam),
    and with ``jacobians`` a third value, :class:`Jacobians` (no skew allowed then).

    Points behind the camera get NaN pixels (and NaN derivatives).
    """
    K = _check("K", K, (3, 3))
    d = _dist5(dist)
    Xc = world_to_camera(X, R, t)
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = Xc[:, :2] / z[:, None]
    xn[z <= 0] = np.nan
    xd = distort(xn, d)
    uv = xd @ K[:2, :2].T + K[:2, 2]
    if not jacobians:
        return uv, z
    if K[0, 1] != 0:
        raise ValueError("project: Jacobians assume a K without skew (K[0, 1] == 0)")
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(z > 0, 1.0 / z, np.nan)
    intr = (K[0, 0], K[1, 1], K[0, 2], K[1, 2], *d)
    _, _, J_intr, G = pinhole_pixels(Xc[:, 0] * iz, Xc[:, 1] * iz, intr, iz)
    n = len(Xc)
    Gm = np.stack([np.stack(np.broadcast_arrays(*row), axis=1) for row in G], axis=1)    # (N, 2, 3)
    Ji = np.stack([np.stack([np.broadcast_to(np.asarray(c, np.float64), (n,)) for c in pair], axis=1)
                   for pair in J_intr], axis=2)                                           # (N, 2, 9)
    Rm = _check("R", R, (3, 3))
    _, dR = rotmats(rodrigues(Rm)[None])                                                  # (1, 3, 3, 3)
    Xw = _check("X", X, (None, 3))
    dXc_dr = np.einsum("jkl,nl->nkj", dR[0], Xw)                                          # (N, 3, 3)
    Jr = np.einsum("nik,nkj->nij", Gm, dXc_dr)
    return uv, z, Jacobians(Gm @ Rm, np.concatenate([Jr, Gm], axis=2), Ji)


# ---------------------------------------------------------------- float32 projection


def project32(P: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray,
              size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` world points -> ``(N, 2)`` float32 distorted pixels and ``(N,)`` float32
    depths, for images of ``size = (W, H)``.

    Points at or behind the camera plane, and points whose normalised radius is beyond
    twice the image's half diagonal, get NaN pixels (their depth is still returned): the
    distortion polynomial is only fitted inside the image, and far outside it can fold
    points back into the frame (or overflow float32).
    """
    P = np.asarray(P, dtype=np.float32)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"project32: points must have shape (N, 3), got {P.shape}")
    K = _check("K", K, (3, 3))
    d = _dist5(dist)
    R = _check("R", R, (3, 3)).astype(np.float32)
    t = _check("t", t, (3,)).astype(np.float32)
    X, Y, Z = P[:, 0].copy(), P[:, 1].copy(), P[:, 2].copy()  # contiguous columns
    # (N, 3) @ (3, 3) is slow in numpy; three fused-by-hand rows are several times faster
    xc = R[0, 0] * X + R[0, 1] * Y + R[0, 2] * Z + t[0]
    yc = R[1, 0] * X + R[1, 1] * Y + R[1, 2] * Z + t[1]
    z = R[2, 0] * X + R[2, 1] * Y + R[2, 2] * Z + t[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = np.where(z > 0, np.float32(1.0) / z, np.float32(np.nan))
    x = xc * iz
    y = yc * iz
    W, H = size
    r2_max = np.float32((W / K[0, 0]) ** 2 + (H / K[1, 1]) ** 2)  # (2 x half diagonal)^2
    with np.errstate(over="ignore", invalid="ignore"):
        far = ~(x * x + y * y <= r2_max)  # NaN compares False: NaN stays NaN
        x[far] = np.nan
        y[far] = np.nan
        xd, yd, _, _ = distort_xy(x, y, *(np.float32(v) for v in d))
    K = K.astype(np.float32)
    px = np.empty((len(P), 2), dtype=np.float32)
    px[:, 0] = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    px[:, 1] = K[1, 1] * yd + K[1, 2]
    return px, z


# ---------------------------------------------------------------- inverse


def undistort(xd: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort` by fixed-point iteration (as ``cv2.undistortPoints``)."""
    xd = _check("xd", xd, (None, 2))
    d = _dist5(dist)
    xn = xd.copy()
    for _ in range(iterations):
        err = distort(xn, d) - xd
        xn = xn - err
    return xn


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


def unproject(px: np.ndarray, K: np.ndarray, dist: np.ndarray, depth_mm: float) -> np.ndarray:
    """``(N, 2)`` pixels -> ``(N, 3)`` camera-frame points at ``z = depth_mm`` (the lens
    inverted by ``cv2.undistortPoints`` to convergence, 50 iterations or 1e-12)."""
    px = _check("px", px, (None, 2))
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    xn = cv2.undistortPoints(px.reshape(-1, 1, 2), _check("K", K, (3, 3)), _dist5(dist),
                             criteria=crit).reshape(-1, 2)
    return np.c_[xn, np.ones(len(xn))] * depth_mm
