"""The export's report: per subject the frames exported and the audio length against them,
the splits, the motion map of a mid frame (its three axes and their histograms), the wrinkle
map of that frame, and texture thumbnails (each subject's frame 000001 and the QA frame)."""

from __future__ import annotations

import io

import numpy as np

from capture_pipeline.exchange import textalker
from capture_pipeline.exchange.images import decode_image
from capture_pipeline.report.figures import plt, png


def _member(chunks, name: str) -> bytes | None:
    for c in chunks:
        if name in c.manifest["members"]:
            return c.bytes(name)
    return None


def report(res, inputs, cfg, plans, splits, surface, gmin, gmax, chunks, subjects) -> None:
    res.metric("subjects", len(plans), headline=True, label="subjects exported")
    res.metric("frames", int(sum(p.n for p in plans)), headline=True, label=f"frames exported at {cfg.fps} FPS")
    worst = max(abs(s["audio_s"] - s["video_s"]) for s in subjects)
    res.metric("audio_video_max_diff_s", round(worst, 4), unit="s", threshold=1.0 / cfg.fps,
               label="largest |audio - frames| duration of a subject", headline=True)
    for k in ("train", "val", "test_b", "test_a"):
        res.metric(f"ids_{k}", len(getattr(splits, k)), label=f"{k} IDs")
    res.table("subjects", [{"id": s["id"], "split": s["split"], "root": s["root"],
                            "style_code": "" if s["style_code"] is None else s["style_code"],
                            "frames": s["frames"], "reference_capture_frame": s["reference_capture_frame"],
                            "video_s": s["video_s"], "audio_s": s["audio_s"],
                            "audio_minus_video_s": round(s["audio_s"] - s["video_s"], 4),
                            "vocaset_sentences": s.get("sentences", ""),
                            "sentences_dropped": s.get("sentences_dropped", "")} for s in subjects],
              caption="subjects exported (TexTalker roots, frames at the export fps, audio from frame 000001; "
                      "VOCASET sentences, and those past 40 that FaceFormer's splits would never read)")
    n = {p.sid: p.n for p in plans}
    res.table("splits", [{"split": k, "ids": ", ".join(getattr(splits, k)) or "-",
                          "frames": int(sum(n[s] for s in getattr(splits, k)))}
                         for k in ("train", "val", "test_b", "test_a")],
              caption="splits (test_a: the last ten training IDs, tested on the second half of their speech)")
    res.table("motion_range", [{"axis": a, "gmin_mm": round(float(gmin[i]), 5), "gmax_mm": round(float(gmax[i]), 5)}
                               for i, a in enumerate("xyz")],
              caption="dataset-wide range of the offsets from 000001 (frames 2..N, all IDs): "
                      "the motion maps' normalisation")
    p = plans[0]
    j = (p.n // 2 if cfg.qa_frame < 0 else min(max(cfg.qa_frame - 1, 1), p.n - 1)) or 1
    f = f"{j + 1:06d}"
    raw = _member(chunks, f"{p.prefix()}/Models/{f}/diff.npy")
    if raw is not None:
        m = np.load(io.BytesIO(raw))
        fig, ax = plt.subplots(2, 3, figsize=(10, 6.4), gridspec_kw={"height_ratios": [3, 1.3]})
        for k, a in enumerate("xyz"):
            ax[0, k].imshow(m[:, :, k], cmap="viridis", vmin=0, vmax=1)
            ax[0, k].set_title(f"{a}: (d - gmin) / (gmax - gmin)", fontsize=9)
            ax[0, k].axis("off")
            vals = m[:, :, k][np.any(m != 0, axis=2)]
            ax[1, k].hist(vals, bins=64, range=(0, 1), color="C0")
            ax[1, k].set_xlabel(a, fontsize=8)
        fig.suptitle(f"{p.sid} frame {f}: UV motion map (diff.npy) and its histograms (covered texels)", fontsize=10)
        fig.tight_layout()
        res.figure("motion_map", png(fig), caption=f"{p.sid} frame {f}: the motion map's axes and histograms")
    ref_png = _member(chunks, f"{p.prefix()}/Textures_512/000001/face.png")
    cur_png = _member(chunks, f"{p.prefix()}/Textures_512/{f}/face.png")
    if ref_png is not None and cur_png is not None:
        ref, cur = decode_image(ref_png, ".png"), decode_image(cur_png, ".png")
        w = textalker.wrinkle_map(cur, ref)
        fig, ax = plt.subplots(1, 2, figsize=(8, 4.2))
        ax[0].imshow(cur)
        ax[0].set_title(f"texture {f}", fontsize=9)
        # f = f0 gives 2 sigmoid(1) - 1 = 0.462: the colours diverge from there (brighter / darker
        # than frame 000001)
        from matplotlib.colors import TwoSlopeNorm

        neutral = float(2 / (1 + np.exp(-1.0)) - 1)
        im = ax[1].imshow(w if w.ndim == 2 else w.mean(axis=2), cmap="coolwarm",
                          norm=TwoSlopeNorm(vcenter=neutral, vmin=0.0, vmax=1.0))
        ax[1].set_title(f"wrinkle map (sigmoid(f / f0) - 0.5) * 2 (unchanged = {neutral:.3f})", fontsize=9)
        for a in ax:
            a.axis("off")
        fig.colorbar(im, ax=ax[1], fraction=0.046)
        fig.tight_layout()
        res.figure("wrinkle_map", png(fig), caption=f"{p.sid} frame {f}: the texture and its wrinkle map")
    thumbs = []
    for q in plans[:12]:
        b = _member(chunks, f"{q.prefix()}/Textures_512/000001/face.png")
        if b is not None:
            thumbs.append((q.sid, decode_image(b, ".png")))
    if thumbs:
        cols = min(4, len(thumbs))
        rows = (len(thumbs) + cols - 1) // cols
        fig, ax = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.8 * rows), squeeze=False)
        for a in ax.ravel():
            a.axis("off")
        for a, (sid, img) in zip(ax.ravel(), thumbs):
            a.imshow(img)
            a.set_title(f"{sid} 000001", fontsize=8)
        fig.tight_layout()
        res.figure("textures", png(fig), caption="each subject's texture at frame 000001 (Textures_512)")
