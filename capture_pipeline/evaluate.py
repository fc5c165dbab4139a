"""``capture-pipeline metrics PRED GT``: talking-head metrics on exported datasets.

Two kinds of folder pair (``--kind auto`` tells them apart by GT: a ``vertices_npy/``
folder means vertices, else PNG files mean textures):

* **vertices** (:func:`evaluate_vertices`): GT is the VOCASET layout the export writes
  (what FaceFormer and CodeTalker read): ``vertices_npy/<name>.npy`` float (T, 3V) at
  ``--gt-fps`` (60), ``templates.pkl`` ``{subject: (V, 3)}``, ``regions/lve.txt`` and
  ``regions/fdd.txt`` (lip and upper-face vertex indices, 0-based, comma-separated);
  names ``<subject>_<sentence>`` (the subject is everything before the last ``_``, as
  FaceFormer's loader splits it).  PRED holds ``<name>.npy`` (directly, or under
  ``vertices_npy/``; CodeTalker's ``<name>_condition_<subject>.npy`` is paired with
  ``<name>``), (T, 3V) or (T, V, 3).  Every prediction needs its GT sequence; GT
  sequences without a prediction are not scored.  Coordinates are taken to be mm (the
  export writes the template's units, the project's mm); ``--scale`` multiplies PRED, GT
  and templates into mm (1000 for a metre dataset such as VOCASET itself).
  Frames: a prediction at ``--pred-fps`` is brought to the coarser of the two rates by
  taking every k-th frame (the rates must divide one another; FaceFormer trains on
  VOCASET's 60 FPS meshes as ``[::2]``, 30 FPS), then the overlapping frames are
  compared (the first ``min(T_pred, T_gt)``; CodeTalker cuts the prediction to the GT's
  length).  Lengths may differ by :data:`LENGTH_SLACK` of the longer plus one frame; a
  larger difference is an InputError that names the file and the frame rate the
  prediction's length implies (a 30 FPS prediction against 60 FPS GT is never compared).
  Per sequence LVE (mm^2), MVE (mm), FDD (mm^2) (:mod:`capture_pipeline.geometry.dynamics`);
  over the set, as CodeTalker aggregates: LVE and MVE over every compared frame pooled,
  FDD the mean of the per-sequence values.  Also in metres (m^2 = mm^2 x 1e-6) and in
  CodeTalker's table units (LVE x 1e-4 m^2, FDD x 1e-5 m^2).
* **textures** (:func:`evaluate_textures`): every ``*.png`` under PRED (any depth, e.g.
  TexTalker's ``<ID>/Textures_512/<f>/face.png``) is paired with GT's file at the same
  relative path; 8-bit sRGB codes / 255, RGB (alpha dropped; grey stays grey); PSNR (dB,
  peak 1) and SSIM (Wang et al. 2004, Gaussian window, ``capture_pipeline.imaging.metrics``;
  the mean away from the 5-pixel border, i.e. ``skimage.metrics.structural_similarity(
  gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1)``) per
  pair, their means per first path component (the TexTalker ID) and over all.

Bad input is one-line InputError naming the file; :func:`capture_pipeline.engine.cli.main`
turns it into exit code 2.  docs/metrics.md has the definitions and sources.
"""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from capture_pipeline.engine.cli import _echo, app
from capture_pipeline.errors import ConfigError, InputError
from capture_pipeline.geometry import dynamics

#: The frame rate of the VOCASET layout's vertices (VOCASET's capture rate; our export's).
GT_FPS = 60.0

#: How much a prediction's length may differ from its ground truth's (fraction of the
#: longer, plus one frame) before it is an error: models that derive the frame count from
#: the audio (FaceFormer, CodeTalker) miss the capture's by a few frames; a frame-rate
#: mismatch (30 vs 60 FPS) is a factor of 2.
LENGTH_SLACK = 0.10

#: The border SSIM's mean leaves out (half the 11-tap Gaussian window), as scikit-image does.
SSIM_BORDER = 5

