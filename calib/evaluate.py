"""Compare a calibrated rig with a reference rig (ground truth or a peer's result).

Rigs are rig.json-like dicts ``{"cameras": {id: {"K", "dist", "R", "t", "image_size"}}}``
(world-to-camera, mm).  The calibration's world frame (its gauge) is arbitrary up to a
rigid motion, so the estimate is first aligned to the reference by the rigid transform
(no scale: ours is metric) that best maps its camera centres onto the reference's
(Kabsch / Umeyama least squares on centres, rotation refined jointly with the cameras'
orientations by the chordal mean).  Reported per camera: centre error (mm), orientation
error (deg), relative focal error, and the image-space difference (px) of the lens:
pixels unprojected with the reference intrinsics, reprojected with the estimate.
"""

from __future__ import annotations

import numpy as np

from calib.uncertainty import grid_pixels
from capture_pipeline.geometry.camera import unproject
from capture_pipeline.geometry.rotation import rotation_mean


def _centre(c: dict) -> np.ndarray:
    return -np.asarray(c["R"]).T @ np.asarray(c["t"])


def align_rigid(est: dict, ref: dict, ids: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(A, b)`` with ``x_ref = A x_est + b`` best mapping est centres/orientations onto ref."""
    P = np.array([_centre(est["cameras"][i]) for i in ids])
    Q = np.array([_centre(ref["cameras"][i]) for i in ids])
    if len(ids) >= 3:
        pm, qm = P.mean(0), Q.mean(0)
        U, _, Vt = np.linalg.svd((Q - qm).T @ (P - pm))
        A = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    else:  # too few centres: use orientations (R_ref^T R_est maps est world to ref world)
        A = rotation_mean([np.asarray(ref["cameras"][i]["R"]).T @ np.asarray(est["cameras"][i]["R"]) for i in ids])
        pm, qm = P.mean(0), Q.mean(0)
    return A, qm - A @ pm


def rig_errors(est: dict, ref: dict, ids: list[str] | None = None, grid: tuple[int, int] = (24, 18)) -> dict:
    """Per-camera errors of ``est`` against ``ref`` after rigid alignment (see module doc)."""
    ids = ids or [i for i in ref["cameras"] if i in est["cameras"]]
    A, b = align_rigid(est, ref, ids)
    out = {}
    for i in ids:
        e, r = est["cameras"][i], ref["cameras"][i]
        Ce = A @ _centre(e) + b
        Re = np.asarray(e["R"]) @ A.T  # est camera orientation in the ref world
        Rr = np.asarray(r["R"])
        ang = np.degrees(np.arccos(np.clip((np.trace(Rr.T @ Re) - 1) / 2, -1, 1)))
        Ke, Kr = np.asarray(e["K"]), np.asarray(r["K"])
        size = tuple(r["image_size"])
        px = grid_pixels(size, *grid)
        X = unproject(px, Kr, np.asarray(r["dist"]), 1000.0)
        import cv2
        q_full, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), Ke, np.asarray(e["dist"], np.float64))
        q_dist, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), Kr, np.asarray(e["dist"], np.float64))
        out[i] = {"centre_mm": float(np.linalg.norm(Ce - _centre(r))), "angle_deg": float(ang),
                  "fx_rel": float(Ke[0, 0] / Kr[0, 0] - 1), "fy_rel": float(Ke[1, 1] / Kr[1, 1] - 1),
                  "cx_px": float(Ke[0, 2] - Kr[0, 2]), "cy_px": float(Ke[1, 2] - Kr[1, 2]),
                  "lens_px_max": float(np.linalg.norm(q_full.reshape(-1, 2) - px, axis=1).max()),
                  "distortion_px_max": float(np.linalg.norm(q_dist.reshape(-1, 2) - px, axis=1).max())}
    return out


def summary(errs: dict) -> dict:
    """Worst values over cameras."""
    keys = ["centre_mm", "angle_deg", "fx_rel", "fy_rel", "cx_px", "cy_px", "lens_px_max", "distortion_px_max"]
    return {k: float(max(abs(v[k]) for v in errs.values())) for k in keys}
