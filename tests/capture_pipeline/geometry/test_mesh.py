"""Mesh operators (capture_pipeline.geometry.mesh): vertex normals of a sphere, the
cotangent Laplacian against a hand-computed triangle and a linear function on a flat
grid, ARAP against rigid motions (its zero-energy solutions)."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.mesh import ARAP, cotmatrix, vertex_normals
from capture_pipeline.geometry.rotation import rotmat


def _grid(n=9, jitter=0.0, seed=0):
    """A flat n x n grid in z = 0 (mm), two triangles per cell, interior vertices jittered."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:n, 0:n].astype(float) * 10.0
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    interior = ((x > 0) & (x < x.max()) & (y > 0) & (y < y.max())).ravel()
    V[interior, :2] += rng.uniform(-jitter, jitter, (int(interior.sum()), 2))
    i = (np.arange(n - 1)[None, :] + n * np.arange(n - 1)[:, None]).ravel()
    F = np.concatenate([np.c_[i, i + 1, i + n + 1], np.c_[i, i + n + 1, i + n]])
    return V, F, interior


def test_vertex_normals_of_a_sphere_are_radial():
    """An icosphere's area-weighted vertex normals point away from its centre (< 3 deg)."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    n = vertex_normals(s.vertices, s.faces)
    r = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    assert n.dtype == np.float32 and n.shape == s.vertices.shape
    assert np.degrees(np.arccos(np.clip((n * r).sum(1), -1, 1))).max() < 3


def test_cotmatrix_of_one_right_triangle():
    """Right isosceles triangle (0,0), (1,0), (0,1): the edges opposite the 45 deg angles
    weigh cot(45)/2 = 1/2, the hypotenuse cot(90)/2 = 0; rows sum to 0."""
    L = cotmatrix([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]).toarray()
    np.testing.assert_allclose(L, [[-1, 0.5, 0.5], [0.5, -0.5, 0], [0.5, 0, -0.5]], atol=1e-15)


def test_cotmatrix_annihilates_linear_functions_on_a_flat_mesh():
    """On a flat (irregular) grid, L f = 0 at interior vertices for f linear in x, y;
    L is symmetric with zero row sums, (V, V) sparse."""
    V, F, interior = _grid(jitter=2.5)
    L = cotmatrix(V, F)
    assert L.shape == (len(V), len(V))
    f = 3.0 * V[:, 0] - 2.0 * V[:, 1] + 7.0
    np.testing.assert_allclose((L @ f)[interior], 0, atol=1e-9)
    assert np.abs((L @ f)[~interior]).max() > 1e-3          # the boundary is not harmonic
    np.testing.assert_allclose(L.sum(axis=1), 0, atol=1e-12)
    assert abs(L - L.T).max() < 1e-12


def test_arap_all_constrained_returns_the_targets():
    V, F, _ = _grid(5)
    rng = np.random.default_rng(1)
    targets = V + rng.normal(0, 1, V.shape)
    out = ARAP(V, F, np.arange(len(V))).solve(targets)
    np.testing.assert_allclose(out, targets, atol=1e-9)


def test_arap_follows_a_rigid_motion_of_its_handles():
    """Handles moved by one rigid motion: the as-rigid-as-possible solution is that
    motion for the whole mesh (zero energy).  From the rest pose local/global iterations
    converge linearly (10: 1.9 mm off, 50: 0.03 mm, 200: 7e-6 mm here)."""
    V, F, _ = _grid(7, jitter=1.0)
    V[:, 2] = 0.01 * (V[:, 0] - 30) ** 2                      # not flat
    Rm, t = rotmat([0.3, -0.2, 0.5]), np.array([5.0, -3.0, 12.0])
    moved = V @ Rm.T + t
    handles = np.array([0, 6, 42, 48, 24])
    out = ARAP(V, F, handles, max_iter=200).solve(moved[handles])
    assert out.shape == V.shape
    np.testing.assert_allclose(out, moved, atol=1e-4)
    assert np.abs(ARAP(V, F, handles, max_iter=10).solve(moved[handles]) - moved).max() > 1e-2


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"vertex_normals: expected vertices \(V, 3\)"):
        vertex_normals(np.zeros((4, 3)), np.zeros((2, 4), int))
    with pytest.raises(ValueError, match=r"cotmatrix: face indices must lie in \[0, 3\)"):
        cotmatrix(np.zeros((3, 3)), [[0, 1, 3]])
    V, F, _ = _grid(3)
    with pytest.raises(ValueError, match="ARAP: handles must be distinct vertex indices"):
        ARAP(V, F, np.array([0, 0]))
    with pytest.raises(ValueError, match=r"ARAP.solve: targets must be \(2, 3\)"):
        ARAP(V, F, np.array([0, 8])).solve(np.zeros((3, 3)))
