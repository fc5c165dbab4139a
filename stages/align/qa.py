"""The align stage's QA: pose curves over time (rotation as the rotation vector's components
in degrees, translation in mm, against the sequence's median pose), the stable-region
weights on the template (front and side views of its neutral), the residual per frame."""

from __future__ import annotations

import io

import numpy as np

from capture_pipeline.engine.stage import Result
from capture_pipeline.schemas.template import Template


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def report(res: Result, R: np.ndarray, t: np.ndarray, s: np.ndarray, residual: np.ndarray,
           w: np.ndarray, tpl: Template) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial.transform import Rotation

    from capture_pipeline.thresholds import ALIGN_RESIDUAL_MAX_MM

    F = len(residual)
    rv = np.degrees(Rotation.from_matrix(R).as_rotvec())
    angle = np.degrees(Rotation.from_matrix(R).magnitude())
    res.metric("residual_median_mm", float(np.median(residual)), unit="mm",
               label="stable-region RMS to the subject's reference, median over frames", headline=True)
    res.metric("residual_max_mm", float(residual.max()), unit="mm", threshold=ALIGN_RESIDUAL_MAX_MM,
               label="stable-region RMS to the subject's reference, worst frame", headline=True)
    res.metric("rotation_max_deg", float(angle.max()), unit="deg", label="largest head rotation")
    res.metric("translation_range_mm", float(np.ptp(t, axis=0).max()) if F else 0.0, unit="mm",
               label="largest range of the head translation along an axis")
    res.metric("stable_vertices", int((w > 0).sum()), label="vertices with a stable weight")
    res.metric("stable_weight_sum", float(w.sum()), label="sum of the stable weights")
    res.table("pose", [{"frame": f, "rx_deg": round(float(rv[f, 0]), 4), "ry_deg": round(float(rv[f, 1]), 4),
                        "rz_deg": round(float(rv[f, 2]), 4), "tx_mm": round(float(t[f, 0]), 4),
                        "ty_mm": round(float(t[f, 1]), 4), "tz_mm": round(float(t[f, 2]), 4),
                        "scale": round(float(s[f]), 6), "residual_mm": round(float(residual[f]), 5)}
                       for f in range(F)], caption="head pose per frame (world = s R canonical + t)")
    x = np.arange(F)
    fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    for k, n in enumerate("xyz"):
        ax[0].plot(x, rv[:, k], label=f"r{n}")
        ax[1].plot(x, t[:, k], label=f"t{n}")
    ax[0].set_ylabel("rotation vector (deg)")
    ax[1].set_ylabel("translation (mm)")
    ax[1].set_xlabel("frame")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    res.figure("pose", _png(fig), caption="head pose over time (canonical -> world)")
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(x, residual, ".-")
    ax.axhline(ALIGN_RESIDUAL_MAX_MM, color="r", lw=0.8)
    ax.set_xlabel("frame")
    ax.set_ylabel("residual (mm)")
    ax.set_yscale("log")
    fig.tight_layout()
    res.figure("residual", _png(fig), caption="stable-region RMS residual per frame (red: QA bound)")
    v = tpl.vertices
    fig, ax = plt.subplots(1, 2, figsize=(8, 4.5))
    # painter's order: the far side first, so the near surface covers it
    for a, (i, j, depth, name) in zip(ax, ((0, 1, 2, "front"), (2, 1, 0, "side (subject's left)"))):
        order = np.argsort(v[:, depth], kind="stable")
        sc = a.scatter(v[order, i], v[order, j], c=w[order], s=0.5, cmap="viridis", vmin=0, vmax=1)
        a.set_aspect("equal")
        a.set_title(name)
        a.axis("off")
    fig.colorbar(sc, ax=ax, shrink=0.8)
    res.figure("stable_weights", _png(fig),
               caption="stable-region weights on the template neutral (from its expression deltas)")
