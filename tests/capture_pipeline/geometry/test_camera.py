"""The camera model (capture_pipeline.geometry.camera) against OpenCV: float64 pixels and
Jacobians against cv2.projectPoints, the float32 path against float64, the compiled
distortion against the numpy one (bit-equal), the inverse against cv2.undistortPoints,
and look_at's image orientation."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from capture_pipeline.geometry import camera
from capture_pipeline.geometry.rotation import look_at, rodrigues
from capture_pipeline.jit import njit


def _camera(rng, size=(4096, 3000)):
    """A LightStage-like camera 1-1.3 m from the origin with strong distortion."""
    W, H = size
    centre = rng.normal(0, 1, 3)
    centre *= rng.uniform(1000, 1300) / np.linalg.norm(centre)
    R, t = look_at(centre, rng.normal(0, 10, 3))
    f = H * np.linalg.norm(centre) / 350.0
    K = np.array([[f * 1.0003, 0, (W - 1) / 2 + rng.normal(0, 12)], [0, f, (H - 1) / 2 + rng.normal(0, 12)],
                  [0, 0, 1.0]])
    dist = np.array([rng.uniform(-0.3, 0.1), rng.uniform(-0.4, 0.6), rng.normal(0, 1e-3), rng.normal(0, 1e-3),
                     rng.uniform(-0.5, 0.5)])
    return K, dist, R, t


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_project_matches_opencv_pixels_and_jacobians(seed):
    """Pixels equal cv2.projectPoints' to 1e-9 px; the extrinsic (rvec, t) and intrinsic
    (fx, fy, cx, cy, k1, k2, p1, p2, k3) Jacobians equal its jacobian output to 1e-7
    relative; the point Jacobian equals central differences (step 1e-3 mm) to 1e-6."""
    rng = np.random.default_rng(seed)
    K, dist, R, t = _camera(rng)
    X = rng.normal(0, 100, (500, 3))
    uv, z, J = camera.project(X, K, dist, R, t, jacobians=True)
    ref, Jcv = cv2.projectPoints(X, rodrigues(R), t, K, dist)
    ref = ref.reshape(-1, 2)
    Jcv = Jcv.reshape(-1, 2, Jcv.shape[1])
    assert uv.shape == (500, 2) and z.shape == (500,)
    assert J.point.shape == (500, 2, 3) and J.extrinsics.shape == (500, 2, 6)
    assert J.intrinsics.shape == (500, 2, 9)
    np.testing.assert_allclose(uv, ref, rtol=0, atol=1e-9)
    for ours, theirs in ((J.extrinsics, Jcv[:, :, :6]), (J.intrinsics, Jcv[:, :, 6:15])):
        np.testing.assert_allclose(ours, theirs, rtol=1e-7, atol=1e-7 * np.abs(theirs).max())
    h = 1e-3
    fd = np.stack([(camera.project(X + h * e, K, dist, R, t)[0] - camera.project(X - h * e, K, dist, R, t)[0])
                   / (2 * h) for e in np.eye(3)], axis=2)
    np.testing.assert_allclose(J.point, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    uv2, z2 = camera.project(X, K, dist, R, t)
    assert np.array_equal(uv, uv2) and np.array_equal(z, z2)


def test_project_behind_camera_and_bad_shapes():
    """Points behind the camera get NaN pixels (and Jacobians); shapes are checked."""
    K, dist, R, t = _camera(np.random.default_rng(3))
    C = camera.camera_center(R, t)
    X = np.array([C + 10 * C / np.linalg.norm(C), [0.0, 0.0, 0.0]])
    uv, z, J = camera.project(X, K, dist, R, t, jacobians=True)
    assert np.isnan(uv[0]).all() and z[0] < 0 and np.isnan(J.point[0]).all() and np.isfinite(uv[1]).all()
    with pytest.raises(ValueError, match=r"X: expected shape \(None, 3\)"):
        camera.project(np.zeros((4, 2)), K, dist, R, t)
    with pytest.raises(ValueError, match=r"K: expected shape \(3, 3\)"):
        camera.project(np.zeros((4, 3)), K[:2], dist, R, t)
    with pytest.raises(ValueError, match=r"dist: expected \(k1, k2, p1, p2\[, k3\]\), got 8 .* beyond k3"):
        camera.project(np.zeros((4, 3)), K, np.r_[dist, 0.1, 0, 0], R, t)
    with pytest.raises(ValueError, match=r"project32: points must have shape \(N, 3\)"):
        camera.project32(np.zeros((4, 2)), K, dist, R, t, (4096, 3000))
    with pytest.raises(ValueError, match="without skew"):
        camera.project(np.ones((1, 3)), K + [[0, 1, 0], [0, 0, 0], [0, 0, 0]], dist, R, t, jacobians=True)


def test_project32_matches_float64():
    """float32 against float64 over a head-sized cloud at 4096 x 3000: below 2e-3 px.  The
    reasoning: world -> camera in float32 loses ~6e-8 relative of ~1000 mm (1e-4 px at
    f ~ 12000 px); the final ``fx x_d + cx`` is one rounding of a value below 8192
    (ulp 4.9e-4 px) plus the few roundings of x_d (each 6e-8 x |x_d| x fx ~ 3e-4 px)."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(4):
        K, dist, R, t = _camera(rng)
        P = rng.normal(0, 80, (5000, 3))
        px, z = camera.project32(P.astype(np.float32), K, dist, R, t, (4096, 3000))
        assert px.shape == (5000, 2) and px.dtype == np.float32 and z.dtype == np.float32
        ref, zr = camera.project(P.astype(np.float32).astype(np.float64), K, dist, R, t)
        inside = np.isfinite(px).all(1)
        assert inside.mean() > 0.99
        worst = max(worst, float(np.abs(px - ref)[inside].max()))
        assert np.abs(z - zr).max() < 1e-3
    assert worst < 2e-3


