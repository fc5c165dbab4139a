"""Float32 projection (capture_pipeline.geometry.projection) against the float64 reference camera
model, rig parsing errors, and vertex normals of a closed surface."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.geometry import camera
from capture_pipeline.errors import InputError
from capture_pipeline.geometry.projection import RigCamera, parse_rig, project, vertex_normals


def _cam(dist=(-0.12, 0.05, 0.001, -0.0007, 0.01)):
    R, t = camera.look_at(np.array([300.0, 100.0, 1000.0]), np.zeros(3))
    K = np.array([[9800.0, 0.5, 2048.3], [0, 9790.0, 1500.2], [0, 0, 1]])
    return RigCamera("cam07", K, np.asarray(dist), R, t, (4096, 3000), np.hstack([np.eye(3), np.zeros((3, 1))]))


def test_matches_float64_reference():
    """Known answer: the float32 path agrees with capture_pipeline.geometry.camera.project (float64,
    OpenCV model) to 2e-3 px at 4096 px over a head-sized point cloud; dtypes and shapes."""
    rng = np.random.default_rng(0)
    cam = _cam()
    P = rng.normal(0, 80, (5000, 3))
    px, z = project(P.astype(np.float32), cam)
    assert px.shape == (5000, 2) and px.dtype == np.float32 and z.shape == (5000,)
    ref, zr = camera.project(P, cam.K, cam.dist, cam.R, cam.t)
    assert np.abs(px - ref).max() < 2e-3
    assert np.abs(z - zr).max() < 1e-3


def test_behind_camera_is_nan():
    """Points behind the camera plane get NaN pixels and a negative depth."""
    cam = _cam()
    C = cam.center
    px, z = project(np.array([C + (C / np.linalg.norm(C)) * 10]), cam)
    assert np.isnan(px).all() and z[0] < 0


def test_vertex_normals_of_a_sphere_are_radial():
    """An icosphere's area-weighted vertex normals point away from its centre (< 3 deg)."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    n = vertex_normals(s.vertices, s.faces)
    r = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    assert n.dtype == np.float32 and n.shape == s.vertices.shape
    assert np.degrees(np.arccos(np.clip((n * r).sum(1), -1, 1))).max() < 3


def test_parse_rig_reads_cameras_and_names_bad_fields():
    """parse_rig builds RigCameras (identity colour when absent) and names the camera
    whose entry is malformed."""
    cam = _cam()
    doc = {"cameras": {"cam07": {"K": cam.K.tolist(), "dist": list(cam.dist), "R": cam.R.tolist(),
                                 "t": list(cam.t), "image_size": [4096, 3000]}}}
    rig = parse_rig(doc)
    assert rig["cam07"].size == (4096, 3000) and np.allclose(rig["cam07"].colour[:, :3], np.eye(3))
    del doc["cameras"]["cam07"]["K"]
    with pytest.raises(InputError, match=r"rig.json: camera cam07: bad or missing field"):
        parse_rig(doc)
    with pytest.raises(InputError, match=r"non-empty 'cameras'"):
        parse_rig({"cameras": {}})


def test_bad_shapes():
    """Points must be (N, 3); normals need (V, 3) vertices and (F, 3) faces."""
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        project(np.zeros((4, 2)), _cam())
    with pytest.raises(ValueError, match=r"vertex_normals: expected vertices \(V, 3\)"):
        vertex_normals(np.zeros((4, 3)), np.zeros((2, 4), int))


def test_far_outside_points_are_nan_without_warnings():
    """A point whose normalised radius is far beyond the image (here x/z = 1e9, and one
    almost on the camera plane) gets NaN pixels, not a float32 overflow or a distortion
    polynomial folded back into the frame; a point inside the image is unaffected."""
    import warnings

    from capture_pipeline.geometry.projection import RigCamera, project

    K = np.array([[1000.0, 0, 256], [0, 1000.0, 188], [0, 0, 1]])
    # k3 < 0: the polynomial turns back towards the centre a little outside the image
    cam = RigCamera("c", K, np.array([0.1, 0.0, 0, 0, -0.5]), np.eye(3), np.zeros(3), (512, 375),
                    np.eye(3, 4))
    P = np.array([[0, 0, 1000], [1e6, 0, 1e-3], [3000, 0, 1000], [100, 0, 1000]], np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        px, z = project(P, cam)
    assert np.isnan(px[1]).all() and np.isnan(px[2]).all()
    assert np.allclose(px[0], [256, 188])
    r2 = 0.01
    assert np.isclose(px[3, 0], 256 + 1000 * 0.1 * (1 + 0.1 * r2 - 0.5 * r2 ** 3), rtol=1e-5)
