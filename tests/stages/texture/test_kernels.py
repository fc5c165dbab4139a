"""The compiled per-view pass (stages.texture.kernels) against the numpy functions
it fuses (camera.project32, visibility.point_visibility, the weight formula: view_weight
here) and top_views against a stable argsort (top_k here), on the two-square scene of \
test_visibility (a depth test with a
closed-form answer) seen by a distorted camera."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.rotation import look_at
from capture_pipeline.geometry.visibility import camera_maps, point_visibility
from capture_pipeline.imaging.ramp import smoothstep
from capture_pipeline.schemas.rig import RigCamera
from stages.texture.kernels import top_views, view_pass


def view_weight(cos_theta: np.ndarray, z: np.ndarray, focal: float, edge_dist: np.ndarray,
                visible: np.ndarray, *, cos_power: float, footprint_power: float,
                ref_scale: float, fade_px: float, cos_limit: float) -> np.ndarray:
    """The blend weight ``(N,)`` float32 of one view in numpy (docs/texture.md; the formula
    view_pass compiles): ``cos^(k+1) ((f / z) / ref)^(2 p) smoothstep(edge / fade)``, 0
    unless visible and ``cos > cos_limit``."""
    c = np.clip(cos_theta, 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(z > 0, (focal / z) / ref_scale, 0.0)
    w = np.power(c, cos_power + 1.0) * np.power(scale, 2.0 * footprint_power)
    w *= smoothstep(edge_dist / max(fade_px, 1e-6))
    ok = visible & (cos_theta > cos_limit)
    return np.where(ok, w, 0.0).astype(np.float32)


def top_k(weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(N, k)`` and weights ``(N, k)`` of the ``k`` largest of ``(N, V)``, best
    first (ties broken by the lower view index: a stable sort of ``-w``)."""
    k = min(k, weights.shape[1])
    order = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    return order.astype(np.int16), np.take_along_axis(weights, order, axis=1)


def _w(cos, z=1000.0, ed=100.0, vis=True, **kw):
    args = dict(cos_power=2.0, footprint_power=1.0, ref_scale=1.0, fade_px=20.0,
                cos_limit=float(np.cos(np.radians(75))))
    args.update(kw)
    return view_weight(np.atleast_1d(np.float32(cos)), np.atleast_1d(np.float32(z)), 1000.0,
                       np.atleast_1d(np.float32(ed)), np.atleast_1d(vis), **args)[0]


def test_view_weight_known_values():
    """The reference formula: frontal unfaded at f = z gives 1; cos 0.5 gives 0.125 for
    k = 2; half the distance gives 4x (footprint); hidden, beyond the grazing limit or at
    an edge gives 0; half the fade distance gives smoothstep(0.5) = 0.5; top_k orders by
    weight with ties to the lower view."""
    assert _w(1.0) == pytest.approx(1.0)
    assert _w(0.5) == pytest.approx(0.125)
    assert _w(1.0, z=500.0) == pytest.approx(4.0)
    assert _w(1.0, vis=False) == 0 and _w(0.2) == 0 and _w(1.0, ed=0.0) == 0
    assert _w(1.0, ed=10.0) == pytest.approx(0.5)
    i, w = top_k(np.array([[0.1, 0.5, 0.5, 0.0]], np.float32), 2)
    assert i.tolist() == [[1, 2]] and w.tolist() == [[0.5, 0.5]]


def _scene(dist=(-0.12, 0.05, 0.001, -0.0008, 0.01)):
    R, t = look_at(np.array([150.0, -80.0, -1000.0]), np.zeros(3), up=(0, -1, 0))  # world -Y up
    cam = RigCamera("c0", np.array([[800.0, 0, 199.5], [0, 810.0, 149.5], [0, 0, 1]]),
                    np.array(dist, float), R, t, (400, 300), np.hstack([np.eye(3), np.zeros((3, 1))]))

    def square(h, z):
        return np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], float)
    V = np.concatenate([square(100, 0), square(30, -100)])
    F = np.array([[0, 2, 1], [0, 3, 2], [4, 6, 5], [4, 7, 6]])
    return cam, V, F


def _points(rng, n=20000):
    """Points on the back square (z = 0) and beyond it, normals mostly towards -z."""
    P = np.c_[rng.uniform(-140, 140, (n, 2)), np.zeros(n)].astype(np.float32)
    N = np.c_[rng.normal(0, 0.4, (n, 2)), -np.ones(n)]
    N = (N / np.linalg.norm(N, axis=1, keepdims=True)).astype(np.float32)
    return P, N


