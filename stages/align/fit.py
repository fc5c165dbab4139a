"""Rigid (or similarity) fits of a mesh to a reference on weighted vertices, made robust.

Arrays: ``X``, ``Y`` ``(N, 3)`` float64 mm (corresponding vertices), ``w`` ``(N,)`` >= 0.
A transform ``(s, R, t)`` maps ``x -> s R x + t`` (``R`` a proper rotation, ``det = +1``).

- :func:`weighted_umeyama`: the least-squares ``argmin sum_i w_i |s R x_i + t - y_i|^2`` in
  closed form (Umeyama, "Least-squares estimation of transformation parameters between two
  point patterns", IEEE TPAMI 13(4), 1991, with weights; the rotation as Horn's / Kabsch's,
  the reflection excluded by the sign of ``det(U V^T)``); ``scale=False`` keeps ``s = 1``.
- :func:`robust_fit`: iteratively reweighted least squares with Huber's weights (Huber,
  "Robust estimation of a location parameter", Ann. Math. Statist. 1964):
  ``w_i = w0_i min(1, k / r_i)``, ``r_i = |s R x_i + t - y_i|``, ``k = c x`` the residuals'
  robust scale (1.4826 x their weighted median, floored at ``k_min``); a fixed number of
  iterations (or until the transform moves less than 1e-9 mm), so the result is
  deterministic.  An opening jaw moves the few stable vertices it reaches by more than the
  rest, which then count linearly instead of quadratically and cannot tilt the head.
- :func:`stable_weights`: per template vertex, how little the template's expression
  blendshapes move it (module of the stage; docs/align.md).
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.schemas.template import Template


def weighted_umeyama(X: np.ndarray, Y: np.ndarray, w: np.ndarray, scale: bool = False
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R (3, 3), t (3,))`` minimising ``sum w |s R x + t - y|^2`` (module doc)."""
    w = np.asarray(w, np.float64)
    W = w.sum()
    if not W > 0:
        raise ValueError("weighted_umeyama: weights sum to 0")
    mx = (w[:, None] * X).sum(axis=0) / W
    my = (w[:, None] * Y).sum(axis=0) / W
    Xc, Yc = X - mx, Y - my
    C = (Yc * w[:, None]).T @ Xc / W
    U, D, Vt = np.linalg.svd(C)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = 1.0
    if scale:
        var = (w * (Xc ** 2).sum(axis=1)).sum() / W
        s = float((D * S).sum() / var)
    t = my - s * R @ mx
    return s, R, t


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x, kind="stable")
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def robust_fit(X: np.ndarray, Y: np.ndarray, w0: np.ndarray, scale: bool, c: float, k_min: float,
               iterations: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Huber IRLS around :func:`weighted_umeyama` (module doc): ``(s, R, t, weights)``."""
    w = np.asarray(w0, np.float64)
    s, R, t = weighted_umeyama(X, Y, w, scale)
    for _ in range(iterations):
        r = np.linalg.norm(s * X @ R.T + t - Y, axis=1)
        k = max(k_min, c * 1.4826 * _weighted_median(r, w0))
        w = w0 * np.minimum(1.0, k / np.maximum(r, 1e-12))
        s2, R2, t2 = weighted_umeyama(X, Y, w, scale)
        # largest motion of a point 100 mm from the origin
        move = abs(s2 - s) * 100 + np.abs(R2 - R).max() * 100 + np.abs(t2 - t).max()
        s, R, t = s2, R2, t2
        if move < 1e-9:
            break
    return s, R, t, w


def stable_weights(t: Template, sigma_mm: float, below_chin: bool) -> np.ndarray:
    """``(V,)`` float64 in [0, 1]: ``exp(-0.5 (m / sigma_mm)^2)`` with ``m`` the largest
    displacement any expression (and blink) blendshape of the template gives the vertex, on
    the tracked surface only; ``below_chin`` False drops the vertices below the chin
    landmark (68-point 8), the neck, which turns against the skull in a real head."""
    deltas = [np.linalg.norm(d, axis=1) for d in t.blink.values()]
    if t.expression_deltas is not None:
        deltas.append(np.linalg.norm(t.expression_deltas, axis=2).max(axis=0))
    m = np.max(np.stack(deltas), axis=0).astype(np.float64)
    w = np.exp(-0.5 * (m / sigma_mm) ** 2) * t.tracked_mask
    if not below_chin:
        w = w * (t.vertices[:, 1] >= t.vertices[t.landmarks68[8], 1])
    w[w < 1e-3] = 0.0
    return w
