"""The texture stage's QA: the QA frame's seam and interior measures and crops (made in
the chunk, while its planes are in memory), and the report's metrics and figures (made in
``finalize`` from the chunks' members; docs/texture.md, "QA report")."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import InputError
from capture_pipeline.geometry.texel_map import TexelMap
from stages.texture.frame import Layout

if TYPE_CHECKING:
    from capture_pipeline.schemas.mesh_sequence import MeshSequence


def island_mask(tm: TexelMap, size: int, inside_only: bool = False,
                layout: Layout | None = None) -> np.ndarray:
    """``(size, size)`` bool: pixels of a ``size`` grid that are mostly island (and, unless
    ``inside_only``, gutter) texels.  With the map's ``layout`` and ``size`` dividing the
    resolution: block counts of its dense mask (the same answer as the area average)."""
    R = tm.resolution
    if layout is not None and R % size == 0:
        m = layout.inside
        if not inside_only:
            m = m.copy()
            m.reshape(-1)[layout.gut_texel] = 1
        k = R // size
        counts = m.reshape(R, size, k).sum(axis=2, dtype=np.int32).reshape(size, k, size).sum(axis=1)
        return counts * 2 > k * k
    dense = np.zeros(R * R, dtype=np.float32)
    dense[np.asarray(tm.texel)] = np.asarray(tm.inside, np.float32) if inside_only else 1.0
    if size == R:
        return dense.reshape(R, R) > 0.5
    return cv2.resize(dense.reshape(R, R), (size, size), interpolation=cv2.INTER_AREA) > 0.5



def above(alpha: np.ndarray, x: float) -> np.ndarray:
    """``alpha > x`` for half-float coverage (>= 0, whose bit patterns order as the values
    do): one uint16 compare against the smallest half above ``x`` (numpy's float16
    compare converts every texel)."""
    thr = np.float16(x)
    if thr <= x:
        thr = np.nextafter(thr, np.float16(np.inf))
    return alpha.view(np.uint16) >= thr.view(np.uint16)


def finite_json(v):
    """``v`` with every float that is not finite (NaN, +-inf) replaced by None, through
    dicts, lists and tuples (JSON has no NaN or infinity; numpy scalars become Python's)."""
    if isinstance(v, dict):
        return {k: finite_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [finite_json(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if np.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def qa_frame(res: Result, planes: np.ndarray, tm: TexelMap, inside: np.ndarray,
             ms: MeshSequence, f: int) -> None:
    """Seam and interior steps (``qa/frame.json``) and the 100% crops
    (``qa/crops/<name>.npy``, float16 linear RGB) of the QA frame, from its planes;
    ``inside (R, R)`` bool marks the islands' own texels (not the gutter)."""
    from capture_pipeline.imaging.seams import interior_step, seam_ratio

    R = tm.resolution
    sr = seam_ratio(planes[:3], ms.faces, ms.face_uvs, ms.uvs, owner=tm,
                    vertices=ms.vertices_at(f), weight=planes[3], channels_first=True)
    # every row up to 1K, above that an estimate from every (R / 1024)-th row and the
    # row below it (8 M texel pairs at 8K)
    stride = max(1, R // 1024)
    full = inside & above(planes[3], 0.999)
    step = interior_step(planes[:3], full, channels_first=True, row_stride=stride)
    # a tiny texture or capture can leave no seam sample or no fully covered texel: the
    # measure is then not defined (NaN; inf from overflowing texels), stored as null and shown as not measured
    res.json("qa/frame.json", finite_json({"frame": f, "seam": sr, "interior_step": step}))
    for name, (u, v) in crop_centres(ms.faces, ms.uvs, ms.face_uvs).items():
        res.array(f"qa/crops/{name}.npy", crop(planes, u, v, 256).astype(np.float16),
                  units="linear RGB")



@dataclass
class Gathered:
    """What the QA report reads back from the chunks."""

    n_frames: int
    fsum: np.ndarray | None   # (S, S, 3) float64 sum of the texture over the sequence
    fsq: np.ndarray | None    # (S, S, 3) float64 sum of squares
    stats: np.ndarray         # (S, S, 3) float32 view count, weight sum, coverage of the QA frame
    dominant: np.ndarray      # (S, S) int8 dominant camera of the QA frame
    frame: dict               # the QA frame's qa/frame.json
    crops: dict               # name -> (256, 256, 3) float16 crop of the QA frame
    exr: bytes | None         # the QA frame's EXR (only to compare with ground truth)


def gather(chunks: list, qa: int, want_exr: bool) -> Gathered:
    """The flicker sums over every chunk and the QA frame's stats, dominant camera, seam
    measures, crops and (``want_exr``) EXR from the chunk holding it."""
    n = sum(len(c.array(m)) for c in chunks for m in c.members() if m.startswith("stats/"))
    fsum = fsq = None
    qa_stats = qa_dom = exr = qa_json = None
    crops: dict = {}
    for c in chunks:
        for m in c.members():
            if m.startswith("flicker/"):
                a = c.array(m).astype(np.float64)
                fsum = a[0] if fsum is None else fsum + a[0]
                fsq = a[1] if fsq is None else fsq + a[1]
        start = min(int(m.split("/")[1][:6]) for m in c.members() if m.startswith("stats/"))
        st_name = f"stats/{start:06d}.npy"
        st = c.array(st_name)
        if start <= qa < start + len(st):
            qa_stats = st[qa - start].astype(np.float32)
            qa_dom = c.array(f"dominant/{start:06d}.npy")[qa - start]
            qa_json = c.json("qa/frame.json")
            crops = {m[len("qa/crops/"):-len(".npy")]: c.array(m) for m in sorted(c.members())
                     if m.startswith("qa/crops/")}
            if want_exr and f"textures/{qa:06d}.exr" in c.members():
                exr = c.bytes(f"textures/{qa:06d}.exr")
    return Gathered(n, fsum, fsq, qa_stats, qa_dom, qa_json, crops, exr)


def report(res: Result, g: Gathered, qa: int, tm: TexelMap, lay: Layout, gt_dir=None) -> None:
    """The stage's QA metrics and figures from the gathered chunk members (``gt_dir``:
    the optional ground-truth textures)."""
    from capture_pipeline.exchange.images import decode_image
    from capture_pipeline.exchange.png import encode_png_up as encode_png  # figures: fast
    from capture_pipeline.imaging.colour import to_srgb8
    from capture_pipeline.thresholds import TEXTURE_MIN_OBSERVED, TEXTURE_SEAM_RATIO_MAX

    n, fsum, fsq, qa_stats, qa_json = g.n_frames, g.fsum, g.fsq, g.stats, g.frame
    S = qa_stats.shape[0]
    isl_s = island_mask(tm, S, inside_only=True, layout=lay)
    vc, cov = qa_stats[:, :, 0], qa_stats[:, :, 2]
    res.metric("observed_fraction", float((vc[isl_s] > 0).mean()), threshold=TEXTURE_MIN_OBSERVED,
               compare=">=", label="island texels seen by at least one camera (QA frame)",
               headline=True)
    res.metric("multi_view_fraction", float((vc[isl_s] >= 2).mean()),
               label="island texels seen by two or more cameras (QA frame)")
    res.metric("mean_coverage", float(cov[isl_s].mean()), label="mean alpha over island texels")
    if n > 1:
        mean = fsum / n
        std = np.sqrt(np.maximum(fsq / n - mean ** 2, 0)).mean(axis=2)
        ok = isl_s & (cov > 0.5)
        res.metric("flicker_median", float(np.median(std[ok])) if ok.any() else float("nan"),
                   unit="linear", label="median texel std over the sequence (covered texels)")
        res.figure("flicker", encode_png(colormap(std / max(np.percentile(std[ok], 99), 1e-6)
                                                  if ok.any() else std)),
                   caption="temporal flicker: per-texel std over the sequence (99th pct = white)")
    res.figure("coverage", encode_png(colormap(cov)), caption="coverage (alpha) of the QA frame")
    res.figure("dominant_camera", encode_png(camera_colours(g.dominant)),
               caption="camera with the largest weight per texel (QA frame); black = unseen")
    sr = qa_json["seam"]
    res.metric("seam_ratio", sr["ratio"], threshold=TEXTURE_SEAM_RATIO_MAX,
               label="mean colour step across UV seams / between neighbouring texels "
                     "inside the islands at the seams (fully covered texels, QA frame)",
               headline=True)
    res.metric("seam_step", sr["seam"], unit="linear", label="mean colour step across UV seams")
    res.metric("interior_step", qa_json["interior_step"], unit="linear",
               label="mean step between neighbouring fully covered texels (all islands)")
    for name, img in g.crops.items():
        k = name[len("island"):]
        what = ({"1": "the largest UV island", "2": "the 2nd largest UV island",
                 "3": "the 3rd largest UV island"}.get(k, f"UV island {k}") if name.startswith("island")
                else f"template region {REGION_CROPS.get(name, CHEEK_REGION)}")
        res.figure(f"crop_{name}", encode_png(to_srgb8(img.astype(np.float32))),
                   caption=f"100% crop ({name}: {what}) of frame {qa}")
    if g.exr is not None:  # ground truth given: compare at full resolution
        tex = decode_image(g.exr, ".exr", f"textures/{qa:06d}.exr")
        gt_qa(res, gt_dir, qa, tex, qa_stats, lay.inside.view(bool))


def gt_qa(res: Result, gt_dir, qa: int, tex: np.ndarray, stats: np.ndarray,
          island: np.ndarray) -> None:
    """Error map and PSNR/SSIM of the QA frame against a ground-truth texture folder
    (``<frame:06d>.exr`` in this stage's layout and colour space, e.g. a synthetic
    capture's gt/textures), over island texels two or more cameras see."""
    from capture_pipeline.exchange.images import decode_image
    from capture_pipeline.exchange.png import encode_png_up as encode_png
    from capture_pipeline.imaging.metrics import masked_psnr, masked_ssim

    name = f"{qa:06d}.exr"
    if not gt_dir.exists(name):
        raise InputError(f"{gt_dir.location}: ground-truth texture {name} (QA frame {qa}) is missing")
    gt = decode_image(gt_dir.read_bytes(name), ".exr", f"{gt_dir.location}/{name}")[:, :, :3]
    R = tex.shape[0]
    if gt.shape[:2] != (R, R):
        gt = cv2.resize(gt.astype(np.float32), (R, R), interpolation=cv2.INTER_AREA)
    vc = cv2.resize(stats[:, :, 0], (R, R), interpolation=cv2.INTER_NEAREST)
    m = island & (vc >= 2)
    if not m.any():
        return
    t = tex[:, :, :3].astype(np.float32)
    g = gt.astype(np.float32)
    res.metric("gt_psnr_db", masked_psnr(t, g, m), unit="dB", headline=True,
               label="PSNR against the ground-truth texture (QA frame, texels seen twice or more)")
    res.metric("gt_ssim", masked_ssim(t, g, m), label="SSIM against the ground-truth texture (same texels)")
    err = np.abs(t - g).mean(axis=2)
    err[~m] = 0
    res.figure("gt_error", encode_png(colormap(cv2.resize(err, (min(R, 1024),) * 2,
                                                          interpolation=cv2.INTER_AREA) / 0.05)),
               caption=f"|texture - ground truth| (mean over RGB, linear; white = 0.05) of frame {qa}")


#: 100% crops from the template's region labels: crop name -> region (the bundled ICT
#: template's names); ``cheek`` (:data:`CHEEK_REGION`, the face's skin outside the named
#: parts) is taken where that region is nearest the midpoint of the eye and lips crops.
REGION_CROPS = {"eye": "eyelid_L", "lips": "lips"}
CHEEK_REGION = "face"
#: Crops of a layout without region labels: its largest UV islands, this many.
ISLAND_CROPS = 3


def _face_centres(uvs: np.ndarray, face_uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(F, 2)`` UV centroids and ``(F,)`` UV areas of the faces."""
    t = np.asarray(uvs, np.float64)[np.asarray(face_uvs)]
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return t.mean(axis=1), 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _centre_of(centres: np.ndarray, areas: np.ndarray, sel: np.ndarray) -> tuple[float, float]:
    """The UV centroid of the selected face nearest the selection's area-weighted mean
    centroid (on the region even where it is not convex, e.g. the lips around the mouth)."""
    c, a = centres[sel], areas[sel]
    mean = (c * a[:, None]).sum(axis=0) / max(a.sum(), 1e-30)
    k = int(np.argmin(((c - mean) ** 2).sum(axis=1)))
    return float(c[k, 0]), float(c[k, 1])


def template_regions(faces: np.ndarray, uvs: np.ndarray, face_uvs: np.ndarray):
    """``(regions (V,), region_names)`` of the bundled template when the mesh is in its
    topology and UV layout (faces and face_uvs equal, UVs within 1e-5), else None."""
    from capture_pipeline.exchange.template import default_template

    t = _default_geometry()
    if t is None or t[0].shape != faces.shape or t[1].shape != uvs.shape:
        return None
    if not (np.array_equal(t[0], faces) and np.array_equal(t[2], face_uvs)
            and np.abs(t[1] - uvs).max() <= 1e-5):
        return None
    tpl = default_template()
    return tpl.regions, tpl.region_names


def _default_geometry():
    """The bundled template's ``(faces, uvs, face_uvs)`` from its mesh member (cheap: the
    full template is read only when a layout matches it)."""
    from capture_pipeline.exchange.template import DEFAULT_TEMPLATE

    p = Path(DEFAULT_TEMPLATE) / "mesh.npz"
    if not p.is_file():
        return None
    with np.load(p) as z:
        if not {"faces", "uvs", "face_uvs"} <= set(z.files):
            return None
        return z["faces"], z["uvs"], z["face_uvs"]


def uv_islands(uvs: np.ndarray, face_uvs: np.ndarray) -> np.ndarray:
    """``(F,)`` int island label of each face: faces sharing a UV vertex are one island
    (connected components of the UV vertex graph)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    fu = np.asarray(face_uvs, np.int64)
    n = len(uvs)
    a = np.concatenate([fu[:, 0], fu[:, 1]])
    b = np.concatenate([fu[:, 1], fu[:, 2]])
    g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    return lab[fu[:, 0]]


def crop_centres(faces: np.ndarray, uvs: np.ndarray, face_uvs: np.ndarray) -> dict[str, tuple[float, float]]:
    """Crop name -> packed UV centre for the QA's 100% crops: from the template's region
    labels (:data:`REGION_CROPS`, :data:`CHEEK_REGION`) when the layout is the bundled
    template's, else the
    :data:`ISLAND_CROPS` largest UV islands by area (``island1`` the largest), each at the
    face nearest its area-weighted centre (:func:`_centre_of`)."""
    faces, face_uvs = np.asarray(faces), np.asarray(face_uvs)
    uvs = np.asarray(uvs, np.float32)
    centres, areas = _face_centres(uvs, face_uvs)
    labelled = template_regions(faces, uvs, face_uvs)
    if labelled is not None:
        regions, names = labelled

        def region(name):
            return (regions[faces] == names.index(name)).all(axis=1) if name in names else np.zeros(len(faces), bool)

        out = {n: _centre_of(centres, areas, region(r)) for n, r in REGION_CROPS.items() if region(r).any()}
        cheek = region(CHEEK_REGION)
        if "eye" in out and "lips" in out and cheek.any():
            mid = (np.asarray(out["eye"]) + np.asarray(out["lips"])) / 2
            c = centres[cheek]
            k = int(np.argmin(((c - mid) ** 2).sum(axis=1)))
            out["cheek"] = (float(c[k, 0]), float(c[k, 1]))
        if out:
            return out
    lab = uv_islands(uvs, face_uvs)
    area = np.bincount(lab, weights=areas)
    order = np.argsort(-area, kind="stable")[:ISLAND_CROPS]
    return {f"island{i + 1}": _centre_of(centres, areas, lab == k) for i, k in enumerate(order) if area[k] > 0}


def crop(planes: np.ndarray, u: float, v: float, size: int) -> np.ndarray:
    """``(size, size, 3)`` float32 crop of planes ``(C, R, R)`` centred on packed UV (u, v)."""
    R = planes.shape[1]
    size = min(size, R)
    c, r = int(u * R), int((1 - v) * R)
    r0 = int(np.clip(r - size // 2, 0, R - size))
    c0 = int(np.clip(c - size // 2, 0, R - size))
    return np.moveaxis(planes[:3, r0:r0 + size, c0:c0 + size], 0, 2).astype(np.float32)


def colormap(x: np.ndarray) -> np.ndarray:
    import matplotlib

    return (matplotlib.colormaps["viridis"](np.clip(np.nan_to_num(x), 0, 1))[:, :, :3] * 255
            ).astype(np.uint8)


def camera_colours(dom: np.ndarray) -> np.ndarray:
    import matplotlib

    pal = (np.asarray(matplotlib.colormaps["tab20"].colors + matplotlib.colormaps["tab20b"].colors)
           * 255).astype(np.uint8)
    out = pal[np.maximum(dom.astype(np.int64), 0) % len(pal)]
    out[dom < 0] = 0
    return out
