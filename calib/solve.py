"""Rig calibration from corner detections: intrinsics per camera, spanning-tree
initialisation, one global bundle adjustment.

Input: ``dets[c][p] = (ids (n,) int, pixels (n, 2))`` for camera index ``c`` and board
pose ``p``, the board's ``obj_pts (n_corners, 3)`` mm and ``sizes[c] = (W, H)``.
Output: :class:`RigSolution` (the bundle result plus the per-camera fits, the graph
and the list of rejected views with reasons).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from calib import graph
from calib.bundle import BAResult, bundle_adjust
from calib.intrinsics import MODELS, IntrinsicsFit, calibrate_intrinsics, choose_model, known_intrinsics_fit
from capture_pipeline.geometry.rotation import rotmat


class DisconnectedCameras(ValueError):
    def __init__(self, cams: list[int]):
        super().__init__(f"cameras {cams} share no board pose with camera 0's component")
        self.cams = cams


class CameraFailed(ValueError):
    def __init__(self, cam: int, why: str):
        super().__init__(f"camera {cam}: {why}")
        self.cam, self.why = cam, why


@dataclass
class RigSolution:
    ba: BAResult
    fits: dict[int, IntrinsicsFit]
    W: np.ndarray
    parent: np.ndarray
    init_extr: dict[int, tuple[np.ndarray, np.ndarray]]
    rejected: list[tuple[int, int, str]] = field(default_factory=list)  # (cam, pose, reason)
    models: dict[int, str] = field(default_factory=dict)   # camera -> distortion model ("known": held)


def solve_rig(dets: dict[int, dict[int, tuple[np.ndarray, np.ndarray]]], obj_pts: np.ndarray,
              sizes: dict[int, tuple[int, int]], *, model: str = "k1k2p1p2k3", huber_px: float = 1.0,
              outlier_factor: float = 3.0, outlier_px: float = 5.0, min_views: int = 3,
              init: "RigSolution | None" = None, max_iter: int = 100, known: dict | None = None,
              cv_max_px: float = 2.0, cv_fail_px: float = 3.5) -> RigSolution:
    """Calibrate the rig.  ``init`` (a previous solution of the same rig) replaces the
    per-camera/spanning-tree initialisation, e.g. for cross-validation halves.
    ``model = "auto"``: each camera's model by :func:`calib.intrinsics.choose_model`
    (``cv_max_px``, ``cv_fail_px``; with ``init``, the models it chose).  ``known[c] = (K (3, 3), dist (5,))``:
    camera ``c``'s intrinsics, held fixed (only its pose and the board poses are solved)."""
    cams = sorted(dets)
    n = max(cams) + 1
    rejected: list[tuple[int, int, str]] = []
    fits: dict[int, IntrinsicsFit] = {}
    poses_cam: dict[int, dict] = {}

    known = known or {}

    def one(c):
        keys = sorted(dets[c])
        objs, imgs = [obj_pts[dets[c][p][0]] for p in keys], [dets[c][p][1] for p in keys]
        try:
            if c in known:
                return known_intrinsics_fit(objs, imgs, *known[c])
            if model == "auto" and init is not None:
                return calibrate_intrinsics(objs, imgs, sizes[c], model=init.models[c],
                                            outlier_factor=outlier_factor, min_views=min_views)
            if model == "auto":
                return choose_model(objs, imgs, sizes[c], cv_max_px=cv_max_px, cv_fail_px=cv_fail_px,
                                    outlier_factor=outlier_factor,
                                    min_views=min_views)
            return calibrate_intrinsics(objs, imgs, sizes[c], model=model,
                                        outlier_factor=outlier_factor, min_views=min_views)
        except ValueError as exc:
            return CameraFailed(c, str(exc))

    # cameras on two threads (OpenCV releases the GIL); each camera's fit is independent
    # and the first failure is raised in camera order, so nothing depends on the threads
    with ThreadPoolExecutor(max_workers=2) as pool:
        results = list(pool.map(one, cams))
    for c, fit in zip(cams, results):
        if isinstance(fit, CameraFailed):
            raise fit
        keys = sorted(dets[c])
        fits[c] = fit
        for i, why in fit.rejected.items():
            rejected.append((c, keys[i], why))
        poses_cam[c] = {keys[i]: (rotmat(fit.rvecs[i]), fit.tvecs[i]) for i in fit.used}
    W = graph.camera_graph(n, {c: set(poses_cam[c]) for c in cams})
    parent, missing = graph.spanning_tree(W, root=0)
    missing = [c for c in missing if c in dets]
    if missing:
        raise DisconnectedCameras(missing)
    if init is None:
        extr = graph.chain_extrinsics(parent, poses_cam, root=0)
        board = graph.board_world_poses(extr, poses_cam)
        K0 = {c: fits[c].K for c in cams}
        d0 = {c: fits[c].dist for c in cams}
    else:
        extr = {c: (init.ba.R[c], init.ba.t[c]) for c in cams}
        board = {p: init.ba.board[p] for p in init.ba.board}
        missing_p = {p for c in cams for p in poses_cam[c]} - set(board)
        board.update({p: v for p, v in graph.board_world_poses(extr, poses_cam).items() if p in missing_p})
        K0, d0 = dict(init.ba.K), dict(init.ba.dist)
    views = [(c, p, dets[c][p][0], dets[c][p][1]) for c in cams for p in sorted(poses_cam[c])]
    models = {c: fits[c].model or model for c in cams}
    hold, ba_model = None, model
    if model == "auto" or known:
        ba_model = "k1k2p1p2k3"
        hold = {c: (np.ones(9, bool) if c in known else ~np.r_[[True] * 4, MODELS[models[c]]]) for c in cams}
        for c in known:
            K0[c], d0[c] = np.asarray(known[c][0], np.float64), np.asarray(known[c][1], np.float64).ravel()[:5]
    ba = bundle_adjust(views, obj_pts, K0, d0, extr, board, model=ba_model, root=0,
                       huber_px=huber_px, outlier_px=outlier_px, max_iter=max_iter, hold=hold)
    rejected.extend(ba.rejected_views)
    return RigSolution(ba, fits, W, parent, extr, rejected, models)
