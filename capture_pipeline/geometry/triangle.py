"""Barycentric coordinates of points in 2-D triangles (edge functions).

A triangle ``(a, b, c)`` in 2-D (pixels, or any other unit: the weights are
dimensionless) gives a point ``p`` the weights ``(l0, l1, l2)``, ``p = l0 a + l1 b + l2 c``
and ``l0 + l1 + l2 = 1``, from the edge functions of the triangle (Pineda, "A Parallel
Algorithm for Polygon Rasterization", SIGGRAPH 1988) written relative to the third corner:

``det = (b_y - c_y)(a_x - c_x) + (c_x - b_x)(a_y - c_y)`` (twice the signed area),
``l0 = k0 dx + k1 dy``, ``l1 = k2 dx + k3 dy``, ``l2 = 1 - l0 - l1`` with
``(dx, dy) = p - c`` and ``(k0, k1, k2, k3) = (b_y - c_y, c_x - b_x, c_y - a_y, a_x - c_x) / det``.

:func:`edge_terms` and :func:`weights` are the formula itself, written once for numpy
arrays and scalars alike: the rasteriser evaluates them on arrays
(:func:`edge_coefficients`, :func:`barycentric`), the compiled z-buffer
(:mod:`capture_pipeline.geometry.zbuffer`) compiles the same two functions per pixel, so
the two agree bit for bit.  Triangles with ``|det| <= 1e-12`` are degenerate: their
coefficients are NaN (nothing is inside them).
"""

from __future__ import annotations

import numpy as np

#: Triangles whose ``|det|`` (twice the area, in squared input units) is at most this
#: are degenerate.
MIN_DET = 1e-12


def edge_terms(ax, ay, bx, by, cx, cy):
    """``(det, n0, n1, n2, n3)`` of triangles with corners ``a, b, c`` (arrays or scalars):
    the coefficients are ``k_i = n_i / det`` (module docstring)."""
    det = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
    return det, by - cy, cx - bx, cy - ay, ax - cx


def weights(k0, k1, k2, k3, dx, dy):
    """Barycentric weights ``(l0, l1, l2)`` of the offsets ``(dx, dy)`` from the third
    corner, for coefficients ``k0..k3`` (arrays or scalars)."""
    l0 = k0 * dx + k1 * dy
    l1 = k2 * dx + k3 * dy
    return l0, l1, 1.0 - l0 - l1


def edge_coefficients(tri_xy: np.ndarray) -> np.ndarray:
    """Per-triangle ``(F, 6)`` float64 ``(k0, k1, k2, k3, c_x, c_y)`` of triangles
    ``tri_xy (F, 3, 2)``; NaN coefficients for degenerate triangles."""
    tri_xy = np.asarray(tri_xy, dtype=np.float64)
    if tri_xy.ndim != 3 or tri_xy.shape[1:] != (3, 2):
        raise ValueError(f"edge_coefficients: triangles must be (F, 3, 2), got {tri_xy.shape}")
    a, b, c = tri_xy[:, 0], tri_xy[:, 1], tri_xy[:, 2]
    det, n0, n1, n2, n3 = edge_terms(a[:, 0], a[:, 1], b[:, 0], b[:, 1], c[:, 0], c[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.abs(det) > MIN_DET, 1.0 / det, np.nan)
    return np.stack([n0 * inv, n1 * inv, n2 * inv, n3 * inv, c[:, 0], c[:, 1]], axis=1)


def barycentric(coef: np.ndarray, px: np.ndarray, py: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weights ``(l0, l1, l2)``, each ``(N,)``, of points ``(px, py)`` ``(N,)`` in the
    triangles whose :func:`edge_coefficients` rows are ``coef (N, 6)``."""
    return weights(coef[:, 0], coef[:, 1], coef[:, 2], coef[:, 3], px - coef[:, 4], py - coef[:, 5])


def barycentric_of(points: np.ndarray, tri_xy: np.ndarray) -> np.ndarray:
    """Weights ``(N, 2)`` float64 of the first two corners of ``points (N, 2)`` in
    triangles ``tri_xy (N, 3, 2)`` (one triangle per point); points outside give weights
    outside [0, 1] (extrapolation), degenerate triangles NaN."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or np.shape(tri_xy) != (len(points), 3, 2):
        raise ValueError(f"barycentric_of: expected points (N, 2) and triangles (N, 3, 2), got "
                         f"{points.shape} and {np.shape(tri_xy)}")
    l0, l1, _ = barycentric(edge_coefficients(tri_xy), points[:, 0], points[:, 1])
    return np.stack([l0, l1], axis=1)
