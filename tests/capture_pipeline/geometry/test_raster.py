"""Rasteriser (capture_pipeline.geometry.raster): texel ownership by pixel centre, barycentrics
and perspective-correct depth against closed-form answers."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.raster import depth_buffer, rasterize_ids


def _square(w: float, h: float):
    xy = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    return xy, np.array([[0, 1, 2], [0, 2, 3]])


def test_rasterize_ids_shapes_and_full_cover():
    """Two triangles spanning the whole image cover every pixel exactly once (closed
    edges, one winner on the shared diagonal), with int32 ids and float32 weights."""
    xy, faces = _square(13, 7)
    tri, bary = rasterize_ids(xy, faces, 13, 7)
    assert tri.shape == (7, 13) and tri.dtype == np.int32
    assert bary.shape == (7, 13, 2) and bary.dtype == np.float32
    assert (tri >= 0).all()
    # pixel (x, y) lies in the upper-right triangle 0 when x >= y in this layout
    yy, xx = np.mgrid[0:7, 0:13]
    below = (xx + 0.5) / 13 < (yy + 0.5) / 7 - 1e-9
    assert (tri[below] == 1).all() and (tri[~below] == 0).all()


def test_barycentrics_reproduce_pixel_centres():
    """Known answer: interpolating the corners with the returned weights gives back each
    pixel centre (to float32 precision)."""
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 40, (3, 2))
    faces = np.array([[0, 1, 2]])
    tri, bary = rasterize_ids(xy, faces, 40, 40)
    m = tri == 0
    assert m.sum() > 50
    b0, b1 = bary[m, 0], bary[m, 1]
    p = b0[:, None] * xy[0] + b1[:, None] * xy[1] + (1 - b0 - b1)[:, None] * xy[2]
    yy, xx = np.nonzero(m)
    assert np.abs(p - np.stack([xx, yy], 1)).max() < 1e-4
    # area: number of covered pixel centres ~ triangle area
    e1, e2 = xy[1] - xy[0], xy[2] - xy[0]
    a = 0.5 * abs(e1[0] * e2[1] - e1[1] * e2[0])
    assert abs(m.sum() - a) < 0.1 * a + 40


def test_triangle_weights_numpy_and_compiled_agree_bitwise():
    """geometry.triangle: barycentric_of reproduces random points from the corners (and
    extrapolates outside), degenerate triangles give NaN; the z-buffer's compiled
    edge_terms / weights give the numpy functions' bits (one formula, two compilations)."""
    from capture_pipeline.geometry import triangle as T
    from capture_pipeline.geometry import zbuffer as Z
    from capture_pipeline.jit import njit

    rng = np.random.default_rng(3)
    tri = rng.uniform(-50, 50, (5000, 3, 2))
    pts = rng.uniform(-60, 60, (5000, 2))
    b = T.barycentric_of(pts, tri)
    l2 = 1 - b[:, 0] - b[:, 1]
    back = b[:, :1] * tri[:, 0] + b[:, 1:] * tri[:, 1] + l2[:, None] * tri[:, 2]
    ok = np.abs(T.edge_terms(*tri.reshape(-1, 6).T)[0]) > 1.0  # well-conditioned
    assert np.abs(back - pts)[ok].max() < 1e-9
    assert np.isnan(T.barycentric_of(np.zeros((1, 2)), np.zeros((1, 3, 2)))).all()

    @njit(cache=False)
    def compiled(tri, pts, out):
        for i in range(tri.shape[0]):
            det, n0, n1, n2, n3 = Z._edge_terms(tri[i, 0, 0], tri[i, 0, 1], tri[i, 1, 0], tri[i, 1, 1],
                                                tri[i, 2, 0], tri[i, 2, 1])
            inv = 1.0 / det
            out[i, 0], out[i, 1], out[i, 2] = Z._weights(n0 * inv, n1 * inv, n2 * inv, n3 * inv,
                                                         pts[i, 0] - tri[i, 2, 0], pts[i, 1] - tri[i, 2, 1])

    out = np.empty((len(pts), 3))
    compiled(tri, pts, out)
    ref = np.stack(T.barycentric(T.edge_coefficients(tri), pts[:, 0], pts[:, 1]), axis=1)
    assert np.array_equal(out, ref)


def test_overlap_lowest_index_wins():
    """Overlapping UV triangles resolve deterministically to the lower triangle index."""
    xy = np.array([[0, 0], [20, 0], [0, 20], [0, 0], [20, 0], [0, 20]], float)
    tri, _ = rasterize_ids(xy, np.array([[3, 4, 5], [0, 1, 2]]), 24, 24)
    assert set(np.unique(tri)) == {-1, 0}


def test_depth_buffer_tilted_plane_is_perspective_correct():
    """A plane z = 100 + 0.5 x_cam seen by a pinhole (f = 50, centre 32): the buffer at
    every covered pixel equals the analytic ray-plane depth (screen-space 1/z interp.)."""
    f, c = 50.0, 31.5
    X = np.array([[-40, -40], [40, -40], [40, 40], [-40, 40]], float)
    Z = 100 + 0.5 * X[:, 0]
    xy = np.stack([f * X[:, 0] / Z + c, f * X[:, 1] / Z + c], 1)
    d = depth_buffer(xy, Z, np.array([[0, 1, 2], [0, 2, 3]]), 64, 64)
    assert d.shape == (64, 64) and d.dtype == np.float32
    yy, xx = np.mgrid[0:64, 0:64]
    x_n = (xx - c) / f   # ray (x_n, y_n, 1): z = 100 + 0.5 z x_n -> z = 100 / (1 - 0.5 x_n)
    truth = 100 / (1 - 0.5 * x_n)
    m = np.isfinite(d)
    assert m.sum() > 1000 and np.isinf(d[~m]).all()
    assert np.abs(d[m] - truth[m]).max() < 1e-3 * truth[m].max()


def test_depth_buffer_keeps_nearest_and_drops_behind_camera():
    """Of two overlapping triangles the nearer depth wins; one with a vertex behind the
    camera (z <= 0) is dropped."""
    xy = np.array([[0, 0], [30, 0], [0, 30]] * 3, float)
    z = np.array([50, 50, 50, 20, 20, 20, 5, 5, -1.0])
    d = depth_buffer(xy, z, np.array([[0, 1, 2], [3, 4, 5], [6, 7, 8]]), 32, 32)
    assert np.nanmin(d) == pytest.approx(20) and d[2, 2] == pytest.approx(20)


@pytest.mark.parametrize("xy,faces,msg", [
    (np.zeros((4, 3)), np.array([[0, 1, 2]]), r"xy must have shape \(N, 2\)"),
    (np.zeros((4, 2)), np.array([[0, 1]]), r"faces must have shape \(F, 3\)"),
    (np.zeros((4, 2)), np.array([[0, 1, 7]]), r"faces index vertices outside 0..3"),
])
def test_bad_shapes(xy, faces, msg):
    """Malformed inputs raise a ValueError naming the argument and the expected shape."""
    with pytest.raises(ValueError, match=msg):
        rasterize_ids(xy, faces, 8, 8)
    with pytest.raises(ValueError, match=msg):
        depth_buffer(xy, np.ones(len(xy)), faces, 8, 8)
