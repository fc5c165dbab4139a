"""The rig artifact as stages read it (capture_pipeline.schemas.rig): RigCameras from a
rig document, under exchange.rig's one set of rules, with one-line errors naming the
file, the camera and the field."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange.rig import camera_entry
from capture_pipeline.geometry.camera import project32
from capture_pipeline.geometry.rotation import look_at
from capture_pipeline.schemas.rig import parse_rig


def _doc():
    R, t = look_at(np.array([300.0, 100.0, 1000.0]), np.zeros(3))
    K = np.array([[9800.0, 0.5, 2048.3], [0, 9790.0, 1500.2], [0, 0, 1]])
    M = np.c_[np.eye(3) * 1.1, [0.01, 0, 0]]
    entry = camera_entry((4096, 3000), K, [-0.1, 0.05, 1e-3, -7e-4, 0.01], R, t, M)
    return {"units": "mm", "cameras": {"cam07": entry}}


def test_parse_rig_builds_cameras():
    doc = _doc()
    cam = parse_rig(doc)["cam07"]
    c = doc["cameras"]["cam07"]
    assert cam.size == (4096, 3000) and cam.id == "cam07"
    fields = ((cam.K, "K"), (cam.dist, "dist"), (cam.R, "R"), (cam.t, "t"), (cam.colour, "colour_matrix"))
    for got, key in fields:
        assert got.dtype == np.float64 and np.array_equal(got, np.asarray(c[key]))
    np.testing.assert_allclose(cam.center, -cam.R.T @ cam.t)
    P = np.random.default_rng(0).normal(0, 80, (10, 3)).astype(np.float32)
    ref = project32(P, cam.K, cam.dist, cam.R, cam.t, cam.size)
    assert all(np.array_equal(a, b) for a, b in zip(cam.project(P), ref))


@pytest.mark.parametrize("edit, message", [
    (lambda c: c.pop("K"), r"^rig.json: camera cam07: missing 'K'$"),
    (lambda c: c.pop("colour_matrix"), r"^rig.json: camera cam07: missing 'colour_matrix'$"),
    (lambda c: c.update(dist=[0.1, 0.2]), r"^rig.json: camera cam07: 'dist' must be finite with shape \(5,"),
    (lambda c: c.update(R=np.diag([1.0, 1.0, -1.0]).tolist()), r"^rig.json: camera cam07: 'R' is not a rot"),
    (lambda c: c.update(t=["a", 0, 0]), r"^rig.json: camera cam07: 't' is not numeric$"),
])
def test_parse_rig_names_the_camera_and_field(edit, message):
    """A missing colour matrix is refused like any other field: calibrate and import_rig
    always write one (identity when the source has none)."""
    doc = _doc()
    edit(doc["cameras"]["cam07"])
    with pytest.raises(InputError, match=message):
        parse_rig(doc)


def test_parse_rig_refuses_empty_or_malformed_documents():
    with pytest.raises(InputError, match=r"rig.json: expected an object with a non-empty 'cameras'"):
        parse_rig({"cameras": {}})
    with pytest.raises(InputError, match=r"my/rig.json: camera c: expected an object, found list"):
        parse_rig({"cameras": {"c": []}}, "my/rig.json")
