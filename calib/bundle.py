"""One global bundle adjustment over a rig: all intrinsics, extrinsics and board poses.

Unknowns: per camera ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` (the distortion model's
free subset) and a world-to-camera pose (rotation vector, translation mm; camera
``root`` is fixed at the origin: the gauge); per board pose a world-from-board pose.
Board corners are known in mm, so the scale is metric.  Observations: ``views``, a
list of ``(cam, pose, ids (n,), pixels (n, 2))``.

Residual of a corner: ``project(K, dist, T_cam T_pose X) - observed`` (pixels).  The
Jacobian is analytic: ``cv2.composeRT`` gives the derivatives of the composed pose,
``cv2.projectPoints`` those of the projection; it is sparse (one camera, one board
pose per row block).  Solved by Levenberg-Marquardt (Marquardt's diagonal damping) on
the normal equations with a Huber loss on each corner's residual length (iteratively
reweighted), after Triggs et al., "Bundle adjustment - a modern synthesis", 2000.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .intrinsics import MODELS

N_INTR = 9  # fx, fy, cx, cy, k1, k2, p1, p2, k3


@dataclass
class BAResult:
    K: dict[int, np.ndarray]
    dist: dict[int, np.ndarray]
    R: dict[int, np.ndarray]          # world-to-camera
    t: dict[int, np.ndarray]
    board: dict[int, tuple[np.ndarray, np.ndarray]]  # pose id -> world-from-board (R, t)
    residuals: np.ndarray             # (N, 2) px, every observed corner (outliers included)
    obs_cam: np.ndarray               # (N,) camera of each corner
    obs_pose: np.ndarray              # (N,) board pose of each corner
    obs_px: np.ndarray                # (N, 2) observed pixels
    inlier: np.ndarray                # (N,) bool, kept in the final solve
    rms_px: dict[int, float]          # per-camera RMS over inliers
    sigma2: float                     # residual variance per coordinate (px^2)
    cov_intr: dict[int, np.ndarray]   # (9, 9) covariance of each camera's intrinsics (0 where fixed)
    cov_extr: dict[int, np.ndarray]   # (6, 6) covariance of (rvec, t), zeros for the root
    iterations: int
    seconds: float
    rejected_views: list              # (cam, pose, reason) dropped whole after the first solve
    cov: np.ndarray | None = None     # (n, n) covariance of every unknown (layout below)
    layout: dict | None = None        # {"free": (9,) bool, "intr": {cam: col}, "extr": {cam: col}, "pose": {pose: col}}


def rodrigues(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].ravel()


def rotmat(r: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(r, np.float64).reshape(3, 1))[0]


class _Layout:
    """Where each unknown lives in the parameter vector."""

    def __init__(self, cams: list[int], poses: list[int], model: str, root: int):
        self.cams, self.poses, self.root = cams, poses, root
        self.free = np.array([True] * 4 + list(MODELS[model]))
        self.nf = int(self.free.sum())
        self.intr0, self.extr0, self.pose0 = {}, {}, {}
        k = 0
        for c in cams:
            self.intr0[c] = k
            k += self.nf
        for c in cams:
            if c != root:
                self.extr0[c] = k
                k += 6
        for p in poses:
            self.pose0[p] = k
            k += 6
        self.n = k


def _pack(L: _Layout, K, dist, rv, tv, prv, ptv) -> np.ndarray:
    x = np.zeros(L.n)
    for c in L.cams:
        full = np.r_[K[c][0, 0], K[c][1, 1], K[c][0, 2], K[c][1, 2], dist[c]]
        x[L.intr0[c]:L.intr0[c] + L.nf] = full[L.free]
        if c in L.extr0:
            x[L.extr0[c]:L.extr0[c] + 6] = np.r_[rv[c], tv[c]]
    for p in L.poses:
        x[L.pose0[p]:L.pose0[p] + 6] = np.r_[prv[p], ptv[p]]
    return x


def _intr(L: _Layout, x: np.ndarray, c: int) -> tuple[np.ndarray, np.ndarray]:
    full = np.zeros(N_INTR)
    full[L.free] = x[L.intr0[c]:L.intr0[c] + L.nf]
    K = np.array([[full[0], 0, full[2]], [0, full[1], full[3]], [0, 0, 1.0]])
    return K, full[4:]


def _extr(L: _Layout, x: np.ndarray, c: int) -> tuple[np.ndarray, np.ndarray]:
    if c not in L.extr0:
        return np.zeros(3), np.zeros(3)
    k = L.extr0[c]
    return x[k:k + 3], x[k + 3:k + 6]


def _evaluate(L: _Layout, x: np.ndarray, views, obj_pts, want_jac: bool):
    """Residuals (2N,) and, if asked, the sparse Jacobian (2N, n)."""
    res = []
    rows, cols, vals = [], [], []
    row0 = 0
    intr_cols_local = np.where(L.free)[0]  # which of the 9 intrinsics are unknowns
    for (c, p, ids, px) in views:
        K, d = _intr(L, x, c)
        rc, tc = _extr(L, x, c)
        k = L.pose0[p]
        rp, tp = x[k:k + 3], x[k + 3:k + 6]
        X = obj_pts[ids]
        out = cv2.composeRT(rp.reshape(3, 1), tp.reshape(3, 1), rc.reshape(3, 1), tc.reshape(3, 1))
        r3, t3 = out[0], out[1]
        proj, J = cv2.projectPoints(X, r3, t3, K, d)
        res.append((proj.reshape(-1, 2) - px).ravel())
        if want_jac:
            n2 = 2 * len(ids)
            dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = out[2:]
            Jr, Jt = J[:, 0:3], J[:, 3:6]
            blocks = []
            blocks.append((L.intr0[c], J[:, 6:15][:, intr_cols_local]))
            blocks.append((k, np.hstack([Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1])))
            if c in L.extr0:
                blocks.append((L.extr0[c], np.hstack([Jr @ dr3dr2 + Jt @ dt3dr2, Jr @ dr3dt2 + Jt @ dt3dt2])))
            rr = np.arange(row0, row0 + n2)
            for c0, B in blocks:
                w = B.shape[1]
                rows.append(np.repeat(rr, w))
                cols.append(np.tile(np.arange(c0, c0 + w), n2))
                vals.append(B.ravel())
            row0 += n2
    r = np.concatenate(res)
    if not want_jac:
        return r, None
    J = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(len(r), L.n))
    return r, J


def _huber_weights(r: np.ndarray, delta: float) -> tuple[np.ndarray, float]:
    """Per-coordinate IRLS weights from each corner's residual length; robust cost."""
    e = np.sqrt(r[0::2] ** 2 + r[1::2] ** 2)
    w = np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-300))
    cost = np.where(e <= delta, e * e, 2 * delta * e - delta * delta).sum()
    return np.repeat(w, 2), float(cost)


