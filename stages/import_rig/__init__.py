"""import_rig: an existing rig calibration (ours, COLMAP's or Metashape's) -> the ``rig`` artifact.

Input: the raw ``rig_dir`` (a folder, or one file) holding one of
- ``rig.json``: the project's rig document (what ``calibrate`` writes; schema "rig" v1),
  or the synthetic rig's ground truth (gt/rig.json: a colour *response* instead of a
  ``colour_matrix``, inverted here into the correction);
- a COLMAP text model: ``cameras.txt`` + ``images.txt`` (at the top, under ``colmap/``
  or ``sparse/0/``; what ``calibrate --out`` exports under ``colmap/``), one rig camera
  per image, translations times ``colmap_units_mm``;
- a Metashape ``cameras.xml`` (Tools > Export Cameras; at the top or under
  ``metashape/``), aligned cameras only, chunk units times ``metashape_units_mm``.

Output (schema ``rig`` v1, the same as ``calibrate``'s, so that ``texture`` takes either):
``rig.json`` (per camera ``image_size [W, H]``, ``K (3, 3)`` px, ``dist [k1, k2, p1, p2,
k3]``, ``R (3, 3)``, ``t (3,)`` mm world-to-camera, ``colour_matrix (3, 4)``, identity
when the source has none, ``rms_px`` / ``uncertainty_px`` when known) and the same
exports (``colmap/*.txt``, ``opencv/<cam>.yml``, ``metashape/cameras.xml``); attrs
``cameras``, ``resolution`` (when all cameras share one), ``units``, ``source``.
Conversions between the tools' conventions live in
:mod:`capture_pipeline.exchange.rig`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Raw, Result, Stage, field_doc
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.exchange import rig as rigio

VERSION = "1"
FORMATS = ("auto", "rig_json", "colmap", "metashape")
_COLMAP_DIRS = ("", "colmap/", "sparse/0/", "sparse/")
_METASHAPE_DIRS = ("", "metashape/")


@dataclass(frozen=True)
class Config:
    """import_rig options."""

    format: str = field_doc("auto", "rig_json, colmap, metashape, or auto (the first found, in that order)")
    colmap_units_mm: float = field_doc(1.0, "millimetres per COLMAP model unit (1000 for a model in metres)")
    metashape_units_mm: float = field_doc(1000.0, "millimetres per Metashape chunk unit (metres: 1000)")


def _find(folder, cfg: Config) -> tuple[str, dict[str, str]]:
    """Which format the folder holds and the files to read."""
    files = set(folder.files())
    found: list[tuple[str, dict[str, str]]] = []
    if "rig.json" in files:
        found.append(("rig_json", {"rig": "rig.json"}))
    for d in _COLMAP_DIRS:
        if f"{d}cameras.txt" in files and f"{d}images.txt" in files:
            found.append(("colmap", {"cameras": f"{d}cameras.txt", "images": f"{d}images.txt"}))
            break
    for d in _METASHAPE_DIRS:
        if f"{d}cameras.xml" in files:
            found.append(("metashape", {"xml": f"{d}cameras.xml"}))
            break
    if cfg.format == "auto":
        if not found:
            raise InputError(f"{folder.location}: no rig found: expected rig.json, a COLMAP text model "
                             f"(cameras.txt + images.txt, at the top or under colmap/ or sparse/0/) "
                             f"or a Metashape cameras.xml")
        return found[0]
    for fmt, paths in found:
        if fmt == cfg.format:
            return fmt, paths
    want = {"rig_json": "rig.json", "colmap": "cameras.txt + images.txt",
            "metashape": "cameras.xml"}[cfg.format]
    raise InputError(f"{folder.location}: import_rig.format is {cfg.format!r} but no {want} is there")


def correction_from_response(response, where: str) -> list:
    """The 3x4 colour correction undoing a camera's colour *response* ``y = gains * (M @ x)
    + black_level`` (how the synthetic rig's ground truth, gt/rig.json, describes a
    camera): ``x = (diag(gains) M)^-1 (y - black_level)``.  No response: identity."""
    if response is None:
        return rigio.IDENTITY_COLOUR
    try:
        M = np.asarray(response["matrix"], np.float64).reshape(3, 3)
        g = np.asarray(response.get("gains", [1.0, 1.0, 1.0]), np.float64).reshape(3)
        b = float(response.get("black_level", 0.0))
        A = np.linalg.inv(np.diag(g) @ M)
    except (KeyError, TypeError, ValueError, AttributeError, np.linalg.LinAlgError) as exc:
        raise InputError(f"{where}: 'colour' must be {{matrix 3x3 invertible, gains [3], black_level}} "
                         f"({exc})") from None
    return np.c_[A, -A @ np.full(3, b)].tolist()


def _colmap_names(rig: dict) -> dict:
    """COLMAP names images, not cameras: ``cam00/000000`` (an image under a camera's
    folder) becomes camera ``cam00`` when every image sits in a distinct first folder,
    else the image's path without extension is kept."""
    labels = list(rig["cameras"])
    firsts = [lb.split("/", 1)[0] for lb in labels]
    if all("/" in lb for lb in labels) and len(set(firsts)) == len(firsts):
        rig["cameras"] = {f: rig["cameras"][lb] for f, lb in zip(firsts, labels)}
    return rig


