"""Pure-math rig simulator for calibration tests: known cameras, a moving planar board,
projected corners plus Gaussian pixel noise.  No images; exercises graph + BA maths.

Cameras sit on an arc of radius ``radius`` mm (world origin at the arc's centre) and
look at the origin; board poses are random tilts/shifts around the origin facing the
arc's middle.  A camera "sees" a pose when every corner projects inside its image and
the board faces it (cos > 0.35), like a detector that needs the whole board.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.geometry.camera import project
from capture_pipeline.geometry.rotation import look_at, rotmat


def make_rig(n_cams=8, size=(1024, 750), arc_deg=150.0, radius=1200.0, seed=0):
    rng = np.random.default_rng(seed)
    W, H = size
    cams = {}
    for c in range(n_cams):
        a = np.deg2rad(-arc_deg / 2 + arc_deg * c / max(n_cams - 1, 1))
        y = rng.uniform(-150, 150)
        centre = np.array([radius * np.sin(a), y, -radius * np.cos(a)])
        R, t = look_at(centre, rng.normal(0, 20, 3))
        f = W * rng.uniform(1.9, 2.1)
        K = np.array([[f * rng.uniform(0.998, 1.002), 0, W / 2 + rng.normal(0, 5)],
                      [0, f, H / 2 + rng.normal(0, 5)], [0, 0, 1]])
        dist = np.array([rng.normal(-0.1, 0.03), rng.normal(0.1, 0.03), rng.normal(0, 5e-4),
                         rng.normal(0, 5e-4), 0.0])
        cams[c] = dict(K=K, dist=dist, R=R, t=t, size=size)
    return cams


def make_observations(cams, obj_pts, n_poses=40, noise_px=0.2, seed=1, min_cos=0.35):
    """-> dets[c][p] = (ids, pixels), board_gt[p] = (R, t) world-from-board."""
    rng = np.random.default_rng(seed)
    centre = obj_pts.mean(0)
    dets = {c: {} for c in cams}
    board = {}
    for p in range(n_poses):
        yaw = rng.uniform(-70, 70)
        rvec = np.deg2rad([rng.uniform(-30, 30), yaw, rng.uniform(-20, 20)])
        # Board normal (+z in board frame) points away from the cameras (towards +z world);
        # the board's front faces -z, where the arc is.
        R = rotmat(rvec)
        t = rng.normal(0, [120, 80, 100]) - R @ centre
        board[p] = (R, t)
        Xw = obj_pts @ R.T + t
        normal = -R[:, 2]
        for c, cam in cams.items():
            C = -cam["R"].T @ cam["t"]
            v = C - Xw.mean(0)
            if normal @ v / np.linalg.norm(v) < min_cos:
                continue
            uv, z = project(Xw, cam["K"], cam["dist"], cam["R"], cam["t"])
            Wd, Hd = cam["size"]
            if not np.all(np.isfinite(uv)) or np.any(z <= 0):
                continue
            if np.any(uv < 0) or np.any(uv[:, 0] > Wd - 1) or np.any(uv[:, 1] > Hd - 1):
                continue
            dets[c][p] = (np.arange(len(obj_pts)), uv + rng.normal(0, noise_px, uv.shape))
    return dets, board