def _solve(H, g):
    if H.shape[0] <= 5000:
        Hd = H.toarray() if sp.issparse(H) else H
        try:
            return np.linalg.solve(Hd, g)
        except np.linalg.LinAlgError:
            return np.linalg.lstsq(Hd, g, rcond=None)[0]
    return spla.spsolve(sp.csc_matrix(H), g)


def _lm(L, x, views, obj_pts, mask, huber_px, max_iter, tol):
    lam = 1e-3
    r, J = _evaluate(L, x, views, obj_pts, True)
    w, cost = _huber_weights(r * mask, huber_px)
    w = w * mask
    it = 0
    for it in range(1, max_iter + 1):
        Jw = sp.diags(w) @ J
        H = (J.T @ Jw).toarray()
        g = J.T @ (w * r)
        D = np.maximum(np.diag(H), 1e-9 * max(np.diag(H).max(), 1.0))
        improved = False
        for _ in range(12):
            dx = _solve(H + lam * np.diag(D), -g)
            xn = x + dx
            rn, _ = _evaluate(L, xn, views, obj_pts, False)
            _, cn = _huber_weights(rn * mask, huber_px)
            if np.isfinite(cn) and cn < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        rel = (cost - cn) / max(cost, 1e-300)
        x = xn
        lam = max(lam / 3.0, 1e-9)
        r, J = _evaluate(L, x, views, obj_pts, True)
        w, cost = _huber_weights(r * mask, huber_px)
        w = w * mask
        if rel < tol or np.max(np.abs(dx)) < 1e-12:
            break
    return x, r, J, w, it


