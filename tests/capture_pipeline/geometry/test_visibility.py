"""Visibility (capture_pipeline.geometry.visibility): z-buffer depth test and edge distances on a
scene with a closed-form answer (a small square in front of a large one)."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry.rotation import look_at
from capture_pipeline.geometry.visibility import camera_maps, point_visibility
from capture_pipeline.schemas.rig import RigCamera


def _scene():
    """Camera at z = -1000 looking at +z; a 200 mm square at z = 0 and a 60 mm square at
    z = -100 in front of its centre."""
    R, t = look_at(np.array([0.0, 0.0, -1000.0]), np.zeros(3), up=(0, -1, 0))  # world -Y up
    cam = RigCamera("c0", np.array([[800.0, 0, 199.5], [0, 800.0, 149.5], [0, 0, 1]]), np.zeros(5),
                    R, t, (400, 300), np.hstack([np.eye(3), np.zeros((3, 1))]))
    def square(h, z):
        return np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], float)
    V = np.concatenate([square(100, 0), square(30, -100)])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    return cam, V, F


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_depth_test_hides_the_back_square(scale):
    """Points of the back square behind the front one are hidden, the rest visible, at
    full and half z-buffer resolution; shapes and dtypes of the maps."""
    cam, V, F = _scene()
    maps = camera_maps(V, F, cam, scale=scale)
    assert maps.depth.dtype == np.float32 and maps.edge_dist.dtype == np.float32
    assert maps.depth.shape == (int(round(300 * scale)), int(round(400 * scale)))
    g = np.linspace(-90, 90, 61)
    P = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    P = np.concatenate([P, np.zeros((len(P), 1))], 1)
    px, z = cam.project(P)
    vis, ed = point_visibility(maps, px, z, eps_rel=0.005)
    behind = (np.abs(P[:, 0]) < 30) & (np.abs(P[:, 1]) < 30)
    margin = (np.abs(np.abs(P[:, 0]) - 30) < 5) | (np.abs(np.abs(P[:, 1]) - 30) < 5)  # z-buffer pixels at the edge
    assert not vis[behind & ~margin].any()
    assert vis[~behind & ~margin].all()
    # the front square's points are visible
    Pf = P.copy() * 0.3
    Pf[:, 2] = -100
    assert point_visibility(maps, *cam.project(Pf))[0].all()


def test_edge_distance_near_silhouette_and_discontinuity():
    """Edge distance is the full-resolution pixel distance to the nearest silhouette or
    depth jump: ~0 at the outer square's border and at the front square's outline, and
    equal to the analytic distance in between."""
    cam, V, F = _scene()
    maps = camera_maps(V, F, cam, scale=1.0, discontinuity_rel=0.02)
    # on the line y = 0 at z = 0 (0.8 px/mm): the front square's outline falls at
    # x = 30 * 1000 / 900 = 33.3 mm, the silhouette at 100 mm
    x = np.array([[60.0, 0, 0], [99.0, 0, 0], [35.0, 0, 0]])
    px, z = cam.project(x)
    vis, ed = point_visibility(maps, px, z)
    assert vis.all()
    # 60 mm: 26.7 mm from the jump (21.3 px), 40 mm from the silhouette
    assert ed[0] == pytest.approx(21.3, abs=1.5)
    assert ed[1] < 1.5 and ed[2] < 2.0


def test_off_image_points_are_invisible():
    """Points projecting outside the image (or behind the camera) are invisible with edge
    distance 0."""
    cam, V, F = _scene()
    maps = camera_maps(V, F, cam)
    px = np.array([[-5.0, 10], [10, 5000], [np.nan, np.nan]], np.float32)
    vis, ed = point_visibility(maps, px, np.array([1000.0, 1000, -1]))
    assert not vis.any() and (ed == 0).all()
