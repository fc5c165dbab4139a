"""face3d's render_colors on UV coordinates (capture_pipeline.geometry.face3d_raster):
values at named pixels computed by hand (dyadic coordinates, so float32 is exact), the
first-wins rule, the background, the quad split, face3d's border band and degenerate
triangles, and a float32 transcription of mesh_core.cpp run pixel by pixel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.geometry.face3d_raster import render_colors_uv, split_quads, uv_claims, uv_pixels

F32 = np.float32


def _uv(pixels, size):
    """UVs whose face3d pixel coordinates are ``pixels`` (x, y): u = x/(size-1), v = 1 - y/(size-1)."""
    p = np.asarray(pixels, dtype=np.float64)
    return np.stack([p[:, 0] / (size - 1), 1.0 - p[:, 1] / (size - 1)], axis=1)


def test_uv_pixels_is_process_uv():
    """TexTalker's process_uv at 512: u=0,v=0 -> (0, 511); u=1,v=1 -> (511, 0); u=0.5 -> 255.5."""
    px = uv_pixels(np.array([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]]), 512)
    assert px.dtype == np.float32
    np.testing.assert_array_equal(px, [[0, 511], [511, 0], [255.5, 255.5]])


def test_one_triangle_by_hand():
    """Triangle p0=(2,2) p1=(6,2) p2=(2,6) at size 9, colours 10/20/40: at (x, y) the
    weights are u=(y-2)/4 (p2), v=(x-2)/4 (p1), so (3,3) = 0.5*10+0.25*20+0.25*40 = 20,
    (4,3) = 0.25*10+0.5*20+0.25*40 = 22.5, (2,2) = 10; (4,4) lies on the open edge p1 p2
    (u+v = 1) and (5,5) outside: background 0; three channels scale the same."""
    uv = _uv([[2, 2], [6, 2], [2, 6]], 9)
    col = np.array([[10, 1, 0], [20, 2, 0], [40, 4, 0]], dtype=np.float32)
    img = render_colors_uv(uv, np.array([[0, 1, 2]]), col, size=9)
    assert img.shape == (9, 9, 3) and img.dtype == np.float32
    assert img[3, 3, 0] == 20.0 and img[3, 4, 0] == 22.5 and img[2, 2, 0] == 10.0
    assert img[3, 3, 1] == 2.0
    assert img[4, 4, 0] == 0.0 and img[5, 5, 0] == 0.0 and img[2, 6, 0] == 0.0
    # drawn pixels: x-2 + y-2 < 4 inside the box, nothing else
    yy, xx = np.mgrid[0:9, 0:9]
    inside = (xx >= 2) & (yy >= 2) & ((xx - 2) + (yy - 2) < 4)
    assert (uv_claims(uv, np.array([[0, 1, 2]]), 9) == inside).all()
    assert (img[~inside] == 0).all()


def test_first_triangle_wins():
    """A second triangle (constant colour 99) over the first keeps none of the first's
    pixels: (3,3) stays 20, the second's pixels outside the first become 99, and the
    overlap is claimed twice."""
    uv = np.concatenate([_uv([[2, 2], [6, 2], [2, 6]], 9), _uv([[3, 3], [6, 3], [3, 6]], 9)])
    col = np.array([[10], [20], [40], [99], [99], [99]], dtype=np.float32)
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    img = render_colors_uv(uv, tri, col, size=9)
    assert img[3, 3, 0] == 20.0
    assert img[4, 4, 0] == 99.0  # outside the first (its open edge), inside the second
    claims = uv_claims(uv, tri, 9)
    assert claims[3, 3] == 2 and claims[4, 4] == 1 and claims[0, 0] == 0
    swapped = render_colors_uv(uv, tri[::-1], col, size=9)
    assert swapped[3, 3, 0] == 99.0


def test_quad_split_0_1_2_and_0_2_3():
    """Quad a=(2,2) b=(6,2) c=(6,6) d=(2,6) with colour 8 at c only: split (a,b,c),(a,c,d)
    the centre (4,4) lies on the diagonal a-c and gets 4 (half way to c); the other
    diagonal would give 0.  The diagonal's pixels are claimed by both halves."""
    quad = np.array([[0, 1, 2, 3]])
    tri = split_quads(quad)
    np.testing.assert_array_equal(tri, [[0, 1, 2], [0, 2, 3]])
    uv = _uv([[2, 2], [6, 2], [6, 6], [2, 6]], 9)
    col = np.array([[0], [0], [8], [0]], dtype=np.float32)
    img = render_colors_uv(uv, tri, col, size=9)
    assert img[4, 4, 0] == 4.0 and img[3, 3, 0] == 2.0
    other = render_colors_uv(uv, np.array([[1, 2, 3], [1, 3, 0]]), col, size=9)
    assert other[4, 4, 0] == 0.0
    claims = uv_claims(uv, tri, 9)
    assert [claims[k, k] for k in range(2, 6)] == [2, 2, 2, 2]
    assert claims[2, 5] == 1 and claims[5, 2] == 1


