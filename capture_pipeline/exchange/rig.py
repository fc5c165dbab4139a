"""Rig files: the project's rig.json, COLMAP text models, OpenCV YAML, Metashape XML.

A rig in memory is the rig.json document (schema "rig" v1)::

    {"units": "mm", "cameras": {cam_id: {"image_size": [W, H], "K": 3x3, "dist": [k1, k2, p1, p2, k3],
        "R": 3x3, "t": [3], "colour_matrix": 3x4, "rms_px": float|None, "uncertainty_px": float|None}}}

with world-to-camera extrinsics (``x_cam = R x_world + t``, mm) and OpenCV pixel
coordinates (pixel centres at integers).  Writers return bytes; readers take bytes
(and a ``where`` naming the origin for error messages) and raise InputError.

Conventions of the other tools, converted here:
- COLMAP (cameras.txt / images.txt): principal point in coordinates whose pixel centres
  sit at +0.5 (``cx_colmap = cx_opencv + 0.5``); ``images.txt`` holds world-to-camera
  quaternions (w, x, y, z) and translations, as ours.  Model OPENCV (fx, fy, cx, cy,
  k1, k2, p1, p2) when k3 is 0, else FULL_OPENCV with k4..k6 = 0 (the same function).
- Metashape (cameras.xml): one focal ``f`` (= fy) plus affinity ``b1`` (fx - fy);
  ``cx, cy`` offsets from the image centre in corner-origin pixels
  (``cx_opencv = W/2 + cx - 0.5``); tangential terms swapped (``P1 = p2``, ``P2 = p1``);
  camera ``transform`` is camera-to-chunk, the chunk ``transform`` chunk-to-world with
  a scale; Metashape's camera axes are OpenCV's.  Lengths are converted by ``units_mm``.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import cv2
import numpy as np

from capture_pipeline.errors import InputError

IDENTITY_COLOUR = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]]


# ---------------------------------------------------------------- rig.json

def camera_entry(image_size, K, dist, R, t, colour_matrix=None, rms_px=None, uncertainty_px=None) -> dict:
    """One camera of a rig document, as plain JSON types."""
    d = np.zeros(5)
    dd = np.asarray(dist, np.float64).ravel()
    d[:min(5, dd.size)] = dd[:5]
    M = IDENTITY_COLOUR if colour_matrix is None else np.asarray(colour_matrix, np.float64).tolist()
    return {"image_size": [int(image_size[0]), int(image_size[1])],
            "K": np.asarray(K, np.float64).tolist(), "dist": d.tolist(),
            "R": np.asarray(R, np.float64).tolist(), "t": np.asarray(t, np.float64).ravel().tolist(),
            "colour_matrix": M,
            "rms_px": None if rms_px is None else float(rms_px),
            "uncertainty_px": None if uncertainty_px is None else float(uncertainty_px)}


def validate_rig(rig: dict, where: str) -> dict:
    """Check a rig document's structure and shapes; returns it."""
    if not isinstance(rig, dict) or not isinstance(rig.get("cameras"), dict) or not rig["cameras"]:
        raise InputError(f"{where}: expected an object with a non-empty 'cameras' object")
    if rig.get("units", "mm") != "mm":
        raise InputError(f"{where}: units must be 'mm', found {rig.get('units')!r}")
    shapes = {"image_size": (2,), "K": (3, 3), "dist": (5,), "R": (3, 3), "t": (3,), "colour_matrix": (3, 4)}
    for cid, cam in rig["cameras"].items():
        if not isinstance(cam, dict):
            raise InputError(f"{where}: camera {cid}: expected an object, found {type(cam).__name__}")
        for key, shape in shapes.items():
            if key not in cam:
                raise InputError(f"{where}: camera {cid}: missing '{key}'")
            try:
                a = np.asarray(cam[key], np.float64)
            except (TypeError, ValueError):
                raise InputError(f"{where}: camera {cid}: '{key}' is not numeric") from None
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise InputError(f"{where}: camera {cid}: '{key}' must be finite with shape {shape}, found {a.shape}")
        R = np.asarray(cam["R"], np.float64)
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise InputError(f"{where}: camera {cid}: 'R' is not a rotation matrix")
    return rig


