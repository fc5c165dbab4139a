"""QA figures of a rig calibration, as PNG bytes (matplotlib, Agg backend).

Inputs are plain arrays: residuals ``(N, 2)`` px with their camera ids ``(N,)`` and
observed pixels ``(N, 2)``; uncertainty maps ``(gy, gx)`` px; extrinsics world-to-camera
``(R (3, 3), t (3,))`` mm; board outlines ``(P, 4, 3)`` mm; chart patches ``(24, 3)``
linear RGB.  Every function returns PNG bytes.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.imaging.colour import srgb_encode
from capture_pipeline.report.figures import plt, rig_3d
from capture_pipeline.report.figures import png as _png

__all__ = ["rig_3d"]  # shared with import_rig; it lives in capture_pipeline.report.figures


def _grid(n: int) -> tuple[int, int]:
    cols = int(np.ceil(np.sqrt(n * 4 / 3)))
    return int(np.ceil(n / cols)), cols


def residual_histogram(res: np.ndarray, limit_px: float | None = None) -> bytes:
    e = np.linalg.norm(res, axis=1)
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].hist(e, bins=60, range=(0, max(np.percentile(e, 99.5), 1e-3)))
    ax[0].set_xlabel("corner residual |e| (px)")
    ax[0].set_ylabel("corners")
    if limit_px:
        ax[0].axvline(limit_px, color="r", lw=1)
    ax[1].hist2d(res[:, 0], res[:, 1], bins=60, range=[[-1.5, 1.5], [-1.5, 1.5]], cmap="viridis")
    ax[1].set_aspect("equal")
    ax[1].set_xlabel("e_x (px)")
    ax[1].set_ylabel("e_y (px)")
    fig.tight_layout()
    return _png(fig)


def per_camera_panels(names: list[str], sizes: list[tuple[int, int]], draw, title: str) -> bytes:
    r, c = _grid(len(names))
    fig, axes = plt.subplots(r, c, figsize=(2.6 * c, 2.1 * r + 0.4), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        if k >= len(names):
            ax.axis("off")
            continue
        W, H = sizes[k]
        draw(k, ax)
        ax.set_xlim(0, W)
        ax.set_ylim(H, 0)
        ax.set_aspect("equal")
        ax.set_title(names[k], fontsize=8)
        ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _png(fig)


def residual_vectors(names, sizes, px_by_cam, res_by_cam, gain: float = 50.0) -> bytes:
    """Image-space residual vectors (magnified ``gain`` times), one panel per camera."""
    def draw(k, ax):
        p, e = px_by_cam[k], res_by_cam[k]
        if len(p) > 3000:
            sel = np.linspace(0, len(p) - 1, 3000).astype(int)
            p, e = p[sel], e[sel]
        ax.quiver(p[:, 0], p[:, 1], e[:, 0] * gain, e[:, 1] * gain, angles="xy", scale_units="xy",
                  scale=1, width=0.004, color="tab:red")
    return per_camera_panels(names, sizes, draw, f"corner residuals x{gain:g}")


def coverage(names, sizes, px_by_cam, bins: tuple[int, int] = (32, 24)) -> bytes:
    """Where each camera saw board corners (2-D histogram over the image)."""
    def draw(k, ax):
        W, H = sizes[k]
        h, _, _ = np.histogram2d(px_by_cam[k][:, 0], px_by_cam[k][:, 1], bins=bins, range=[[0, W], [0, H]])
        ax.imshow(h.T, extent=(0, W, H, 0), cmap="magma", interpolation="nearest")
    return per_camera_panels(names, sizes, draw, "corner coverage")


def uncertainty_maps(names, sizes, maps, vmax: float | None = None) -> bytes:
    vmax = vmax or max(float(np.percentile(m, 95)) for m in maps)

    def draw(k, ax):
        W, H = sizes[k]
        im = ax.imshow(maps[k], extent=(0, W, H, 0), cmap="viridis", vmin=0, vmax=vmax)
        if k == 0:
            plt.colorbar(im, ax=ax, fraction=0.046, label="px (1 sigma)")
    return per_camera_panels(names, sizes, draw, "projection uncertainty (px, 1 sigma)")


def camera_graph(names, centres: np.ndarray, W: np.ndarray, parent: np.ndarray) -> bytes:
    """Top view (x, z) of the camera graph: grey edges = shared board poses, blue = tree."""
    fig, ax = plt.subplots(figsize=(6, 5))
    n = len(names)
    wmax = max(W.max(), 1)
    for a in range(n):
        for b in range(a + 1, n):
            if W[a, b] > 0:
                ax.plot(centres[[a, b], 0], centres[[a, b], 2], color="0.75", lw=0.3 + 2.0 * W[a, b] / wmax)
    for c, p in enumerate(parent):
        if p >= 0:
            ax.plot(centres[[c, p], 0], centres[[c, p], 2], color="tab:blue", lw=2)
    ax.scatter(centres[:, 0], centres[:, 2], s=30, color="k", zorder=3)
    for k, nm in enumerate(names):
        ax.annotate(nm, centres[k, [0, 2]], fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title("camera graph (edge width: shared board poses; blue: spanning tree)")
    return _png(fig)


def chart_patches(names, before: list[np.ndarray], after: list[np.ndarray], reference: np.ndarray) -> bytes:
    """Per camera a row of 24 patches: top half as measured, bottom half corrected;
    first row the reference.  Shown sRGB-encoded, each 'before' row scaled to its white."""
    rows = [np.repeat(reference[None], 2, axis=0)]
    for b, a in zip(before, after):
        rows.append(np.stack([b / max(b[18].max(), 1e-6) * reference[18].max(), a]))
    img = np.concatenate(rows, axis=0)  # (2*(n+1), 24, 3)
    img = srgb_encode(img, dtype=img.dtype)
    fig, ax = plt.subplots(figsize=(8, 0.3 * len(rows) + 1.2))
    ax.imshow(img, aspect="auto", interpolation="nearest")
    ax.set_yticks(np.arange(len(rows)) * 2 + 0.5, ["reference"] + list(names), fontsize=6)
    ax.set_xticks(np.arange(24), [str(i + 1) for i in range(24)], fontsize=6)
    ax.set_title("ColorChecker patches: each row pair = measured (top) / corrected (bottom)", fontsize=9)
    fig.tight_layout()
    return _png(fig)