_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # how Python 3 writes bytes (an array's buffer) at protocol 2
}


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles dicts of numpy arrays and nothing else (a pickle can run any code)."""

    def find_class(self, module, name):
        if (module, name) in _NUMPY_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"it holds a {module}.{name} object")


# ------------------------------------------------------------------ reading the layout

def read_templates(path: Path) -> dict[str, np.ndarray]:
    """``templates.pkl`` -> ``{subject: (V, 3) float64}`` (Python 2 pickles read as latin-1,
    as CodeTalker does; only numpy arrays are unpickled)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            obj = _ArrayUnpickler(f, encoding="latin1").load()
    except FileNotFoundError:
        raise InputError(f"{path}: missing (the VOCASET layout's {{subject: (V, 3)}} templates)") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, OSError) as e:
        raise InputError(f"{path}: not a readable templates pickle ({e}); expected {{subject: (V, 3) array}}") \
            from None
    if not isinstance(obj, dict) or not obj:
        raise InputError(f"{path}: holds a {type(obj).__name__}, expected a non-empty {{subject: (V, 3) array}}")
    out = {}
    for k, v in obj.items():
        a = np.asarray(v)
        if not isinstance(k, str) or a.size == 0 or a.size % 3 or not np.issubdtype(a.dtype, np.number):
            raise InputError(f"{path}: template {k!r} is {a.dtype} {a.shape}, expected a (V, 3) float array")
        out[k] = a.reshape(-1, 3).astype(np.float64)
    return out


