"""Optical-flow initialiser of the track stage's per-frame refinement (issue 12): the
tracked vertices' motion from frame ``f - 1`` to ``f``, triangulated from the views'
dense optical flow, as the start of :func:`stages.track.photometric.refine`.

**Flow**: OpenCV's DIS (T. Kroeger et al., "Fast Optical Flow using Dense Inverse Search",
ECCV 2016), preset ``fast`` (issue 12 measured 31 ms per 1024x750 pair and 0.065 mm median
error against the true vertex motion; Farneback was slower and worse), on the 8-bit sRGB
luma of the linear images.

**Triangulation**: a vertex ``x`` seen by camera ``c`` at pixel ``p_c`` moves by ``dx`` with
``p_c(x + dx) - p_c(x) ~ J_c dx`` (``J_c`` the 2x3 point Jacobian of the camera model,
:func:`capture_pipeline.geometry.camera.pinhole_pixels` through the refinement's
projector), so the views' flows ``u_c`` at ``p_c`` give the linear least squares

    min_dx  sum_v sum_c w_cv |J_cv dx_v - u_cv|^2  +  dx^T (K (x) I3) dx

with the visibility weights ``w`` of the refinement and its cotangent-Laplacian smoothness
``K`` (weight ``rigidity``), which carries the motion to vertices seen by fewer than two
views; solved by the refinement's preconditioned conjugate gradients.  Loops run over
cameras only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from capture_pipeline.imaging.colour import to_srgb8
from capture_pipeline.imaging.sampling import sample
from stages.track import photometric as ph


def _luma8(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(to_srgb8(img), cv2.COLOR_RGB2GRAY)


def dis_flow(prev_img: np.ndarray, next_img: np.ndarray) -> np.ndarray:
    """Dense flow ``(H, W, 2) float32`` (pixels, ``x, y``) from ``prev_img`` to ``next_img``
    (``(H, W, 3)`` linear float RGB): a pixel ``p`` of the first is at ``p + flow[p]`` in the second."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_FAST)
    return dis.calc(_luma8(prev_img), _luma8(next_img), None)


def flow_displacements(full_prev: np.ndarray, faces: np.ndarray, tracked: np.ndarray, cameras: Sequence,
                       prev_images: Sequence[np.ndarray], next_images: Sequence[np.ndarray],
                       rigidity: float = 1e-2, config: ph.PhotometricConfig = ph.PhotometricConfig(),
                       cg_iterations: int = 60) -> np.ndarray:
    """Displacements ``(T, 3)`` mm of the tracked vertices of ``full_prev (V, 3)`` from the
    previous frame's images to the next's (module docstring)."""
    tracked = np.asarray(tracked, bool)
    samples = ph.visibility_samples(full_prev, faces, tracked, cameras, config)
    X = np.asarray(full_prev, np.float64)[tracked]
    T = len(X)
    proj = ph._Projector(cameras, samples.cam, 0)
    q, G = proj(X[samples.vert])
    J = np.einsum("nij,njk->nik", G, proj.R[samples.cam])
    u = np.zeros((len(q), 2))
    for c in range(len(cameras)):
        sel = np.flatnonzero(samples.cam == c)
        if len(sel):
            u[sel] = sample(dis_flow(prev_images[c], next_images[c]), q[sel].astype(np.float32))
    w = samples.w
    H = np.zeros((T, 3, 3))
    b = np.zeros((T, 3))
    JtJ = np.einsum("n,nki,nkj->nij", w, J, J)
    Jtu = np.einsum("n,nki,nk->ni", w, J, u)
    for a in range(3):
        b[:, a] = np.bincount(samples.vert, weights=Jtu[:, a], minlength=T)
        for k in range(3):
            H[:, a, k] = np.bincount(samples.vert, weights=JtJ[:, a, k], minlength=T)
    reg = ph.Regulariser.build(full_prev, faces, tracked, np.ones(T),
                               replace(config, rigidity=rigidity, isometry=0.0))
    zero_u = np.zeros((len(reg.edges), 3))
    damp = np.full((T, 3), 1e-6)
    blocks = H + reg.diag_blocks(zero_u)
    blocks[:, np.arange(3), np.arange(3)] += 1e-6
    return reg.solve(b, zero_u, H, damp, np.linalg.inv(blocks), cg_iterations, tol=1e-6)