def read_rig(folder, cfg: Config) -> tuple[dict, str, str]:
    """-> (rig document, format, file(s) read)."""
    fmt, paths = _find(folder, cfg)
    loc = folder.location
    if fmt == "rig_json":
        where = f"{loc}/{paths['rig']}"
        try:
            doc = json.loads(folder.read_bytes(paths["rig"]))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"{where}: not valid JSON ({exc})") from None
        if isinstance(doc, dict) and isinstance(doc.get("cameras"), dict):
            for cid, c in doc["cameras"].items():
                if isinstance(c, dict) and c.get("colour_matrix") is None:
                    c["colour_matrix"] = correction_from_response(c.get("colour"), f"{where}: camera {cid}")
        rig = rigio.validate_rig(doc, where)
    elif fmt == "colmap":
        where = f"{loc}/{paths['cameras'].rpartition('/')[0]}".rstrip("/")
        rig = rigio.read_colmap_text(folder.read_bytes(paths["cameras"]), folder.read_bytes(paths["images"]),
                                     where, units_mm=cfg.colmap_units_mm)
        rig = rigio.validate_rig(_colmap_names(rig), where)
    else:
        rig = rigio.read_metashape_xml(folder.read_bytes(paths["xml"]), f"{loc}/{paths['xml']}",
                                       units_mm=cfg.metashape_units_mm)
    # Keep only the rig document's fields (a rig.json may carry extra keys).
    keys = ("image_size", "K", "dist", "R", "t", "colour_matrix", "rms_px", "uncertainty_px")
    rig = {"units": "mm", "cameras": {cid: {k: c.get(k) for k in keys} for cid, c in rig["cameras"].items()}}
    for cid, c in rig["cameras"].items():
        K = np.asarray(c["K"], np.float64)
        if not (K[0, 0] > 0 and K[1, 1] > 0) or np.any(np.asarray(c["image_size"]) <= 0):
            raise InputError(f"{loc}: camera {cid}: focal lengths and image size must be positive "
                             f"(fx={K[0, 0]:g}, fy={K[1, 1]:g}, size={c['image_size']})")
    return rig, fmt, " + ".join(paths.values())


def run(inputs, config: Config) -> Result:
    if config.format not in FORMATS:
        raise ConfigError(f"import_rig.format: {config.format!r} is not one of {', '.join(FORMATS)}")
    for key in ("colmap_units_mm", "metashape_units_mm"):
        v = getattr(config, key)
        if not (np.isfinite(v) and v > 0):
            raise ConfigError(f"import_rig.{key}: must be a positive number of millimetres, found {v!r}")
    folder = inputs["rig_dir"]
    rig, fmt, src = read_rig(folder, config)
    cams = list(rig["cameras"])
    sizes = {tuple(c["image_size"]) for c in rig["cameras"].values()}
    r = Result(schema="rig")
    r.attrs = {"cameras": cams, "resolution": list(next(iter(sizes))) if len(sizes) == 1 else None,
               "units": "mm", "source": {"format": fmt, "files": src}}
    r.json("rig.json", rig)
    for name, (data, media) in rigio.rig_exports(rig).items():
        r.file(name, data, media)

    centres = np.array([-np.asarray(c["R"]).T @ np.asarray(c["t"]) for c in rig["cameras"].values()])
    r.metric("cameras", len(cams), label=f"cameras imported from {fmt} ({src})", headline=True)
    if len(cams) > 1:
        d = np.linalg.norm(centres[:, None] - centres[None], axis=2)
        r.metric("rig_span_mm", float(d.max()), unit="mm", label="largest distance between camera centres")
    colour = [c for c, v in rig["cameras"].items() if np.allclose(v["colour_matrix"], rigio.IDENTITY_COLOUR)]
    r.metric("identity_colour", len(colour), label="cameras without a colour correction (identity)")
    r.table("cameras", [{"camera": cid, "width": c["image_size"][0], "height": c["image_size"][1],
                         "fx": round(c["K"][0][0], 3), "fy": round(c["K"][1][1], 3),
                         "cx": round(c["K"][0][2], 3), "cy": round(c["K"][1][2], 3),
                         "k1": round(c["dist"][0], 6), "centre_mm": [round(float(v), 2) for v in centres[i]]}
                        for i, (cid, c) in enumerate(rig["cameras"].items())],
            caption=f"imported rig ({fmt}: {src})")
    from capture_pipeline.report import figures as rep

    extr = [(np.asarray(c["R"]), np.asarray(c["t"])) for c in rig["cameras"].values()]
    r.figure("rig_3d", rep.rig_3d(cams, extr, [np.asarray(c["K"]) for c in rig["cameras"].values()],
                                  [tuple(c["image_size"]) for c in rig["cameras"].values()], np.zeros((0, 4, 3)),
                                  frustum_mm=0.15 * float(np.ptp(centres, axis=0).max() or 1000.0)),
             caption="imported camera frusta (world mm)")
    return r


STAGE = register(Stage(name="import_rig", level="rig", inputs=(Raw("rig_dir"),), config=Config,
                       version=VERSION, run=run, module=__name__,
                       doc="an existing rig (rig.json, COLMAP text model or Metashape cameras.xml) as the rig "
                           "artifact"))