def bundle_adjust(views: list[tuple[int, int, np.ndarray, np.ndarray]], obj_pts: np.ndarray,
                  K0: dict, dist0: dict, extr0: dict, board0: dict, *, model: str = "k1k2p1p2k3",
                  root: int = 0, huber_px: float = 1.0, outlier_px: float = 5.0,
                  outlier_sigmas: float = 5.0, max_iter: int = 100, tol: float = 1e-10) -> BAResult:
    """Refine everything at once from initial values (``extr0[c] = (R, t)`` world-to-camera,
    ``board0[p] = (R, t)`` world-from-board).  Corners whose residual exceeds
    ``max(outlier_px, outlier_sigmas x robust sigma)`` after a first solve are dropped
    and the problem solved again."""
    t0 = time.perf_counter()
    cams = sorted({v[0] for v in views})
    poses = sorted({v[1] for v in views})
    L = _Layout(cams, poses, model, root)
    rv = {c: rodrigues(extr0[c][0]) for c in cams}
    tv = {c: np.asarray(extr0[c][1], np.float64) for c in cams}
    prv = {p: rodrigues(board0[p][0]) for p in poses}
    ptv = {p: np.asarray(board0[p][1], np.float64) for p in poses}
    dist0 = {c: np.where(np.r_[MODELS[model]], np.asarray(dist0[c], np.float64)[:5], 0.0) for c in cams}
    x = _pack(L, K0, dist0, rv, tv, prv, ptv)
    n_obs = sum(len(v[2]) for v in views)
    mask = np.ones(2 * n_obs)
    x, r, J, w, it1 = _lm(L, x, views, obj_pts, mask, huber_px, max_iter, tol)
    e = np.sqrt(r[0::2] ** 2 + r[1::2] ** 2)
    sigma_rob = 1.4826 * np.median(e) / np.sqrt(np.log(4.0))  # median of a 2-D Rayleigh
    limit = max(outlier_px, outlier_sigmas * sigma_rob)
    inlier = e <= limit
    # A whole view far off (e.g. a frame from another board pose, a camera out of
    # sync) is dropped as a view and reported, not corner by corner.
    rejected_views = []
    start = 0
    for (c, p, ids, _) in views:
        sl = slice(start, start + len(ids))
        med = float(np.median(e[sl]))
        if med > limit:
            inlier[sl] = False
            rejected_views.append((c, p, f"inconsistent with the other cameras' views of pose {p} "
                                         f"(median residual {med:.1f} px > {limit:.1f} px)"))
        start += len(ids)
    it2 = 0
    if not inlier.all():
        mask = np.repeat(inlier.astype(np.float64), 2)
        x, r, J, w, it2 = _lm(L, x, views, obj_pts, mask, huber_px, max_iter, tol)
    # Covariance at the optimum: sigma^2 (J^T W J)^-1 (Gauss-Newton approximation).
    H = (J.T @ (sp.diags(w) @ J)).toarray()
    dof = max(int(mask.sum()) - L.n, 1)
    sigma2 = float(np.sum(w * r * r) / dof)
    cov = sigma2 * np.linalg.pinv(H, hermitian=True)

    obs_cam = np.concatenate([np.full(len(v[2]), v[0]) for v in views])
    obs_pose = np.concatenate([np.full(len(v[2]), v[1]) for v in views])
    obs_px = np.concatenate([v[3] for v in views])
    res2 = r.reshape(-1, 2)
    out_K, out_d, out_R, out_t, rms, cov_i, cov_e = {}, {}, {}, {}, {}, {}, {}
    fidx = np.where(L.free)[0]
    for c in cams:
        K, d = _intr(L, x, c)
        out_K[c], out_d[c] = K, d
        rc, tc = _extr(L, x, c)
        out_R[c], out_t[c] = rotmat(rc), tc.copy()
        sel = (obs_cam == c) & inlier
        rms[c] = float(np.sqrt(np.mean(np.sum(res2[sel] ** 2, axis=1)))) if sel.any() else float("nan")
        ci = np.zeros((N_INTR, N_INTR))
        k = L.intr0[c]
        ci[np.ix_(fidx, fidx)] = cov[k:k + L.nf, k:k + L.nf]
        cov_i[c] = ci
        if c in L.extr0:
            k = L.extr0[c]
            cov_e[c] = cov[k:k + 6, k:k + 6]
        else:
            cov_e[c] = np.zeros((6, 6))
    board = {p: (rotmat(x[L.pose0[p]:L.pose0[p] + 3]), x[L.pose0[p] + 3:L.pose0[p] + 6].copy()) for p in poses}
    layout = {"free": L.free.copy(), "intr": dict(L.intr0), "extr": dict(L.extr0), "pose": dict(L.pose0)}
    return BAResult(out_K, out_d, out_R, out_t, board, res2, obs_cam, obs_pose, obs_px, inlier, rms,
                    sigma2, cov_i, cov_e, it1 + it2, time.perf_counter() - t0, rejected_views, cov, layout)