def write_rig_json(rig: dict) -> bytes:
    return json.dumps(validate_rig(rig, "rig"), sort_keys=True, indent=1).encode()


def read_rig_json(data: bytes, where: str = "rig.json") -> dict:
    try:
        rig = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{where}: not valid JSON ({exc})") from None
    rig = validate_rig(rig, where)
    rig.setdefault("units", "mm")
    for cam in rig["cameras"].values():
        cam.setdefault("rms_px", None)
        cam.setdefault("uncertainty_px", None)
    return rig


# ---------------------------------------------------------------- COLMAP text

def _quat_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    R = np.asarray(R, np.float64)
    q = np.empty(4)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q[:] = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _R_from_quat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _g(v: float) -> str:
    return repr(float(v))


def write_colmap_text(rig: dict) -> dict[str, bytes]:
    """``{"cameras.txt", "images.txt", "points3D.txt"}`` -> bytes; camera/image ids are
    1-based in the rig's camera order; image names are ``<cam_id>.png``."""
    validate_rig(rig, "rig")
    cams = ["# Camera list with one line of data per camera:",
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
            f"# Number of cameras: {len(rig['cameras'])}"]
    imgs = ["# Image list with two lines of data per image:",
            "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
            "#   POINTS2D[] as (X, Y, POINT3D_ID)",
            f"# Number of images: {len(rig['cameras'])}, mean observations per image: 0"]
    for i, (cid, c) in enumerate(rig["cameras"].items(), start=1):
        K, d = np.asarray(c["K"]), np.asarray(c["dist"], np.float64)
        W, H = c["image_size"]
        if abs(K[0, 1]) > 1e-12:
            raise ValueError(f"camera {cid}: COLMAP cannot hold a skewed K")
        base = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, d[0], d[1], d[2], d[3]]
        if d[4] == 0.0:
            model, params = "OPENCV", base
        else:
            model, params = "FULL_OPENCV", base + [d[4], 0.0, 0.0, 0.0]
        cams.append(" ".join([str(i), model, str(int(W)), str(int(H))] + [_g(p) for p in params]))
        q = _quat_from_R(c["R"])
        imgs.append(" ".join([str(i)] + [_g(v) for v in q] + [_g(v) for v in c["t"]] + [str(i), f"{cid}.png"]))
        imgs.append("")
    pts = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           "# Number of points: 0, mean track length: 0"]
    return {"cameras.txt": ("\n".join(cams) + "\n").encode(),
            "images.txt": ("\n".join(imgs) + "\n").encode(),
            "points3D.txt": ("\n".join(pts) + "\n").encode()}


_COLMAP_MODELS = {  # name -> function(params) -> (fx, fy, cx, cy, dist5) in COLMAP pixel coords
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], [0, 0, 0, 0, 0])),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], [0, 0, 0, 0, 0])),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], [p[3], 0, 0, 0, 0])),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0, 0, 0])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7], 0])),
    "FULL_OPENCV": (12, lambda p: (p[0], p[1], p[2], p[3], [p[4], p[5], p[6], p[7], p[8]])),
}


def _data_lines(text: str) -> list[tuple[int, str]]:
    return [(n, ln) for n, ln in enumerate(text.splitlines(), start=1) if ln.strip() and not ln.startswith("#")]