KW = dict(eps_rel=0.005, cos_limit=float(np.cos(np.radians(75))), cos_power=2.0,
          footprint_power=1.0, ref_scale=0.8, fade_px=24.0)


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_view_pass_equals_the_numpy_functions(scale):
    """Weights, pixels and trust of the fused pass equal project + point_visibility +
    view_weight to float32 rounding (1e-4 relative; pixels 1e-3 px), the hidden part of
    the back square gets weight 0, and texels land at their ``texel`` slots."""
    rng = np.random.default_rng(0)
    cam, V, F = _scene()
    maps = camera_maps(V, F, cam, scale=scale)
    P, N = _points(rng)
    n = len(P)
    slots = rng.permutation(2 * n)[:n].astype(np.int32)
    w, px, trust = np.zeros(2 * n, np.float32), np.zeros((2 * n, 2), np.float32), np.zeros(2 * n, np.float32)
    view_pass(P, N, slots, cam, maps, w_out=w, px_out=px, trust=trust, **KW)

    C = cam.center
    d = C[None] - P
    cos = np.sum(N * d, axis=1) / np.linalg.norm(d, axis=1)
    face = cos > KW["cos_limit"]
    ref_px, z = cam.project(P)
    vis, ed = point_visibility(maps, ref_px, z, KW["eps_rel"])
    ref_w = view_weight(cos, z, cam.focal, ed, vis, cos_power=2.0, footprint_power=1.0,
                        ref_scale=0.8, fade_px=24.0, cos_limit=KW["cos_limit"])
    np.testing.assert_allclose(w[slots], np.where(face, ref_w, 0), rtol=1e-4, atol=1e-7)
    ok = face & np.isfinite(ref_px).all(axis=1)
    np.testing.assert_allclose(px[slots][ok], ref_px[ok], atol=1e-3)
    ref_t = np.where(ref_w > 0, np.clip(cos, 0, 1) * smoothstep(ed / 24.0), 0)
    np.testing.assert_allclose(trust[slots], ref_t, rtol=1e-4, atol=1e-7)
    # the front square's shadow on z = 0 from the camera: centre (-16.7, 8.9), half size 33.3
    a = np.abs(P[:, :2]).max(axis=1)
    hidden = np.abs(P[:, :2] - [-16.7, 8.9]).max(axis=1) < 25
    ring, off = (a > 55) & (a < 75), a > 110  # clear of the shadow / off the mesh
    ws = w[slots]
    assert (ws[hidden | off] == 0).all() and (ws[ring & face] > 0).mean() > 0.95
    other = np.setdiff1d(np.arange(2 * n), slots)
    assert (w[other] == 0).all() and (px[other] == 0).all()


def test_top_views_equals_top_k():
    """The k largest positive weights per texel, best first, ties to the lower view
    (top_k on the transpose), -1 past the last; count and sum of positive weights."""
    rng = np.random.default_rng(1)
    W = rng.choice([0.0, 0.0, 0.5, 1.0, 2.0], size=(7, 5000)).astype(np.float32)
    W += np.where(W > 0, rng.integers(0, 2, W.shape) * 0.25, 0).astype(np.float32)
    topi, topw, count, wsum = top_views(W, 3)
    ri, rw = top_k(np.ascontiguousarray(W.T), 3)
    ri = np.where(rw > 0, ri, -1)
    np.testing.assert_array_equal(topi, ri.T)
    np.testing.assert_array_equal(topw, np.where(rw > 0, rw, 0).T)
    np.testing.assert_array_equal(count, (W > 0).sum(axis=0))
    np.testing.assert_allclose(wsum, W.sum(axis=0), rtol=1e-6)


def test_bad_shapes():
    cam, V, F = _scene()
    maps = camera_maps(V, F, cam)
    P = np.zeros((5, 3), np.float32)
    with pytest.raises(ValueError, match=r"view_pass: P \(5, 3\).*texel \(4,\)"):
        view_pass(P, P, np.zeros(4, np.int32), cam, maps, w_out=np.zeros(5, np.float32),
                  px_out=np.zeros((5, 2), np.float32), trust=np.zeros(5, np.float32), **KW)
