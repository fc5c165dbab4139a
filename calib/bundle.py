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
    cov: "Covariance | None" = None   # covariance of every unknown (block form, layout below)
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


def _pattern(L: _Layout, views) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of every Jacobian entry :func:`_evaluate` produces, in its order
    (they depend on the views and the layout only, so they are built once per solve)."""
    rows, cols = [], []
    row0 = 0
    for (c, p, ids, _) in views:
        n2 = 2 * len(ids)
        rr = np.arange(row0, row0 + n2)
        blocks = [(L.intr0[c], L.nf), (L.pose0[p], 6)]
        if c in L.extr0:
            blocks.append((L.extr0[c], 6))
        for c0, w in blocks:
            rows.append(np.repeat(rr, w))
            cols.append(np.tile(np.arange(c0, c0 + w), n2))
        row0 += n2
    return np.concatenate(rows), np.concatenate(cols)


def _evaluate(L: _Layout, x: np.ndarray, views, obj_pts, want_jac: bool, pattern=None):
    """Residuals (2N,) and, if asked, the sparse Jacobian (2N, n); ``pattern`` is
    :func:`_pattern`'s output for these views (computed here when not given)."""
    res = []
    vals = []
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
            dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = out[2:]
            Jr, Jt = J[:, 0:3], J[:, 3:6]
            vals.append(J[:, 6:15][:, intr_cols_local].ravel())
            vals.append(np.hstack([Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1]).ravel())
            if c in L.extr0:
                vals.append(np.hstack([Jr @ dr3dr2 + Jt @ dt3dr2, Jr @ dr3dt2 + Jt @ dt3dt2]).ravel())
    r = np.concatenate(res)
    if not want_jac:
        return r, None
    rows, cols = pattern if pattern is not None else _pattern(L, views)
    J = sp.csr_matrix((np.concatenate(vals), (rows, cols)), shape=(len(r), L.n))
    return r, J


def _huber_weights(r: np.ndarray, delta: float) -> tuple[np.ndarray, float]:
    """Per-coordinate IRLS weights from each corner's residual length; robust cost."""
    e = np.sqrt(r[0::2] ** 2 + r[1::2] ** 2)
    w = np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-300))
    cost = np.where(e <= delta, e * e, 2 * delta * e - delta * delta).sum()
    return np.repeat(w, 2), float(cost)


