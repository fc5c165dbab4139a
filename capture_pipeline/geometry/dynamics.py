"""Talking-head vertex metrics on mesh sequences: LVE, MVE, FDD.

Sequences are ``(T, V, 3)`` arrays of one topology (T frames, V vertices), templates
``(V, 3)``, region indices 1-D 0-based vertex indices; everything in one length unit
(the project's is mm, so LVE and FDD come out in mm^2, MVE in mm).  Computed in float64.
Frames are compared one to one: the caller pairs them (same frame rate, overlapping
frames; ``capture_pipeline.evaluate``).

* **LVE**, the lip vertex error: per frame the *maximum* over the lip vertices of the
  *squared* Euclidean distance between prediction and ground truth, then the *mean* over
  frames.  This is what CodeTalker computes (Xing et al., "CodeTalker: Speech-Driven 3D
  Facial Animation with Discrete Motion Prior", CVPR 2023; ``main/cal_metric.py`` of
  github.com/Doubiiu/CodeTalker: ``np.max(np.sum(np.square(gt - pred), axis=2), axis=1)``
  over the lip map, then ``np.mean`` over every frame of every test sequence pooled), and
  what FaceFormer describes (Fan et al., CVPR 2022: "the maximal L2 error of all lip
  vertices for each frame ... averaged over all frames", after MeshTalk, Richard et al.,
  ICCV 2021); their tables (e.g. 4.1e-5 on VOCASET, metres) are of squared distances.
  MeshTalk's own lip error is the *unsquared* maximum, after centring the lip region
  (facebookresearch/meshtalk issue 32): not this one.
* **MVE**, the mean vertex error: the mean over frames and vertices (all, or a region)
  of the Euclidean distance, unsquared: the per-vertex position error of mesh
  reconstruction; no talking-head paper's code defines it, so this is the plain reading.
* **FDD**, the upper-face dynamics deviation (CodeTalker, same paper and file): the
  motion is the offset from the subject's template; per upper-face vertex, ``dyn`` is the
  standard deviation over time (population, ``np.std``) of the motion's *squared* norm
  (the code sums ``np.square`` over x, y, z; the paper's text says "the element-wise L2
  norm", but its numbers come from the code, so we follow the code); FDD is the mean
  over the upper-face vertices of ``dyn(gt) - dyn(pred)``, *signed*: positive when the
  prediction's upper face moves less than the ground truth's.  CodeTalker averages it
  over sequences (one value per sequence, then the mean), units length^2.
"""

from __future__ import annotations

import numpy as np


def _seq(name: str, what: str, x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name}: expected {what} (T, V, 3) with T, V >= 1, got {a.shape}")
    return a


def _pair(name: str, pred, gt) -> tuple[np.ndarray, np.ndarray]:
    p, g = _seq(name, "pred", pred), _seq(name, "gt", gt)
    if p.shape != g.shape:
        raise ValueError(f"{name}: pred {p.shape} and gt {g.shape} must have one shape (T, V, 3)")
    return p, g


def _index(name: str, idx, n_vertices: int) -> np.ndarray:
    i = np.asarray(idx)
    if i.ndim != 1 or i.size == 0 or not np.issubdtype(i.dtype, np.integer):
        raise ValueError(f"{name}: expected a non-empty 1-D integer vertex index array, got shape {i.shape} "
                         f"dtype {i.dtype}")
    if i.min() < 0 or i.max() >= n_vertices:
        raise ValueError(f"{name}: vertex indices must lie in [0, {n_vertices}), found [{i.min()}, {i.max()}]")
    return i.astype(np.int64)


def lip_max_sq_error(pred, gt, lip_idx) -> np.ndarray:
    """Per frame ``(T,)``: the largest squared distance over the lip vertices (CodeTalker's
    LVE before its mean over frames; units length^2)."""
    p, g = _pair("lip_max_sq_error", pred, gt)
    i = _index("lip_max_sq_error", lip_idx, p.shape[1])
    d2 = np.sum((p[:, i] - g[:, i]) ** 2, axis=2)  # (T, n_lip)
    return d2.max(axis=1)


def lve(pred, gt, lip_idx) -> float:
    """Lip vertex error (length^2): the mean over frames of :func:`lip_max_sq_error`."""
    return float(lip_max_sq_error(pred, gt, lip_idx).mean())


def vertex_errors(pred, gt, idx=None) -> np.ndarray:
    """Per frame and vertex ``(T, n)``: the Euclidean distance over ``idx`` (all vertices
    when None)."""
    p, g = _pair("vertex_errors", pred, gt)
    if idx is not None:
        i = _index("vertex_errors", idx, p.shape[1])
        p, g = p[:, i], g[:, i]
    return np.sqrt(np.sum((p - g) ** 2, axis=2))


def mve(pred, gt, idx=None) -> float:
    """Mean vertex error (length): the mean over frames and vertices (``idx``, or all) of
    the Euclidean distance."""
    return float(vertex_errors(pred, gt, idx).mean())


def upper_face_dynamics(seq, template, upper_idx) -> np.ndarray:
    """Per upper-face vertex ``(n_upper,)``: CodeTalker's ``dyn``, the population standard
    deviation over time of the squared norm of the motion ``seq - template`` (length^2)."""
    s = _seq("upper_face_dynamics", "seq", seq)
    t = np.asarray(template, dtype=np.float64)
    if t.shape != s.shape[1:]:
        raise ValueError(f"upper_face_dynamics: template {t.shape} must be (V, 3) of the sequence's "
                         f"{s.shape[1:]}")
    i = _index("upper_face_dynamics", upper_idx, s.shape[1])
    m2 = np.sum((s[:, i] - t[i]) ** 2, axis=2)  # (T, n_upper) squared motion norms
    return m2.std(axis=0)


def fdd(pred, gt, template, upper_idx) -> float:
    """Upper-face dynamics deviation (length^2, signed): the mean over the upper-face
    vertices of ``dyn(gt) - dyn(pred)`` (:func:`upper_face_dynamics`)."""
    p, g = _pair("fdd", pred, gt)
    return float(upper_face_dynamics(g, template, upper_idx).mean()
                 - upper_face_dynamics(p, template, upper_idx).mean())
