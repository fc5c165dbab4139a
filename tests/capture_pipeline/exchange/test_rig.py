"""Round trips of the rig file formats (rig.json, COLMAP text, OpenCV YAML, Metashape XML)
and cross-reads by pycolmap / cv2.FileStorage, the tools users open these with."""

import json

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange import rig as rx
from capture_pipeline.geometry.camera import project
from capture_pipeline.geometry.rotation import look_at


def _rig(k3=0.01):
    rng = np.random.default_rng(3)
    cams = {}
    for i in range(3):
        R, t = look_at(rng.normal(0, 300, 3) + [0, 0, -1500], [0, 0, 0])
        K = [[2000.0 + i, 0, 511.3 + i], [0, 1998.5, 374.8], [0, 0, 1]]
        M = np.c_[np.eye(3) * 1.1 + 0.01 * i, [0.001, 0.0, -0.002]]
        cams[f"cam{i:02d}"] = rx.camera_entry((1024, 750), K, [-0.1, 0.05, 1e-4, -2e-4, k3 if i else 0.0],
                                              R, t, M, 0.21, 0.05)
    return {"units": "mm", "cameras": cams}


def _close(a, b, tol=1e-9):
    for cid in a["cameras"]:
        for key in ("image_size", "K", "dist", "R", "t"):
            np.testing.assert_allclose(a["cameras"][cid][key], b["cameras"][cid][key], atol=tol, err_msg=f"{cid} {key}")


def test_rig_json_roundtrip():
    rig = _rig()
    back = rx.read_rig_json(rx.write_rig_json(rig))
    assert back == rig


def test_rig_json_rejects_bad_rotation():
    rig = _rig()
    rig["cameras"]["cam01"]["R"] = np.diag([1.0, 1.0, 2.0]).tolist()
    with pytest.raises(InputError, match="cam01.*rotation"):
        rx.read_rig_json(json.dumps(rig).encode())


def test_colmap_roundtrip_and_pycolmap_reads_it(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    rig = _rig()
    files = rx.write_colmap_text(rig)
    assert b" OPENCV " in files["cameras.txt"] and b" FULL_OPENCV " in files["cameras.txt"]
    back = rx.read_colmap_text(files["cameras.txt"], files["images.txt"])
    _close(rig, back, 1e-9)
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert rec.num_images() == 3 and rec.num_cameras() == 3
    # pycolmap projects a world point to the same pixel as our camera model (+0.5 convention).
    X = np.array([[10.0, -20.0, 30.0]])
    for img in rec.images.values():
        cid = img.name[:-4]
        c = rig["cameras"][cid]
        ours, _ = project(X, np.array(c["K"]), np.array(c["dist"]), np.array(c["R"]), np.array(c["t"]))
        xc = img.cam_from_world() * X[0] if callable(img.cam_from_world) else img.cam_from_world * X[0]
        uv = rec.cameras[img.camera_id].img_from_cam(np.asarray(xc)[None])
        np.testing.assert_allclose(np.asarray(uv).ravel() - 0.5, ours.ravel(), atol=1e-6)


def test_colmap_rejects_unknown_model():
    with pytest.raises(InputError, match="cameras.txt line 1.*FISHEYE"):
        rx.read_colmap_text(b"1 OPENCV_FISHEYE 100 100 1 1 50 50 0 0 0 0\n", b"")


def test_opencv_yaml_roundtrip_and_cv2_reads_it():
    import cv2
    rig = _rig()
    cam = rig["cameras"]["cam01"]
    data = rx.write_opencv_yaml(cam)
    fs = cv2.FileStorage(data.decode(), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), cam["K"])
    back = rx.read_opencv_yaml(data)
    np.testing.assert_allclose(back["colour_matrix"], cam["colour_matrix"], atol=1e-15)
    _close({"cameras": {"c": cam}}, {"cameras": {"c": back}}, 1e-12)
    assert back["rms_px"] == pytest.approx(0.21)