def test_project32_far_outside_points_are_nan_without_warnings():
    """A point whose normalised radius is far beyond the image (x/z = 1e9, and one beyond
    twice the half diagonal) gets NaN pixels, not a float32 overflow or a distortion
    polynomial folded back into the frame; a point inside the image is unaffected."""
    K = np.array([[1000.0, 0, 256], [0, 1000.0, 188], [0, 0, 1]])
    # k3 < 0: the polynomial turns back towards the centre a little outside the image
    dist = np.array([0.1, 0.0, 0, 0, -0.5])
    P = np.array([[0, 0, 1000], [1e6, 0, 1e-3], [3000, 0, 1000], [100, 0, 1000]], np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        px, z = camera.project32(P, K, dist, np.eye(3), np.zeros(3), (512, 375))
    assert np.isnan(px[1]).all() and np.isnan(px[2]).all()
    assert np.allclose(px[0], [256, 188])
    r2 = 0.01
    assert np.isclose(px[3, 0], 256 + 1000 * 0.1 * (1 + 0.1 * r2 - 0.5 * r2 ** 3), rtol=1e-5)


@njit(cache=False)
def _distort_loop(x, y, k1, k2, p1, p2, k3, one, xd, yd):
    for i in range(x.shape[0]):
        xd[i], yd[i], _, _ = camera.distort_xy_jit(x[i], y[i], k1, k2, p1, p2, k3, one)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_compiled_distortion_is_bit_equal_to_numpy(dtype):
    """The per-element compiled distort_xy (as the texture kernel inlines it) gives the
    same bits as the numpy evaluation, in float32 and float64."""
    rng = np.random.default_rng(1)
    x, y = (rng.uniform(-0.6, 0.6, 100000).astype(dtype) for _ in range(2))
    k = [dtype(v) for v in (-0.21, 0.33, 7e-4, -4e-4, -0.4)]
    ref = camera.distort_xy(x, y, *k)[:2]
    assert ref[0].dtype == dtype
    xd, yd = np.empty_like(x), np.empty_like(y)
    _distort_loop(x, y, *k, dtype(1), xd, yd)
    assert np.array_equal(xd, ref[0]) and np.array_equal(yd, ref[1])


def test_undistort_round_trip_against_opencv():
    """undistort inverts distort to 1e-12 inside the image and agrees with
    cv2.undistortPoints run to convergence; pixel_rays and unproject land back on their
    pixels through project."""
    rng = np.random.default_rng(2)
    K, dist, R, t = _camera(rng)
    xn = rng.uniform(-0.15, 0.15, (2000, 2))
    xd = camera.distort(xn, dist)
    back = camera.undistort(xd, dist, iterations=40)
    np.testing.assert_allclose(back, xn, atol=1e-12)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    ref = cv2.undistortPoints(xd.reshape(-1, 1, 2), np.eye(3), dist, None, None, criteria=crit).reshape(-1, 2)
    np.testing.assert_allclose(back, ref, atol=1e-10)
    px = rng.uniform([0, 0], [4095, 2999], (500, 2))
    o, d = camera.pixel_rays(px, K, dist, R, t)
    np.testing.assert_allclose(camera.project(o + 1100 * d, K, dist, R, t)[0], px, atol=1e-6)
    Xc = camera.unproject(px, K, dist, 900.0)
    assert np.allclose(Xc[:, 2], 900.0)
    np.testing.assert_allclose(camera.project(Xc, K, dist, np.eye(3), np.zeros(3))[0], px, atol=1e-6)


def test_scale_intrinsics_keeps_pixel_centres():
    """A ray through pixel centre (u, v) at full size passes (u + 0.5) s - 0.5 at scale s."""
    rng = np.random.default_rng(4)
    K, dist, R, t = _camera(rng)
    X = rng.normal(0, 80, (100, 3))
    full = camera.project(X, K, dist, R, t)[0]
    half = camera.project(X, camera.scale_intrinsics(K, 0.25), dist, R, t)[0]
    np.testing.assert_allclose(half, (full + 0.5) * 0.25 - 0.5, atol=1e-9)


@pytest.mark.parametrize("up", [(0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (0.3, -1.0, 0.2)])
def test_look_at_puts_up_above_the_image_centre(up):
    """A world point above the target (along ``up``) projects above the image centre
    (smaller y) and on its vertical centre line; the target projects to the centre;
    R is a rotation."""
    rng = np.random.default_rng(5)
    up = np.asarray(up) / np.linalg.norm(up)
    for _ in range(20):
        target = rng.normal(0, 20, 3)
        centre = target + 1200 * rng.normal(0, 1, 3) / np.sqrt(3)
        R, t = look_at(centre, target, up)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        K = np.array([[1000.0, 0, 500], [0, 1000.0, 400], [0, 0, 1]])
        uv = camera.project(np.array([target, target + 50 * up]), K, np.zeros(5), R, t)[0]
        np.testing.assert_allclose(uv[0], [500, 400], atol=1e-9)
        assert uv[1, 1] < 400 - 1e-3 and abs(uv[1, 0] - 500) < 1e-6


def test_world_to_camera_and_centre():
    """x_cam = R x + t, and the centre maps to the camera origin."""
    rng = np.random.default_rng(6)
    _, _, R, t = _camera(rng)
    X = rng.normal(0, 100, (10, 3))
    np.testing.assert_allclose(camera.world_to_camera(X, R, t), X @ R.T + t)
    np.testing.assert_allclose(camera.world_to_camera(camera.camera_center(R, t)[None], R, t), 0, atol=1e-9)
