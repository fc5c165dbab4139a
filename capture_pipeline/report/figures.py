"""Report figures more than one stage draws, as PNG bytes (matplotlib, Agg backend).

``rig_3d``: camera frusta from world-to-camera extrinsics ``(R (3, 3), t (3,))`` in mm,
intrinsics ``K (3, 3)`` and image sizes ``(W, H)`` px, with board outlines ``(P, 4, 3)`` mm
(the calibrate and import_rig stages both draw it).  ``png(fig)`` is the one encoder:
dpi 80 and no ``Software`` metadata, so the same figure is the same bytes.
"""

from __future__ import annotations

import io

import numpy as np


class _LazyPyplot:
    """``matplotlib.pyplot`` (Agg backend) imported on first use, so that importing the
    calibrate stage (the CLI's no-op rerun) does not pay for matplotlib."""

    _mod = None

    def __getattr__(self, name):
        if _LazyPyplot._mod is None:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as mpl_plt

            _LazyPyplot._mod = mpl_plt
        return getattr(_LazyPyplot._mod, name)


plt = _LazyPyplot()


def png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def rig_3d(names, extr: list[tuple[np.ndarray, np.ndarray]], Ks, sizes, boards: np.ndarray,
           frustum_mm: float = 150.0) -> bytes:
    """Camera frusta and board poses in world mm."""
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(111, projection="3d")
    for b in boards:
        loop = np.vstack([b, b[:1]])
        ax.plot(loop[:, 0], loop[:, 2], -loop[:, 1], color="0.6", lw=0.6)
    for name, (R, t), K, (W, H) in zip(names, extr, Ks, sizes):
        C = -R.T @ t
        corners = np.array([[0, 0], [W, 0], [W, H], [0, H]], float)
        rays = np.c_[(corners - K[:2, 2]) / np.diag(K)[:2], np.ones(4)]
        P = C + (rays * frustum_mm) @ R  # R^T r, row form
        for p in P:
            ax.plot([C[0], p[0]], [C[2], p[2]], [-C[1], -p[1]], color="tab:blue", lw=0.7)
        loop = np.vstack([P, P[:1]])
        ax.plot(loop[:, 0], loop[:, 2], -loop[:, 1], color="tab:blue", lw=0.7)
        ax.text(C[0], C[2], -C[1], name, fontsize=6)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_zlabel("-y (mm)")
    allp = np.vstack([boards.reshape(-1, 3)] + [(-R.T @ t)[None] for R, t in extr])
    mid, span = allp.mean(0), np.ptp(allp, axis=0).max() / 2 + frustum_mm
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[2] - span, mid[2] + span)
    ax.set_zlim(-mid[1] - span, -mid[1] + span)
    ax.set_title("cameras (frusta) and board poses")
    return png(fig)