def test_opencv_yaml_reads_opencv_sample_layout():
    data = (b"%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
            b"   rows: 3\n   cols: 3\n   dt: d\n   data: [ 500., 0., 320., 0., 500., 240., 0., 0., 1. ]\n"
            b"distortion_coefficients: !!opencv-matrix\n   rows: 5\n   cols: 1\n   dt: d\n"
            b"   data: [ -0.2, 0.1, 0., 0., 0. ]\n")
    cam = rx.read_opencv_yaml(data)
    assert cam["K"][0][0] == 500.0 and cam["image_size"] == [640, 480] and cam["dist"][0] == -0.2


def test_metashape_roundtrip_and_projection():
    rig = _rig()
    back = rx.read_metashape_xml(rx.write_metashape_xml(rig))
    _close(rig, back, 1e-6)
    # A chunk transform (rotation, scale, shift) changes the numbers in the file, not the cameras.
    import xml.etree.ElementTree as ET
    root = ET.fromstring(rx.write_metashape_xml(rig, units_mm=1.0))
    chunk = root.find("chunk")
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    for cam in chunk.find("cameras").iter("camera"):
        T = np.array([float(v) for v in cam.find("transform").text.split()]).reshape(4, 4)
        T2 = np.eye(4)
        T2[:3, :3] = Rz.T @ T[:3, :3] / 2.0   # chunk = Rz^T (world - [5,0,0]) / 2
        T2[:3, 3] = Rz.T @ (T[:3, 3] - [5, 0, 0]) / 2.0
        cam.find("transform").text = " ".join(repr(float(v)) for v in T2.ravel())
    tr = chunk.find("transform")
    tr.find("rotation").text = " ".join(repr(float(v)) for v in Rz.ravel())
    tr.find("translation").text = "5 0 0"
    tr.find("scale").text = "2"
    back2 = rx.read_metashape_xml(ET.tostring(root), units_mm=1.0)
    _close(rig, back2, 1e-6)


def test_metashape_rejects_garbage():
    with pytest.raises(InputError, match="cameras.xml: not valid XML"):
        rx.read_metashape_xml(b"<document><chunk>")


def _from_pycolmap(rec) -> dict:
    """A pycolmap Reconstruction's cameras as rig entries (OpenCV pixel centres: -0.5)."""
    out = {}
    for img in rec.images.values():
        cam = rec.cameras[img.camera_id]
        p = np.asarray(cam.params, np.float64)
        assert cam.model.name in ("OPENCV", "FULL_OPENCV")
        K = [[cam.focal_length_x, 0, cam.principal_point_x - 0.5],
             [0, cam.focal_length_y, cam.principal_point_y - 0.5], [0, 0, 1]]
        dist = list(p[4:8]) + [p[8] if cam.model.name == "FULL_OPENCV" else 0.0]
        T = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        R = T.rotation.matrix()
        out[img.name[:-4]] = rx.camera_entry((cam.width, cam.height), K, dist, R, T.translation)
    return {"units": "mm", "cameras": out}


def test_colmap_text_equals_pycolmap_both_ways(tmp_path):
    """Our COLMAP writer -> pycolmap.Reconstruction(dir): the same K, dist, R, t; and
    pycolmap's write_text -> our reader: the same again (both to 1e-12)."""
    pycolmap = pytest.importorskip("pycolmap")
    rig = _rig()
    ours = tmp_path / "ours"
    ours.mkdir()
    for name, data in rx.write_colmap_text(rig).items():
        (ours / name).write_bytes(data)
    _close(rig, _from_pycolmap(pycolmap.Reconstruction(str(ours))), 1e-12)

    rec = pycolmap.Reconstruction()
    for i, (cid, c) in enumerate(rig["cameras"].items(), start=1):
        K, d = np.asarray(c["K"]), c["dist"]
        params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, *d[:4], d[4], 0.0, 0.0, 0.0]
        W, H = c["image_size"]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="FULL_OPENCV", width=W, height=H, params=params,
                                                        camera_id=i))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{cid}.png", camera_id=i, image_id=i),
                                         pycolmap.Rigid3d(np.c_[c["R"], c["t"]]))
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    rec.write_text(str(theirs))
    back = rx.read_colmap_text((theirs / "cameras.txt").read_bytes(), (theirs / "images.txt").read_bytes())
    assert list(back["cameras"]) == list(rig["cameras"])
    _close(rig, back, 1e-12)