class _Normal:
    """The normal matrix ``H = J^T W J`` (sparse) split at column ``m``: cameras' unknowns
    before, board poses' after.  Each residual involves one board pose, so the pose part
    is block diagonal (6 x 6 per pose): ``A`` (m, m) and ``B`` (m, 6P) are kept dense,
    the pose blocks as ``(P, 6, 6)``; the full ``(n, n)`` matrix is never formed."""

    def __init__(self, H: sp.spmatrix, m: int):
        H = sp.csr_matrix(H)
        self.m, self.n = m, H.shape[0]
        self.P = (self.n - m) // 6
        self.diag = H.diagonal()
        # Jacobi scaling (unit diagonal): the unknowns' units differ by ~1e15 in H
        # (pixels of focal length against k3), which an unscaled inverse does not survive
        self.s = 1.0 / np.sqrt(np.maximum(self.diag, 1e-300))
        Hs = sp.diags(self.s) @ H @ sp.diags(self.s)
        self.A = Hs[:m, :m].toarray()
        self.B = Hs[:m, m:].toarray()
        Dc = sp.coo_matrix(Hs[m:, m:])
        self.Dd = np.zeros((self.P, 6, 6))
        np.add.at(self.Dd, (Dc.row // 6, Dc.row % 6, Dc.col % 6), Dc.data)

    def _parts(self, damp: np.ndarray | None):
        """Schur complement ``S``, pose blocks' inverses and ``B D^-1``, all scaled."""
        A, Dd = self.A, self.Dd
        if damp is not None:
            ds = damp * self.s ** 2
            A = A + np.diag(ds[:self.m])
            Dd = Dd + ds[self.m:].reshape(self.P, 6)[:, :, None] * np.eye(6)
        try:
            Dinv = np.linalg.inv(Dd)
        except np.linalg.LinAlgError:
            Dinv = np.linalg.pinv(Dd, hermitian=True)
        BD = np.einsum("mpj,pjk->mpk", self.B.reshape(self.m, self.P, 6), Dinv).reshape(self.m, 6 * self.P)
        return A - BD @ self.B.T, Dinv, BD

    def solve(self, g: np.ndarray, damp: np.ndarray | None = None) -> np.ndarray:
        """``(H + diag(damp))^-1 g`` by the Schur complement on the camera block (Triggs et
        al. 2000, sec. 6.1): the board poses are eliminated block by block, then one
        (m, m) system is solved."""
        S, Dinv, BD = self._parts(damp)
        gs = g * self.s
        gA, gD = gs[:self.m], gs[self.m:]
        try:
            xA = np.linalg.solve(S, gA - BD @ gD)
        except np.linalg.LinAlgError:
            xA = np.linalg.lstsq(S, gA - BD @ gD, rcond=None)[0]
        xD = np.einsum("pjk,pk->pj", Dinv, (gD - self.B.T @ xA).reshape(-1, 6)).ravel()
        return np.concatenate([xA, xD]) * self.s

    def inverse(self, scale: float) -> "Covariance":
        """``scale * H^-1`` in block form (the pseudo-inverse of the camera block's Schur
        complement where that is singular)."""
        S, Dinv, BD = self._parts(None)
        Sinv = np.linalg.pinv(0.5 * (S + S.T), hermitian=True)
        sA, sD = self.s[:self.m], self.s[self.m:]
        sDp = sD.reshape(self.P, 6)
        return Covariance(self.m, scale * (sA[:, None] * Sinv * sA[None, :]),
                          scale * (sDp[:, :, None] * Dinv * sDp[:, None, :]),
                          BD / sA[:, None] * sD[None, :])


@dataclass
class Covariance:
    """Covariance of every unknown, ``sigma^2 H^-1``, kept in the block form of the Schur
    complement (``H`` split at ``m``: cameras, then board poses):
    ``cov_AA = cams``, ``cov_AD = -cams BD``, ``cov_DD = blockdiag(poses) + BD^T cams BD``,
    with ``cams`` (m, m), ``poses`` (P, 6, 6) and ``BD = B D^-1`` (m, 6P)."""

    m: int
    cams: np.ndarray
    poses: np.ndarray
    BD: np.ndarray

    def quadratic(self, Jq: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """``(k, 2, 2)``: ``J C J^T`` for ``Jq (k, 2, len(cols))``, the derivatives of k
        image points with respect to the unknowns at columns ``cols``.  With
        ``J = [J_A J_D]`` this is ``U cams U^T + J_D blockdiag(poses) J_D^T``, where
        ``U = J_A - J_D BD^T``: never the full ``(n, n)`` covariance."""
        k = len(Jq)
        cols = np.asarray(cols)
        inA = cols < self.m
        JA = np.zeros((k, 2, self.m))
        JA[:, :, cols[inA]] = Jq[:, :, inA]
        P = self.poses.shape[0]
        JD = np.zeros((k, 2, 6 * P))
        JD[:, :, cols[~inA] - self.m] = Jq[:, :, ~inA]
        U = JA.reshape(2 * k, self.m) - JD.reshape(2 * k, -1) @ self.BD.T
        UC = (U @ self.cams).reshape(k, 2, self.m)
        U = U.reshape(k, 2, self.m)
        JD4 = JD.reshape(k, 2, P, 6)
        T = np.einsum("nipa,pab->nipb", JD4, self.poses)
        return np.einsum("nik,njk->nij", UC, U) + np.einsum("nipb,njpb->nij", T, JD4)


def _lm(L, x, views, obj_pts, mask, huber_px, max_iter, tol, pattern):
    lam = 1e-3
    m = L.n - 6 * len(L.poses)  # cameras' unknowns first, then the board poses'
    r, J = _evaluate(L, x, views, obj_pts, True, pattern)
    w, cost = _huber_weights(r * mask, huber_px)
    w = w * mask
    it = 0
    for it in range(1, max_iter + 1):
        Jw = sp.diags(w) @ J
        N = _Normal(J.T @ Jw, m)
        g = J.T @ (w * r)
        D = np.maximum(N.diag, 1e-9 * max(N.diag.max(), 1.0))
        improved = False
        for _ in range(12):
            dx = N.solve(-g, lam * D)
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
        r, J = _evaluate(L, x, views, obj_pts, True, pattern)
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
    pattern = _pattern(L, views)
    x, r, J, w, it1 = _lm(L, x, views, obj_pts, mask, huber_px, max_iter, tol, pattern)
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
        x, r, J, w, it2 = _lm(L, x, views, obj_pts, mask, huber_px, max_iter, tol, pattern)
    # Covariance at the optimum: sigma^2 (J^T W J)^-1 (Gauss-Newton approximation).
    N = _Normal(J.T @ (sp.diags(w) @ J), L.n - 6 * len(L.poses))
    dof = max(int(mask.sum()) - L.n, 1)
    sigma2 = float(np.sum(w * r * r) / dof)
    cov = N.inverse(sigma2)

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
        ci[np.ix_(fidx, fidx)] = cov.cams[k:k + L.nf, k:k + L.nf]
        cov_i[c] = ci
        if c in L.extr0:
            k = L.extr0[c]
            cov_e[c] = cov.cams[k:k + 6, k:k + 6]
        else:
            cov_e[c] = np.zeros((6, 6))
    board = {p: (rotmat(x[L.pose0[p]:L.pose0[p] + 3]), x[L.pose0[p] + 3:L.pose0[p] + 6].copy()) for p in poses}
    layout = {"free": L.free.copy(), "intr": dict(L.intr0), "extr": dict(L.extr0), "pose": dict(L.pose0)}
    return BAResult(out_K, out_d, out_R, out_t, board, res2, obs_cam, obs_pose, obs_px, inlier, rms,
                    sigma2, cov_i, cov_e, it1 + it2, time.perf_counter() - t0, rejected_views, cov, layout)