def read_region(path: Path, n_vertices: int) -> np.ndarray:
    """``regions/<region>.txt``: 0-based vertex indices separated by commas -> (n,) int64."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: missing (0-based vertex indices, \", \"-separated)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read it ({e})") from None
    parts = [p.strip() for p in text.split(",")]
    if parts and parts[-1] == "":
        parts = parts[:-1]
    try:
        idx = np.array([int(p) for p in parts], dtype=np.int64)
    except ValueError:
        bad = next(p for p in parts if not p.lstrip("-").isdigit())
        raise InputError(f"{path}: {bad[:20]!r} is not a vertex index (expected integers separated by \", \")") \
            from None
    if idx.size == 0:
        raise InputError(f"{path}: no vertex indices")
    if idx.min() < 0 or idx.max() >= n_vertices:
        raise InputError(f"{path}: vertex indices must lie in [0, {n_vertices}) (the templates' vertex count), "
                         f"found [{idx.min()}, {idx.max()}]")
    return idx


def read_sequence(path: Path, n_vertices: int, what: str) -> np.ndarray:
    """A ``(T, 3V)`` or ``(T, V, 3)`` .npy -> ``(T, V, 3)`` float64, V checked."""
    path = Path(path)
    try:
        a = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(f"{path}: missing ({what})") from None
    except (ValueError, OSError, EOFError) as e:
        raise InputError(f"{path}: not a readable .npy array ({e})") from None
    if not np.issubdtype(a.dtype, np.floating) or a.ndim not in (2, 3) or len(a) == 0:
        raise InputError(f"{path}: {a.dtype} {a.shape}, expected float (T, 3V) or (T, V, 3) vertices with T >= 1")
    if a.ndim == 3 and a.shape[2] != 3 or a.ndim == 2 and a.shape[1] % 3:
        raise InputError(f"{path}: shape {a.shape} is not (T, 3V) or (T, V, 3)")
    a = a.reshape(len(a), -1, 3)
    if a.shape[1] != n_vertices:
        raise InputError(f"{path}: {a.shape[1]} vertices a frame, expected {n_vertices} ({what})")
    bad = ~np.isfinite(a).all(axis=(1, 2))
    if bad.any():
        raise InputError(f"{path}: frame {int(np.argmax(bad))} holds a non-finite coordinate")
    return a.astype(np.float64)


def subject_of(name: str) -> str:
    """``<subject>_<sentence>`` -> ``<subject>`` (FaceFormer's loader: all before the last ``_``)."""
    return name.rsplit("_", 1)[0] if "_" in name else name


def prediction_files(pred_dir: Path) -> list[Path]:
    """PRED's ``.npy`` predictions (under ``vertices_npy/`` when PRED has it), by name."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise InputError(f"{pred_dir}: not a folder (PRED: <name>.npy predictions)")
    sub = pred_dir / "vertices_npy"
    root = sub if sub.is_dir() else pred_dir
    files = sorted(p for p in root.glob("*.npy") if p.is_file() and not p.name.startswith("."))
    if not files:
        raise InputError(f"{root}: no <name>.npy predictions")
    return files


def _gt_name(pred: Path, gt_vertices: Path) -> str:
    name = pred.stem
    if (gt_vertices / f"{name}.npy").is_file():
        return name
    if "_condition_" in name:  # CodeTalker / FaceFormer: <name>_condition_<training subject>.npy
        base = name.rsplit("_condition_", 1)[0]
        if (gt_vertices / f"{base}.npy").is_file():
            return base
    raise InputError(f"{gt_vertices / (name + '.npy')}: missing (the ground truth of the prediction {pred})")


def _frame_steps(pred_fps: float, gt_fps: float) -> tuple[int, int, float]:
    """(pred step, GT step, compared FPS): the finer sequence keeps every k-th frame."""
    for flag, v in (("--pred-fps", pred_fps), ("--gt-fps", gt_fps)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"metrics: {flag} must be a positive frame rate, got {v}")
    hi, lo = max(pred_fps, gt_fps), min(pred_fps, gt_fps)
    k = round(hi / lo)
    if abs(hi / lo - k) > 1e-6:
        raise ConfigError(f"metrics: --pred-fps {pred_fps:g} and --gt-fps {gt_fps:g} must divide one another "
                          f"(the finer sequence is compared at every k-th frame)")
    return (k, 1, lo) if pred_fps > gt_fps else (1, k, lo)


def _check_lengths(pred_file: Path, gt_file: Path, tp_raw: int, tg_raw: int, tp: int, tg: int,
                   pred_fps: float, gt_fps: float) -> None:
    if abs(tp - tg) <= LENGTH_SLACK * max(tp, tg) + 1:
        return
    implied = tp_raw / tg_raw * gt_fps  # the prediction's rate if it spans the GT's duration
    r = max(implied, gt_fps) / min(implied, gt_fps)
    hint = f"; if it is {implied:.0f} FPS pass --pred-fps {implied:.0f}" if round(r) > 1 and abs(r - round(r)) < 0.15 \
        else ""
    raise InputError(f"{pred_file}: {tp_raw} frames at --pred-fps {pred_fps:g} against {tg_raw} at {gt_fps:g} FPS "
                     f"in {gt_file}: its length says {implied:.1f} FPS, not {pred_fps:g} (lengths may differ by "
                     f"{LENGTH_SLACK:.0%} + 1 frame){hint}")


def evaluate_vertices(pred_dir: Path, gt_dir: Path, scale: float = 1.0, pred_fps: float = GT_FPS,
                      gt_fps: float = GT_FPS) -> dict:
    """LVE, MVE and FDD of every prediction in ``pred_dir`` against the VOCASET-layout
    ``gt_dir``: ``{"kind", "units", "settings", "sequences": [...], "mean", "mean_m",
    "codetalker"}`` (see the module docstring for pairing, frames and aggregation)."""
    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    if not (math.isfinite(scale) and scale > 0):
        raise ConfigError(f"metrics: --scale must be a positive factor to mm, got {scale}")
    kp, kg, fps = _frame_steps(pred_fps, gt_fps)
    gt_vertices = gt_dir / "vertices_npy"
    if not gt_vertices.is_dir():
        raise InputError(f"{gt_vertices}: missing (GT must be the VOCASET layout: vertices_npy/, templates.pkl, "
                         f"regions/)")
    templates = read_templates(gt_dir / "templates.pkl")
    sizes = {len(t) for t in templates.values()}
    if len(sizes) != 1:
        raise InputError(f"{gt_dir / 'templates.pkl'}: templates of {sorted(sizes)} vertices, expected one topology")
    n_v = sizes.pop()
    lips = read_region(gt_dir / "regions" / "lve.txt", n_v)
    upper = read_region(gt_dir / "regions" / "fdd.txt", n_v)
    rows, lip_frames, vertex_frames = [], [], []
    for pf in prediction_files(pred_dir):
        name = _gt_name(pf, gt_vertices)
        gf = gt_vertices / f"{name}.npy"
        subject = subject_of(name)
        if subject not in templates:
            raise InputError(f"{gt_dir / 'templates.pkl'}: no template for subject {subject!r} (of {gf.name})")
        gt_raw = read_sequence(gf, n_v, f"the templates' vertex count, {gt_dir / 'templates.pkl'}")
        pred_raw = read_sequence(pf, n_v, f"the ground truth's, {gf}")
        p, g = pred_raw[::kp], gt_raw[::kg]
        _check_lengths(pf, gf, len(pred_raw), len(gt_raw), len(p), len(g), pred_fps, gt_fps)
        t = min(len(p), len(g))
        p, g = p[:t] * scale, g[:t] * scale
        tpl = templates[subject] * scale
        lip = dynamics.lip_max_sq_error(p, g, lips)
        ve = dynamics.vertex_errors(p, g).mean(axis=1)
        lip_frames.append(lip)
        vertex_frames.append(ve)
        rows.append({"name": pf.stem, "gt": name, "subject": subject, "frames": t, "frames_pred": len(pred_raw),
                     "frames_gt": len(gt_raw), "lve_mm2": float(lip.mean()), "mve_mm": float(ve.mean()),
                     "fdd_mm2": dynamics.fdd(p, g, tpl, upper)})
    lve_mm2 = float(np.concatenate(lip_frames).mean())
    mve_mm = float(np.concatenate(vertex_frames).mean())
    fdd_mm2 = float(np.mean([r["fdd_mm2"] for r in rows]))
    return {
        "kind": "vertices", "units": {"lve": "mm^2", "mve": "mm", "fdd": "mm^2"},
        "settings": {"scale_to_mm": scale, "pred_fps": pred_fps, "gt_fps": gt_fps, "compared_fps": fps,
                     "vertices": n_v, "lip_vertices": int(lips.size), "upper_face_vertices": int(upper.size),
                     "length_slack": LENGTH_SLACK},
        "sequences": rows,
        "mean": {"sequences": len(rows), "frames": int(sum(r["frames"] for r in rows)), "lve_mm2": lve_mm2,
                 "mve_mm": mve_mm, "fdd_mm2": fdd_mm2},
        "mean_m": {"lve_m2": lve_mm2 * 1e-6, "mve_m": mve_mm * 1e-3, "fdd_m2": fdd_mm2 * 1e-6},
        "codetalker": {"lve_x1e-4_m2": lve_mm2 * 1e-6 / 1e-4, "fdd_x1e-5_m2": fdd_mm2 * 1e-6 / 1e-5},
    }


# ------------------------------------------------------------------ textures

def _texture(path: Path) -> np.ndarray:
    from capture_pipeline.exchange.images import read_image

    img = read_image(path)  # InputError "<file>: ..." when unreadable
    if img.dtype != np.uint8:
        raise InputError(f"{path}: a {img.dtype} image, expected 8-bit sRGB")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    elif img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if min(img.shape[:2]) < 2 * SSIM_BORDER + 1:
        raise InputError(f"{path}: {img.shape[1]}x{img.shape[0]} px, expected at least "
                         f"{2 * SSIM_BORDER + 1} px a side (SSIM's window)")
    return img.astype(np.float64) / 255.0


def evaluate_textures(pred_dir: Path, gt_dir: Path) -> dict:
    """PSNR (dB) and SSIM of every PNG under ``pred_dir`` against ``gt_dir``'s file at the
    same relative path: ``{"kind", "images": [...], "groups": {first path part: mean},
    "mean"}``; a PSNR of identical images is ``inf`` (``null`` in JSON)."""
    from capture_pipeline.imaging.metrics import masked_ssim, psnr

    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    for d, what in ((pred_dir, "PRED"), (gt_dir, "GT")):
        if not d.is_dir():
            raise InputError(f"{d}: not a folder ({what}: PNG textures)")
    rels = sorted(p.relative_to(pred_dir).as_posix() for p in pred_dir.rglob("*.png")
                  if p.is_file() and not any(s.startswith(".") for s in p.relative_to(pred_dir).parts))
    if not rels:
        raise InputError(f"{pred_dir}: no .png textures")
    images = []
    for rel in rels:
        gf = gt_dir / rel
        if not gf.is_file():
            raise InputError(f"{gf}: missing (the ground truth of {pred_dir / rel})")
        a, b = _texture(pred_dir / rel), _texture(gf)
        if a.shape != b.shape:
            raise InputError(f"{pred_dir / rel}: {a.shape} (H, W[, C]) after dropping alpha, but {gf} is {b.shape}")
        inner = np.zeros(a.shape[:2], bool)
        inner[SSIM_BORDER:-SSIM_BORDER, SSIM_BORDER:-SSIM_BORDER] = True
        images.append({"path": rel, "psnr_db": psnr(a, b, peak=1.0), "ssim": masked_ssim(a, b, inner, 1.0)})

    def mean(rows):
        return {"images": len(rows), "psnr_db": float(np.mean([r["psnr_db"] for r in rows])),
                "ssim": float(np.mean([r["ssim"] for r in rows]))}

    groups: dict[str, list] = {}
    for r in images:
        parts = r["path"].split("/")
        if len(parts) > 1:
            groups.setdefault(parts[0], []).append(r)
    return {"kind": "textures", "units": {"psnr": "dB (8-bit sRGB codes / 255, peak 1)", "ssim": "1"},
            "images": images, "groups": {k: mean(v) for k, v in groups.items()}, "mean": mean(images)}


# ------------------------------------------------------------------ the command

def detect_kind(gt_dir: Path) -> str:
    """``vertices`` when GT has ``vertices_npy/``, else ``textures`` when it holds PNGs."""
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise InputError(f"{gt_dir}: not a folder (GT)")
    if (gt_dir / "vertices_npy").is_dir():
        return "vertices"
    if next(gt_dir.rglob("*.png"), None) is not None:
        return "textures"
    raise InputError(f"{gt_dir}: neither a VOCASET-layout folder (vertices_npy/) nor a folder of PNG textures")


def _num(v: float, fmt: str) -> str:
    return "inf" if v == float("inf") else format(v, fmt)


def format_table(result: dict) -> str:
    """The result as a plain-text table (one row per sequence or image, then the means)."""
    if result["kind"] == "vertices":
        w = max([8] + [len(r["name"]) for r in result["sequences"]])
        lines = [f"{'sequence':<{w}}  {'frames':>6}  {'LVE mm^2':>10}  {'MVE mm':>8}  {'FDD mm^2':>10}"]
        for r in result["sequences"]:
            lines.append(f"{r['name']:<{w}}  {r['frames']:>6}  {r['lve_mm2']:>10.4f}  {r['mve_mm']:>8.4f}  "
                         f"{r['fdd_mm2']:>10.4f}")
        m, c = result["mean"], result["codetalker"]
        lines.append(f"{'mean':<{w}}  {m['frames']:>6}  {m['lve_mm2']:>10.4f}  {m['mve_mm']:>8.4f}  "
                     f"{m['fdd_mm2']:>10.4f}")
        lines.append(f"(LVE, MVE over all {m['frames']} frames; FDD over {m['sequences']} sequences; "
                     f"CodeTalker units: LVE {c['lve_x1e-4_m2']:.4f} x1e-4 m^2, FDD {c['fdd_x1e-5_m2']:.4f} x1e-5 m^2)")
        return "\n".join(lines)
    w = max([5] + [len(r["path"]) for r in result["images"]])
    lines = [f"{'image':<{w}}  {'PSNR dB':>8}  {'SSIM':>7}"]
    for r in result["images"]:
        lines.append(f"{r['path']:<{w}}  {_num(r['psnr_db'], '8.3f'):>8}  {r['ssim']:>7.4f}")
    for k, g in result["groups"].items():
        lines.append(f"{'mean ' + k:<{w}}  {_num(g['psnr_db'], '8.3f'):>8}  {g['ssim']:>7.4f}")
    m = result["mean"]
    lines.append(f"{'mean':<{w}}  {_num(m['psnr_db'], '8.3f'):>8}  {m['ssim']:>7.4f}  ({m['images']} images)")
    return "\n".join(lines)


def _finite(obj):
    """JSON has no infinity: non-finite floats become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def to_json(result: dict) -> str:
    """The result as JSON text (infinite PSNR as null; same result, same bytes)."""
    return json.dumps(_finite(result), indent=2, allow_nan=False) + "\n"


@app.command()
def metrics(pred: Path = typer.Argument(..., help="predictions: <name>.npy (or vertices_npy/), or PNG textures"),
            gt: Path = typer.Argument(..., help="ground truth: a VOCASET-layout folder, or PNG textures"),
            json_out: Optional[Path] = typer.Option(None, "--json", help="write the result as JSON here"),
            kind: str = typer.Option("auto", help="auto | vertices | textures (auto: vertices when GT has "
                                     "vertices_npy/)"),
            scale: float = typer.Option(1.0, help="factor taking the vertex coordinates to mm (1: the export's "
                                        "mm; 1000: metres)"),
            pred_fps: float = typer.Option(GT_FPS, "--pred-fps", help="the predictions' frame rate"),
            gt_fps: float = typer.Option(GT_FPS, "--gt-fps", help="the ground truth's frame rate")):
    """LVE, MVE and FDD of predicted vertex sequences, or PSNR and SSIM of textures, against
    ground truth (docs/metrics.md)."""
    if kind not in ("auto", "vertices", "textures"):
        raise ConfigError(f"metrics: --kind must be auto, vertices or textures, got {kind!r}")
    if kind == "auto":
        kind = detect_kind(gt)
    if kind == "vertices":
        result = evaluate_vertices(pred, gt, scale=scale, pred_fps=pred_fps, gt_fps=gt_fps)
    else:
        result = evaluate_textures(pred, gt)
    _echo(format_table(result))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(to_json(result))