def test_split_quads_keeps_triangles_and_order():
    """Triangles pass unchanged; quads split in place, face order kept."""
    t = np.array([[0, 1, 2], [2, 1, 3]])
    np.testing.assert_array_equal(split_quads(t), t)
    q = np.array([[0, 1, 2, 3], [4, 5, 6, 7]])
    np.testing.assert_array_equal(split_quads(q), [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    with pytest.raises(InputError, match=r"faces: shape \(1, 5\)"):
        split_quads(np.zeros((1, 5), int))


def test_border_band_draws_the_whole_box():
    """face3d draws every box pixel within 2 pixels of the border: triangle (0,0) (4,0)
    (0,1) at size 9 fills its whole box x 0..4, y 0..1, and pixel (4,1), outside the
    triangle, gets the extrapolated weights (-1, 1, 1): -10 + 20 + 40 = 50."""
    uv = _uv([[0, 0], [4, 0], [0, 1]], 9)
    col = np.array([[10], [20], [40]], dtype=np.float32)
    img = render_colors_uv(uv, np.array([[0, 1, 2]]), col, size=9)
    assert img[1, 4, 0] == 50.0
    claims = uv_claims(uv, np.array([[0, 1, 2]]), 9)
    assert claims[0:2, 0:5].sum() == 10 and claims.sum() == 10


def test_degenerate_triangle_claims_its_box():
    """Collinear corners (3,3) (5,5) (4,4): the denominator is 0, face3d sets the inverse
    to 0, so every pixel of the 3x3 box passes with weights (1, 0, 0): colour of p0."""
    uv = _uv([[3, 3], [5, 5], [4, 4]], 9)
    col = np.array([[7], [20], [40]], dtype=np.float32)
    img = render_colors_uv(uv, np.array([[0, 1, 2]]), col, size=9)
    assert (img[3:6, 3:6, 0] == 7).all() and (img[:, :, 0] != 0).sum() == 9


def _mesh_core_reference(uv, tri, col, size):
    """mesh_core.cpp's _render_colors_core transcribed with numpy float32 scalars, pixel by pixel."""
    px = uv_pixels(uv, size)
    col = col.astype(np.float32)
    img = np.zeros((size, size, col.shape[1]), np.float32)
    dep = np.full((size, size), F32(-999999.0), np.float32)
    for a, b, d in tri:
        p = [px[a], px[b], px[d]]
        x0 = max(int(math.ceil(min(q[0] for q in p))), 0)
        x1 = min(int(math.floor(max(q[0] for q in p))), size - 1)
        y0 = max(int(math.ceil(min(q[1] for q in p))), 0)
        y1 = min(int(math.floor(max(q[1] for q in p))), size - 1)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                fx, fy = F32(x), F32(y)
                v0 = (p[2][0] - p[0][0], p[2][1] - p[0][1])
                v1 = (p[1][0] - p[0][0], p[1][1] - p[0][1])
                v2 = (fx - p[0][0], fy - p[0][1])
                d00 = v0[0] * v0[0] + v0[1] * v0[1]
                d01 = v0[0] * v1[0] + v0[1] * v1[1]
                d02 = v0[0] * v2[0] + v0[1] * v2[1]
                d11 = v1[0] * v1[0] + v1[1] * v1[1]
                d12 = v1[0] * v2[0] + v1[1] * v2[1]
                den = d00 * d11 - d01 * d01
                inv = F32(0) if den == 0 else F32(1) / den
                u = (d11 * d02 - d01 * d12) * inv
                v = (d00 * d12 - d01 * d02) * inv
                band = x < 2 or x > size - 3 or y < 2 or y > size - 3
                if not (band or (u >= 0 and v >= 0 and u + v < 1)):
                    continue
                w0 = (F32(1) - u) - v
                depth = (w0 * F32(0) + v * F32(0)) + u * F32(0)
                if depth > dep[y, x]:
                    img[y, x] = (w0 * col[a] + v * col[b]) + u * col[d]
                    dep[y, x] = depth
    return img


def test_bit_exact_against_float32_transcription():
    """Random overlapping triangles (some past the border) at size 40: the compiled kernel
    equals, bit for bit, mesh_core.cpp's arithmetic done in numpy float32 scalars (a
    float64 or fused-multiply-add kernel would differ in the last bits)."""
    rng = np.random.default_rng(7)
    uv = rng.uniform(-0.05, 1.05, (24, 2))
    tri = rng.integers(0, 24, (30, 3))
    col = rng.normal(size=(24, 3))
    img = render_colors_uv(uv, tri, col, size=40)
    ref = _mesh_core_reference(uv, tri, col, 40)
    assert (img != 0).sum() > 1000
    np.testing.assert_array_equal(img.view(np.uint32), ref.view(np.uint32))


def test_bad_input():
    """Each bad input is one InputError line naming the argument."""
    uv = _uv([[2, 2], [6, 2], [2, 6]], 9)
    col = np.ones((3, 1), np.float32)
    with pytest.raises(InputError, match=r"uv: shape \(3, 3\)"):
        render_colors_uv(np.ones((3, 3)), [[0, 1, 2]], col, 9)
    with pytest.raises(InputError, match=r"triangles: index 0\.\.3, expected 0\.\.2"):
        render_colors_uv(uv, np.array([[0, 1, 3]]), col, 9)
    with pytest.raises(InputError, match=r"colors: shape \(2, 1\)"):
        render_colors_uv(uv, np.array([[0, 1, 2]]), col[:2], 9)
    with pytest.raises(InputError, match="size: 0"):
        uv_claims(uv, np.array([[0, 1, 2]]), 0)
    with pytest.raises(InputError, match="uv: holds NaN"):
        uv_claims(np.full((3, 2), np.nan), np.array([[0, 1, 2]]), 9)
