"""LVE, MVE and FDD (capture_pipeline.geometry.dynamics) on tiny sequences whose answers
are worked out by hand in each docstring, chosen so that swapping max and mean, squared
and unsquared distances, population and sample deviations, the order of the max over
vertices and over frames, or the sign of FDD gives a different number."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.dynamics import (
    fdd,
    lip_max_sq_error,
    lve,
    mve,
    upper_face_dynamics,
    vertex_errors,
)


def _lip_case():
    """2 frames, 3 vertices, lips = [0, 1]; pred - gt offsets:
    frame 0: v0 (1,0,0) d^2 1, v1 (0,2,0) d^2 4, v2 (0,0,10) d^2 100 (not a lip vertex);
    frame 1: v0 (1,1,0) d^2 2, v1 (1,1,1) d^2 3, v2 0."""
    rng = np.random.default_rng(3)
    gt = rng.normal(0, 50, (2, 3, 3))
    off = np.array([[[1, 0, 0], [0, 2, 0], [0, 0, 10]],
                    [[1, 1, 0], [1, 1, 1], [0, 0, 0]]], float)
    return gt + off, gt, np.array([0, 1])


def test_lve_is_the_mean_over_frames_of_the_max_squared_lip_error():
    """Per frame max over the lips of d^2: frame 0 max(1, 4) = 4, frame 1 max(2, 3) = 3;
    LVE = 3.5.  Wrong readings give other values: mean of means 2.5, unsquared
    (2 + sqrt 3) / 2 = 1.866, max over frames per vertex then mean over vertices
    (max(1,2) + max(4,3)) / 2 = 3, every vertex instead of the lips (100 + 3) / 2."""
    pred, gt, lips = _lip_case()
    np.testing.assert_allclose(lip_max_sq_error(pred, gt, lips), [4.0, 3.0], rtol=1e-12)
    assert lve(pred, gt, lips) == pytest.approx(3.5, rel=1e-12)
    assert lve(pred, gt, np.array([0, 1, 2])) == pytest.approx(51.5, rel=1e-12)
    assert lve(pred, gt, lips) == pytest.approx(lve(gt, pred, lips), rel=1e-12)  # symmetric


def test_mve_is_the_mean_unsquared_distance():
    """Distances: frame 0 (1, 2, 10), frame 1 (sqrt 2, sqrt 3, 0); over every vertex the
    mean is (13 + sqrt 2 + sqrt 3) / 6 = 2.69105 (the squared mean would be 110 / 6);
    over the lips [0, 1] (3 + sqrt 2 + sqrt 3) / 4 = 1.53657."""
    pred, gt, lips = _lip_case()
    r2, r3 = np.sqrt(2), np.sqrt(3)
    np.testing.assert_allclose(vertex_errors(pred, gt), [[1, 2, 10], [r2, r3, 0]], rtol=1e-12, atol=1e-12)
    assert mve(pred, gt) == pytest.approx((13 + r2 + r3) / 6, rel=1e-12)
    assert mve(pred, gt, lips) == pytest.approx((3 + r2 + r3) / 4, rel=1e-12)


def _fdd_case():
    """3 frames, 2 vertices, upper face = [0]; template v0 (5, 0, 0), v1 (0, 5, 0).
    GT motion of v0: (0,0,0), (2,0,0), (0,0,0): squared norms [0, 4, 0];
    pred motion of v0: (0,0,0), (0,1,0), (0,0,0): squared norms [0, 1, 0];
    v1 (not upper face) moves by up to 30 in the prediction only."""
    tpl = np.array([[5.0, 0, 0], [0, 5.0, 0]])
    gt = np.repeat(tpl[None], 3, axis=0)
    pred = gt.copy()
    gt[1, 0] += [2, 0, 0]
    pred[1, 0] += [0, 1, 0]
    pred[:, 1] += [[0, 0, 0], [30, 0, 0], [0, -7, 0]]
    return pred, gt, tpl, np.array([0])


def test_fdd_is_the_signed_difference_of_squared_motion_deviations():
    """For squared norms [0, a, 0] the population std is a sqrt(2) / 3: dyn(gt) = 4 sqrt 2 / 3,
    dyn(pred) = sqrt 2 / 3, FDD = sqrt 2 = 1.41421 (prediction moves less: positive),
    and -sqrt 2 with pred and gt swapped.  Wrong readings: unsquared norms sqrt 2 / 3
    = 0.471, sample std sqrt 3 = 1.732, motion ignoring the template (squared positions
    [25, 49, 25] and [25, 26, 25]) 23 sqrt 2 / 3 = 10.84, v1 included other values."""
    pred, gt, tpl, up = _fdd_case()
    r2 = np.sqrt(2)
    np.testing.assert_allclose(upper_face_dynamics(gt, tpl, up), [4 * r2 / 3], rtol=1e-12)
    np.testing.assert_allclose(upper_face_dynamics(pred, tpl, up), [r2 / 3], rtol=1e-12)
    assert fdd(pred, gt, tpl, up) == pytest.approx(r2, rel=1e-12)
    assert fdd(gt, pred, tpl, up) == pytest.approx(-r2, rel=1e-12)


def test_fdd_averages_over_the_upper_face_vertices():
    """Two upper vertices: v0 as above (difference sqrt 2), v1 still in the ground truth and
    moving in the prediction with squared norms [0, 9, 0] (difference -9 sqrt 2 / 3 =
    -3 sqrt 2); FDD = (sqrt 2 - 3 sqrt 2) / 2 = -sqrt 2."""
    pred, gt, tpl, _ = _fdd_case()
    pred[:, 1] = tpl[1]
    pred[1, 1] += [0, 0, 3]
    assert fdd(pred, gt, tpl, np.array([0, 1])) == pytest.approx(-np.sqrt(2), rel=1e-12)


def test_identical_sequences_score_zero():
    """A prediction equal to the ground truth: LVE 0, MVE 0, FDD 0."""
    _, gt, tpl, up = _fdd_case()
    assert lve(gt, gt, up) == 0 and mve(gt, gt) == 0 and fdd(gt, gt, tpl, up) == 0


def test_bad_shapes_raise_value_error():
    """Mismatched or non-(T, V, 3) sequences, a wrong template, empty or out-of-range
    indices each raise ValueError naming the function and what was expected."""
    a = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match=r"lip_max_sq_error: pred \(2, 3, 3\) and gt \(2, 4, 3\)"):
        lve(a, np.zeros((2, 4, 3)), [0])
    with pytest.raises(ValueError, match=r"vertex_errors: expected pred \(T, V, 3\)"):
        mve(np.zeros((2, 9)), np.zeros((2, 9)))
    with pytest.raises(ValueError, match=r"lip_max_sq_error: vertex indices must lie in \[0, 3\)"):
        lve(a, a, [0, 3])
    with pytest.raises(ValueError, match=r"lip_max_sq_error: expected a non-empty 1-D integer"):
        lve(a, a, [])
    with pytest.raises(ValueError, match=r"vertex_errors: expected a non-empty 1-D integer"):
        mve(a, a, [0.5])
    with pytest.raises(ValueError, match=r"upper_face_dynamics: template \(2, 3\) must be \(V, 3\)"):
        fdd(a, a, np.zeros((2, 3)), [0])
    with pytest.raises(ValueError, match=r"fdd: expected gt \(T, V, 3\) with T, V >= 1"):
        fdd(a, np.zeros((0, 3, 3)), np.zeros((3, 3)), [0])