def read_colmap_text(cameras_txt: bytes, images_txt: bytes, where: str = "colmap",
                     units_mm: float = 1.0) -> dict:
    """A COLMAP text model -> rig document.  One rig camera per image, named after the
    image (its file name without extension and directories' slashes kept), its
    translation scaled by ``units_mm`` (mm per model unit)."""
    intr = {}
    for n, ln in _data_lines(cameras_txt.decode("utf-8", "replace")):
        f = ln.split()
        try:
            cid, model, W, H = int(f[0]), f[1], int(f[2]), int(f[3])
            params = [float(v) for v in f[4:]]
        except (IndexError, ValueError):
            raise InputError(f"{where}/cameras.txt line {n}: expected 'ID MODEL W H PARAMS...'") from None
        if model not in _COLMAP_MODELS:
            raise InputError(f"{where}/cameras.txt line {n}: camera model {model} is not representable "
                             f"in the OpenCV 5-term model; expected one of {sorted(_COLMAP_MODELS)}")
        npar, conv = _COLMAP_MODELS[model]
        if len(params) != npar:
            raise InputError(f"{where}/cameras.txt line {n}: {model} takes {npar} parameters, found {len(params)}")
        if model == "FULL_OPENCV" and any(abs(v) > 0 for v in params[9:]):
            raise InputError(f"{where}/cameras.txt line {n}: FULL_OPENCV k4..k6 must be 0 for the OpenCV 5-term model")
        fx, fy, cx, cy, d = conv(params)
        intr[cid] = ((W, H), np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]]), d)
    lines = images_txt.decode("utf-8", "replace").splitlines()
    rig = {"units": "mm", "cameras": {}}
    k = 0
    while k < len(lines):
        ln = lines[k]
        if not ln.strip() or ln.startswith("#"):
            k += 1
            continue
        f = ln.split()
        try:
            q = [float(v) for v in f[1:5]]
            t = [float(v) * units_mm for v in f[5:8]]
            cam_id = int(f[8])
            name = " ".join(f[9:])
        except (IndexError, ValueError):
            raise InputError(f"{where}/images.txt line {k + 1}: "
                             "expected 'ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'") from None
        if cam_id not in intr:
            raise InputError(f"{where}/images.txt line {k + 1}: camera id {cam_id} is not in cameras.txt")
        label = name.rsplit(".", 1)[0] if "." in name.rsplit("/", 1)[-1] else name
        if label in rig["cameras"]:
            raise InputError(f"{where}/images.txt line {k + 1}: image name {name!r} appears twice")
        size, K, d = intr[cam_id]
        rig["cameras"][label] = camera_entry(size, K, d, _R_from_quat(q), t)
        k += 2  # the POINTS2D line follows (possibly empty)
    if not rig["cameras"]:
        raise InputError(f"{where}/images.txt: no images")
    return rig


# ---------------------------------------------------------------- OpenCV YAML

def write_opencv_yaml(cam: dict) -> bytes:
    """One camera as an OpenCV FileStorage YAML (readable by ``cv2.FileStorage``)."""
    fs = cv2.FileStorage("rig.yml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", int(cam["image_size"][0]))
    fs.write("image_height", int(cam["image_size"][1]))
    fs.write("camera_matrix", np.asarray(cam["K"], np.float64))
    fs.write("distortion_coefficients", np.asarray(cam["dist"], np.float64).reshape(1, 5))
    fs.write("R", np.asarray(cam["R"], np.float64))
    fs.write("t", np.asarray(cam["t"], np.float64).reshape(3, 1))
    fs.write("colour_matrix", np.asarray(cam["colour_matrix"], np.float64))
    if cam.get("rms_px") is not None:
        fs.write("avg_reprojection_error", float(cam["rms_px"]))
    if cam.get("uncertainty_px") is not None:
        fs.write("uncertainty_px", float(cam["uncertainty_px"]))
    fs.write("units", "mm")
    return fs.releaseAndGetString().encode()


