"""The align stage's work: the inputs' checks, the stable weights, the subject's reference,
every frame's robust fit to it, the aligned mesh sequence and the pose as data."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from capture_pipeline.engine import progress
from capture_pipeline.engine.stage import Result
from capture_pipeline.errors import InputError
from capture_pipeline.exchange.template import template_from_raw as load_template
from capture_pipeline.schemas import mesh_sequence
from capture_pipeline.schemas.mesh_sequence import MeshSequence
from capture_pipeline.schemas.template import Template
from stages.align.fit import robust_fit, stable_weights

if TYPE_CHECKING:
    from stages.align import Config


def check_topology(t: Template, ms: MeshSequence) -> None:
    """The meshes must be in the template's topology: one line naming what differs."""
    if ms.n_vertices != t.n_vertices:
        raise InputError(f"meshes: {ms.n_vertices} vertices per frame, template {t.name!r} has "
                         f"{t.n_vertices}: the meshes must be in the template's topology")
    if ms.faces.shape != t.faces.shape or not np.array_equal(ms.faces, t.faces):
        raise InputError(f"meshes: faces {ms.faces.shape} differ from template {t.name!r}'s "
                         f"{t.faces.shape}: the meshes must be in the template's topology")


def placement_weights(t: Template) -> np.ndarray:
    """``(V,)``: the tracked surface above the chin landmark, uniformly: the whole head's
    shape, for placing the subject's reference in the template's frame once."""
    return (t.tracked_mask & (t.vertices[:, 1] >= t.vertices[t.landmarks68[8], 1])).astype(np.float64)


def fit_sequence(frames, t_vertices: np.ndarray, w0: np.ndarray, cfg: Config, n_frames: int,
                 log=lambda it: it, w_place: np.ndarray | None = None) -> dict:
    """The fits of a sequence (``frames(f) -> (V, 3)`` world mm): the reference from up to
    ``cfg.reference_frames`` template fits on the stable weights ``w0`` (per-vertex median of
    the placed frames), placed once by a fit on ``w_place`` when given, then every frame
    against it on ``w0``.  Returns ``s (F,)``, ``R (F, 3, 3)``, ``t (F, 3)`` (world ->
    canonical), the reference ``(V, 3)`` and the residual ``(F,)`` mm."""
    sel = np.flatnonzero(w0 > 0)
    w = w0[sel]
    T = t_vertices[sel].astype(np.float64)
    kw = dict(scale=cfg.scale, c=cfg.huber_c, k_min=cfg.huber_min_mm, iterations=cfg.iterations)
    pick = np.unique(np.linspace(0, n_frames - 1, min(cfg.reference_frames, n_frames)).round().astype(int))
    placed = []
    for f in pick:
        X = frames(f).astype(np.float64)
        s, R, tt, _ = robust_fit(X[sel], T, w, **kw)
        placed.append(s * X @ R.T + tt)
    reference = np.median(np.stack(placed), axis=0)
    del placed
    if w_place is not None:  # the reference placed by the whole head's shape
        ps = np.flatnonzero(w_place > 0)
        s, R, tt, _ = robust_fit(reference[ps], t_vertices[ps].astype(np.float64), w_place[ps], **kw)
        reference = s * reference @ R.T + tt
    ref = reference[sel]
    S = np.zeros(n_frames)
    Rs = np.zeros((n_frames, 3, 3))
    ts = np.zeros((n_frames, 3))
    res = np.zeros(n_frames)
    for f in log(range(n_frames)):
        X = frames(f).astype(np.float64)[sel]
        s, R, tt, _ = robust_fit(X, ref, w, **kw)
        S[f], Rs[f], ts[f] = s, R, tt
        r2 = ((s * X @ R.T + tt - ref) ** 2).sum(axis=1)
        res[f] = np.sqrt((w * r2).sum() / w.sum())
    return {"s": S, "R": Rs, "t": ts, "reference": reference, "residual": res}


def run(inputs, cfg: Config) -> Result:
    from capture_pipeline.thresholds import CHUNK_FRAMES
    from stages.align.qa import report

    t0 = time.perf_counter()
    t = load_template(inputs.get("template"))
    ms = MeshSequence(inputs["meshes"])
    check_topology(t, ms)
    w0 = stable_weights(t, cfg.stable_sigma_mm, cfg.below_chin)
    if not (w0 > 0).sum() >= 3:
        raise InputError(f"template {t.name!r}: fewer than 3 stable vertices (expression deltas move "
                         f"every tracked vertex by more than ~{3.7 * cfg.stable_sigma_mm:.1f} mm)")
    F = ms.n_frames
    for f in range(F):  # every chunk checked (shape, finite) before any fit
        if not np.isfinite(ms.vertices(f)).all():
            raise InputError(f"meshes: frame {f} has non-finite vertex positions")
    fit = fit_sequence(ms.vertices, t.vertices, w0, cfg, F,
                       log=lambda it: progress.track(it, f"align frames 0-{F - 1}"),
                       w_place=placement_weights(t) if cfg.placement == "head" else None)
    res = Result(schema=mesh_sequence.SCHEMA)
    s, R, tt = fit["s"], fit["R"], fit["t"]
    chunk = ms.chunk_frames
    for start in range(0, F, chunk):
        stop = min(F, start + chunk)
        out = np.stack([((ms.vertices(f).astype(np.float64) @ R[f].T) * s[f] + tt[f]) for f in range(start, stop)])
        mesh_sequence.write_vertices(res, start, out)
    mesh_sequence.write_topology(res, ms.faces, ms.uvs, ms.face_uvs, n_frames=F, n_vertices=ms.n_vertices,
                                 chunk_frames=chunk or CHUNK_FRAMES, first_frame=ms.first_frame,
                                 frame="canonical", template=t.name,
                                 scale=bool(cfg.scale))
    # the head pose: world = s_h R_h canonical + t_h, the inverse of the fit
    Rh = np.transpose(R, (0, 2, 1))
    sh = 1.0 / s
    th = -np.einsum("fij,fj->fi", Rh, tt) * sh[:, None]
    res.array("pose/R.npy", Rh, units="rotation canonical -> world")
    res.array("pose/t.npy", th, units="mm")
    res.array("pose/scale.npy", sh, units="world / canonical")
    res.array("residual.npy", fit["residual"], units="mm (stable-weighted RMS to the reference)")
    res.array("stable_weights.npy", w0.astype(np.float32), units="weight [0, 1]")
    res.array("reference.npy", fit["reference"].astype(np.float32), units="mm, canonical frame")
    report(res, Rh, th, sh, fit["residual"], w0, t)
    res.timing("align", time.perf_counter() - t0)
    return res
