"""The track stage's QA: per-frame series gathered from the chunks (photometric residual,
closure weights, tracked eyelid closure, head pose, views) as metrics and figures, and
the tracked mesh's wireframe over three views at the QA frame and at the strongest blink.

Series: ``residual (F, 2)`` before/after refinement per unit visibility weight; ``blink
(F, 2)`` closure weights applied (left, right); ``eyelid (F, 2)`` the tracked eyelids'
closure, the head-frame displacement of the blink zone from frame A projected on each
eye's blink delta (0 open as at frame A, 1 the template's full blink); ``pose (F, 3, 4)``.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.geometry.camera import project32
from capture_pipeline.imaging.colour import to_srgb8
from capture_pipeline.report.figures import plt, png
from capture_pipeline.schemas.mesh_sequence import vertices_member
from stages.track.run import BLINK_DELTA_MM, State, blink_deltas


def series(views: list, prefix: str) -> np.ndarray:
    """A per-frame member (``pose``, ``blink``, ``residual``, ``views``) over the whole
    sequence: the ``<prefix>/<start>.npy`` members of ``views`` (the chunks in frame order,
    or the merged artifact alone) concatenated in frame order."""
    return np.concatenate([np.asarray(v.array(m)) for v in views for m in sorted(v.members())
                           if m.startswith(prefix + "/")])


def eyelid_closure(vertices: np.ndarray, pose: np.ndarray, rest: np.ndarray, deltas: list[np.ndarray]
                   ) -> np.ndarray:
    """``(F, 2)``: per frame ``vertices (F, V, 3)`` brought into the head frame by ``pose (F,
    3, 4)``, their displacement from ``rest (V, 3)`` projected on each eye's blink delta
    ``(V, 3)`` over the vertices that delta moves, divided by the delta's squared norm."""
    R, t = pose[:, :, :3], pose[:, :, 3]
    head = np.einsum("fvi,fij->fvj", vertices - t[:, None, :], R)     # R^T (x - t)
    d = head - rest[None]
    out = np.zeros((len(vertices), 2))
    for e, D in enumerate(deltas):
        z = np.linalg.norm(D, axis=1) > BLINK_DELTA_MM
        out[:, e] = np.einsum("fvi,vi->f", d[:, z], D[z]) / max(float(np.sum(D[z] * D[z])), 1e-12)
    return out


def _wireframe(img: np.ndarray, cam, V: np.ndarray, edges: np.ndarray) -> np.ndarray:
    import cv2

    px, _ = project32(V, cam.K, cam.dist, cam.R, cam.t, cam.size)
    out = to_srgb8(img).copy()
    p = px[edges]                                                          # (E, 2, 2)
    ok = np.isfinite(p).all(axis=(1, 2))
    lines = np.round(p[ok] * 4).astype(np.int32)                           # 2 fractional bits
    cv2.polylines(out, list(lines), False, (40, 255, 90), 1, cv2.LINE_AA, shift=2)
    return out