def read_opencv_yaml(data: bytes, where: str = "camera.yml") -> dict:
    """An OpenCV calibration YAML/XML (ours, or OpenCV's samples' layout) -> camera entry."""
    try:
        fs = cv2.FileStorage(data.decode("utf-8", "replace"), cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except cv2.error:
        raise InputError(f"{where}: not an OpenCV FileStorage document") from None

    def mat(key, required=True):
        node = fs.getNode(key)
        if node.empty():
            if required:
                raise InputError(f"{where}: missing '{key}'")
            return None
        return np.asarray(node.mat(), np.float64)

    K = mat("camera_matrix")
    d = mat("distortion_coefficients").ravel()
    if K.shape != (3, 3) or d.size not in (4, 5, 8, 12, 14):
        raise InputError(f"{where}: camera_matrix must be 3x3 and distortion_coefficients 4/5/8/12/14 long")
    if d.size > 5 and np.any(d[5:] != 0):
        raise InputError(f"{where}: distortion terms beyond k3 are not supported by the 5-term model")
    W = fs.getNode("image_width").real()
    H = fs.getNode("image_height").real()
    R = mat("R", False)
    t = mat("t", False)
    M = mat("colour_matrix", False)
    rms = fs.getNode("avg_reprojection_error")
    unc = fs.getNode("uncertainty_px")
    return camera_entry((W, H), K, d, np.eye(3) if R is None else R, np.zeros(3) if t is None else t.ravel(),
                        M, None if rms.empty() else rms.real(), None if unc.empty() else unc.real())


# ---------------------------------------------------------------- Metashape XML

def write_metashape_xml(rig: dict, units_mm: float = 1000.0) -> bytes:
    """A Metashape ``cameras.xml`` (one sensor per camera, identity chunk transform;
    chunk units = ``units_mm`` mm, metres by default)."""
    validate_rig(rig, "rig")
    doc = ET.Element("document", version="1.4.0")
    chunk = ET.SubElement(doc, "chunk", label="rig", enabled="true")
    sensors = ET.SubElement(chunk, "sensors", next_id=str(len(rig["cameras"])))
    cameras = ET.SubElement(chunk, "cameras", next_id=str(len(rig["cameras"])), next_group_id="0")
    for i, (cid, c) in enumerate(rig["cameras"].items()):
        W, H = (int(v) for v in c["image_size"])
        K, d = np.asarray(c["K"], np.float64), np.asarray(c["dist"], np.float64)
        s = ET.SubElement(sensors, "sensor", id=str(i), label=cid, type="frame")
        ET.SubElement(s, "resolution", width=str(W), height=str(H))
        cal = ET.SubElement(s, "calibration", type="frame", **{"class": "adjusted"})
        ET.SubElement(cal, "resolution", width=str(W), height=str(H))
        vals = {"f": K[1, 1], "cx": K[0, 2] - W / 2 + 0.5, "cy": K[1, 2] - H / 2 + 0.5,
                "b1": K[0, 0] - K[1, 1], "b2": K[0, 1], "k1": d[0], "k2": d[1], "k3": d[4],
                "p1": d[3], "p2": d[2]}
        for key, v in vals.items():
            ET.SubElement(cal, key).text = _g(v)
        cam = ET.SubElement(cameras, "camera", id=str(i), sensor_id=str(i), label=cid)
        R, t = np.asarray(c["R"], np.float64), np.asarray(c["t"], np.float64)
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ t / units_mm
        ET.SubElement(cam, "transform").text = " ".join(_g(v) for v in T.ravel())
    tr = ET.SubElement(chunk, "transform")
    ET.SubElement(tr, "rotation", locked="true").text = " ".join(_g(v) for v in np.eye(3).ravel())
    ET.SubElement(tr, "translation", locked="true").text = "0 0 0"
    ET.SubElement(tr, "scale", locked="true").text = "1"
    ET.indent(doc)
    return ET.tostring(doc, encoding="utf-8", xml_declaration=True) + b"\n"


def _floats(el, n: int, where: str) -> np.ndarray:
    try:
        v = np.array([float(x) for x in (el.text or "").split()])
    except ValueError:
        raise InputError(f"{where}: expected {n} numbers") from None
    if v.size != n:
        raise InputError(f"{where}: expected {n} numbers, found {v.size}")
    return v


def read_metashape_xml(data: bytes, where: str = "cameras.xml", units_mm: float = 1000.0) -> dict:
    """A Metashape cameras.xml -> rig document (aligned cameras only; chunk transform
    applied, lengths times ``units_mm``)."""
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise InputError(f"{where}: not valid XML ({exc})") from None
    chunk = root.find("chunk") if root.tag == "document" else root
    if chunk is None or chunk.find("sensors") is None or chunk.find("cameras") is None:
        raise InputError(f"{where}: expected <document><chunk> with <sensors> and <cameras>")
    sensors = {}
    for s in chunk.find("sensors").iter("sensor"):
        sid = s.get("id")
        cal = s.find("calibration")
        res = (cal.find("resolution") if cal is not None and cal.find("resolution") is not None
               else s.find("resolution"))
        if cal is None or res is None:
            raise InputError(f"{where}: sensor {s.get('label', sid)} has no calibration/resolution")
        W, H = int(res.get("width")), int(res.get("height"))

        def val(key, default=0.0):
            e = cal.find(key)
            return default if e is None else float(e.text)
        f = val("f", None)
        if f is None:
            raise InputError(f"{where}: sensor {s.get('label', sid)} calibration has no <f>")
        K = np.array([[f + val("b1"), val("b2"), W / 2 + val("cx") - 0.5],
                      [0, f, H / 2 + val("cy") - 0.5], [0, 0, 1.0]])
        if val("k4") != 0.0:
            raise InputError(f"{where}: sensor {s.get('label', sid)}: k4 is not supported by the 5-term model")
        d = [val("k1"), val("k2"), val("p2"), val("p1"), val("k3")]
        sensors[sid] = ((W, H), K, d)
    S = np.eye(4)
    ct = chunk.find("transform")
    if ct is not None:
        Rc = (np.eye(3) if ct.find("rotation") is None
              else _floats(ct.find("rotation"), 9, f"{where}: chunk rotation").reshape(3, 3))
        tc = (np.zeros(3) if ct.find("translation") is None
              else _floats(ct.find("translation"), 3, f"{where}: chunk translation"))
        sc = 1.0 if ct.find("scale") is None else float(ct.find("scale").text)
        S[:3, :3] = sc * Rc
        S[:3, 3] = tc
    rig = {"units": "mm", "cameras": {}}
    for cam in chunk.find("cameras").iter("camera"):
        label = cam.get("label", cam.get("id"))
        tr = cam.find("transform")
        if tr is None:
            continue  # not aligned
        if cam.get("sensor_id") not in sensors:
            raise InputError(f"{where}: camera {label}: sensor_id {cam.get('sensor_id')} has no <sensor>")
        T = S @ _floats(tr, 16, f"{where}: camera {label} transform").reshape(4, 4)
        A = T[:3, :3]
        scale = np.cbrt(np.linalg.det(A))
        Rcw = A / scale  # camera-to-world rotation
        C = T[:3, 3] * units_mm
        R = Rcw.T
        size, K, d = sensors[cam.get("sensor_id")]
        rig["cameras"][label] = camera_entry(size, K, d, R, -R @ C)
    if not rig["cameras"]:
        raise InputError(f"{where}: no aligned cameras (none has a <transform>)")
    return validate_rig(rig, where)


def rig_exports(rig: dict) -> dict[str, tuple[bytes, str]]:
    """Every export of a rig as ``{member name: (bytes, media type)}``: ``rig.json`` is
    stored by the caller; these are ``colmap/{cameras,images,points3D}.txt``,
    ``opencv/<cam>.yml`` and ``metashape/cameras.xml`` (what ``calibrate`` and
    ``import_rig`` both write, so any tool can read either's rig)."""
    out = {f"colmap/{name}": (data, "text/plain") for name, data in write_colmap_text(rig).items()}
    for cam, entry in rig["cameras"].items():
        out[f"opencv/{cam}.yml"] = (write_opencv_yaml(entry), "application/x-yaml")
    out["metashape/cameras.xml"] = (write_metashape_xml(rig), "application/xml")
    return out