def report(res, inputs, cfg, chunks: list, imgs, tpl, a: int, b: int) -> None:
    """Metrics, tables and figures of frames ``[a, b)`` from the ``chunks``; ``imgs`` the
    working views (:class:`stages.track.run.Frames`) the wireframes are drawn over."""

    F = b - a
    residual = series(chunks, "residual")
    blink = series(chunks, "blink")
    pose = series(chunks, "pose")
    views = series(chunks, "views")
    verts = np.concatenate([np.asarray(c.array(vertices_member(int(c.manifest["provenance"]["chunk"][0]))))
                            for c in chunks]).astype(np.float64)
    state = State.load(chunks[-1])
    deltas, zone = blink_deltas(tpl)
    eyelid = eyelid_closure(verts, pose, state.rest, deltas)
    end = residual[1:, 1]
    med = float(np.median(end)) if len(end) else float("nan")
    res.metric("n_frames", F, label="frames tracked")
    res.metric("residual_median", med, label="median final photometric residual (per unit weight)")
    res.metric("residual_max_ratio", float(np.max(end) / med) if len(end) else 0.0,
               threshold=cfg.divergence_ratio, label="largest frame residual / median (divergence limit)",
               headline=True)
    res.metric("views_min", int((views >= 0.05).sum(axis=1).min()), threshold=3, compare=">=",
               label="fewest cameras seeing >= 5% of the tracked face in a frame")
    res.metric("blink_frames", int((blink.max(axis=1) >= 0.5).sum()), label="frames with an eye closed >= 0.5")
    ok = [np.std(blink[:, e]) > 1e-6 and np.std(eyelid[:, e]) > 1e-6 for e in range(2)]
    r = [float(np.corrcoef(blink[:, e], eyelid[:, e])[0, 1]) if ok[e] else float("nan") for e in range(2)]
    res.metric("eyelid_vs_closure_r", float(np.nanmin(r)) if any(ok) else float("nan"),
               label="correlation of the tracked eyelid closure with the closure measure (worse eye)")
    def num(v: float, nd: int):
        return round(float(v), nd) if np.isfinite(v) else None

    res.table("frames", [{"frame": a + k, "residual_start": num(residual[k, 0], 6),
                          "residual_end": num(residual[k, 1], 6),
                          "blink_L": round(float(blink[k, 0]), 3), "blink_R": round(float(blink[k, 1]), 3),
                          "eyelid_L": round(float(eyelid[k, 0]), 3), "eyelid_R": round(float(eyelid[k, 1]), 3),
                          "views": int((views[k] >= 0.05).sum())} for k in range(F)],
              caption="per frame: residual before/after the refinement, closure applied and tracked, views")

    x = np.arange(a, b)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(x[1:], residual[1:, 0], label="start (flow + blink init)", lw=1)
    ax.plot(x[1:], residual[1:, 1], label="after refinement", lw=1.5)
    ax.axhline(cfg.divergence_ratio * med, color="r", ls=":", label="divergence limit")
    ax.set_xlabel("frame")
    ax.set_ylabel("residual")
    ax.legend(fontsize=7)
    fig.tight_layout()
    res.figure("residual", png(fig), caption="photometric residual per frame (per unit visibility weight)")

    fig, axs = plt.subplots(2, 1, figsize=(8, 4), sharex=True)
    for e, name in enumerate(("left", "right")):
        axs[e].plot(x, blink[:, e], label="closure measure (applied)", lw=1.5)
        axs[e].plot(x, eyelid[:, e], label="tracked eyelid closure", lw=1)
        axs[e].set_ylabel(f"{name} eye")
        axs[e].legend(fontsize=7)
    axs[1].set_xlabel("frame")
    fig.tight_layout()
    res.figure("eyelids", png(fig), caption="eye closure measured (FaceMesh EAR) and the tracked eyelids' closure")

    from capture_pipeline.geometry.rotation import rodrigues

    R0 = pose[0, :, :3]
    ang = np.degrees(np.stack([rodrigues(R @ R0.T) for R in pose[:, :, :3]]))
    fig, axs = plt.subplots(2, 1, figsize=(8, 4), sharex=True)
    for k, n in enumerate("xyz"):
        axs[0].plot(x, ang[:, k], label=f"rot {n}")
        axs[1].plot(x, pose[:, k, 3] - pose[0, k, 3], label=f"t {n}")
    axs[0].set_ylabel("deg from frame A")
    axs[1].set_ylabel("mm from frame A")
    axs[1].set_xlabel("frame")
    for axx in axs:
        axx.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    res.figure("head_pose", png(fig),
               caption="head pose over time (rotation vector, translation) from the stable regions")

    if inputs.get("gt_tracking") is not None:
        gt_report(res, inputs["gt_tracking"], verts, tpl, a, b)

    # wireframes: three views at the QA frame and at the strongest blink
    cams = imgs.cams
    tracked = np.asarray(tpl.tracked_mask, bool)
    fa = tpl.faces[tracked[tpl.faces].all(axis=1)]
    e = np.unique(np.sort(np.concatenate([fa[:, [0, 1]], fa[:, [1, 2]], fa[:, [2, 0]]]), axis=1), axis=0)
    keep = zone[e].any(axis=1) | (np.arange(len(e)) % 3 == 0)             # every eyelid edge, a third of the rest
    e = e[keep]
    qa = (F // 2) if cfg.qa_frame < 0 else min(max(cfg.qa_frame - a, 0), F - 1)
    bl = int(np.argmax(blink.sum(axis=1)))
    front = np.argsort(-views[qa])[:3]
    for key, k in (("qa", qa), ("blink", bl)):
        lin = imgs(a + k)
        row = [_wireframe(lin[j], cams[j], verts[k], e) for j in sorted(front)]
        h = min(im.shape[0] for im in row)
        strip = np.concatenate([im[:h] for im in row], axis=1)
        from capture_pipeline.exchange.images import encode_png

        res.figure(f"wireframe_{key}", encode_png(strip),
                   caption=f"tracked mesh over {', '.join(cams[j].id for j in sorted(front))} at frame {a + k}"
                           + (f" (closure {blink[k, 0]:.2f} / {blink[k, 1]:.2f})" if key == "blink" else ""))


def gt_report(res, raw, verts: np.ndarray, tpl, a: int, b: int) -> None:
    """With the simulator's ``gt/tracking.npz`` (raw ``gt_tracking``): per-frame error over
    the tracked vertices (mean, 95th percentile; lips and eyelids), the motion error (the
    displacement from frame A against the true one), and the mean error per vertex drawn
    on the template seen from the front."""
    import io

    (name,) = [f for f in raw.files() if f.endswith(".npz")] or [None]
    if name is None:
        from capture_pipeline.errors import InputError

        raise InputError(f"{raw.location}: gt_tracking must be the simulator's tracking.npz")
    with np.load(io.BytesIO(raw.read_bytes(name))) as d:
        G = d["vertices"][a:b].astype(np.float64)
    if G.shape != verts.shape:
        from capture_pipeline.errors import InputError

        raise InputError(f"{raw.location}/{name}: vertices of frames {a}..{b - 1} have shape {G.shape}, the "
                         f"tracked sequence {verts.shape}")
    tr = np.asarray(tpl.tracked_mask, bool)
    err = np.linalg.norm(verts - G, axis=2)                                  # (F, V)
    motion = np.linalg.norm((verts - verts[:1]) - (G - G[:1]), axis=2)
    e = err[:, tr]
    lips = tpl.region_mask("lips")[tr]
    lids = (tpl.region_mask("eyelid_L") | tpl.region_mask("eyelid_R"))[tr]
    res.metric("gt_mean_mm", float(e.mean()), threshold=0.3, unit="mm", headline=True,
               label="mean vertex error against the ground truth (issue 12: <= 0.3)")
    res.metric("gt_p95_mm", float(np.percentile(e, 95)), threshold=1.0, unit="mm",
               label="95th percentile vertex error (issue 12: <= 1.0)")
    res.metric("gt_lips_p95_mm", float(np.percentile(e[:, lips], 95)), threshold=1.0, unit="mm")
    res.metric("gt_eyelids_p95_mm", float(np.percentile(e[:, lids], 95)), threshold=1.0, unit="mm")
    res.metric("gt_motion_median_mm", float(np.median(motion[1:, tr])) if len(G) > 1 else 0.0, unit="mm",
               label="median error of the displacement from frame A")
    x = np.arange(a, b)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(x, e.mean(axis=1), label="mean")
    ax.plot(x, np.percentile(e, 95, axis=1), label="95th percentile")
    ax.plot(x, np.median(motion[:, tr], axis=1), label="motion error (median)")
    ax.set_xlabel("frame")
    ax.set_ylabel("mm")
    ax.legend(fontsize=7)
    fig.tight_layout()
    res.figure("gt_error", png(fig), caption="vertex error against the ground truth per frame (tracked region)")
    rest = np.asarray(tpl.vertices, np.float64)[tr]
    order = np.argsort(rest[:, 2])                                           # back to front
    fig, ax = plt.subplots(figsize=(5, 5))
    sc = ax.scatter(rest[order, 0], rest[order, 1], c=e.mean(axis=0)[order], s=1.5, cmap="viridis",
                    vmin=0, vmax=max(float(np.percentile(e, 99)), 1e-6))
    ax.set_aspect("equal")
    ax.axis("off")
    fig.colorbar(sc, ax=ax, label="mean error (mm)")
    fig.tight_layout()
    res.figure("gt_error_map", png(fig), caption="mean vertex error over the frames, on the template (front view)")
