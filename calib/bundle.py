"""One global bundle adjustment over a rig: all intrinsics, extrinsics and board poses.

Unknowns: per camera ``(fx, fy, cx, cy, k1, k2, p1, p2, k3)`` (the distortion model's
free subset) and a world-to-camera pose (rotation vector, translation mm; camera
``root`` is fixed at the origin: the gauge); per board pose a world-from-board pose.
Board corners are known in mm, so the scale is metric.  Observations: ``views``, a
list of ``(cam, pose, ids (n,), pixels (n, 2))``.

Residual of a corner: ``project(K, dist, T_cam T_pose X) - observed`` (pixels), OpenCV's
camera model, evaluated for all corners at once (views padded to the longest, every
per-corner quantity a contiguous ``(V, M)`` array).  The Jacobian is analytic (the
rotation derivatives from ``cv2.Rodrigues``) and sparse: one camera, one board pose per
view, so the normal equations are summed per view (one batched ``(q, 2M) x (2M, q)``
product) and kept in block form, the board poses eliminated by the Schur complement.
Solved by Levenberg-Marquardt (Marquardt's diagonal damping, lowered 10x after a step
whose gain ratio exceeds 0.75) with a Huber loss on each corner's residual length
(iteratively reweighted), after Triggs et al., "Bundle adjustment - a modern synthesis",
2000, and Madsen, Nielsen & Tingleff, "Methods for non-linear least squares problems",
2004 (gain ratio).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from calib.intrinsics import MODELS
from capture_pipeline.geometry.camera import pinhole_pixels
from capture_pipeline.geometry.rotation import rodrigues, rotmat, rotmats

N_INTR = 9  # fx, fy, cx, cy, k1, k2, p1, p2, k3
#: LM damping divisor after a step the quadratic model predicted well (gain ratio > 0.75);
#: 3 otherwise.  With 3 throughout the 24-camera rig took 13 iterations, with 10 it takes 8
#: to the same optimum (cost equal to 1e-11 relative).
LM_FAST_DOWN = 10.0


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


class _Layout:
    """Where each unknown lives in the parameter vector."""

    def __init__(self, cams: list[int], poses: list[int], model: str, root: int, hold: dict | None = None):
        self.cams, self.poses, self.root = cams, poses, root
        self.free = np.array([True] * 4 + list(MODELS[model]))
        self.nf = int(self.free.sum())
        self.intr0, self.extr0, self.pose0 = {}, {}, {}
        held = []
        k = 0
        for c in cams:
            self.intr0[c] = k
            # hold[c]: (9,) bool, intrinsics of camera c held at their initial values
            h = np.asarray((hold or {}).get(c, np.zeros(N_INTR, bool)), bool)[self.free]
            held += list(k + np.flatnonzero(h))
            k += self.nf
        for c in cams:
            if c != root:
                self.extr0[c] = k
                k += 6
        for p in poses:
            self.pose0[p] = k
            k += 6
        self.n = k
        self.held = np.array(held, dtype=np.int64)   # parameter indices (all in the camera block)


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


class _Obs:
    """Every observed corner of ``views``, in views padded to ``M`` corners (the most any
    view has), coordinates first: ``X (V, 3, M)`` board points mm, ``px (V, 2, M)``
    pixels, ``valid (V, M)`` (False in the padding, which repeats the view's first
    corner); per view the layout index of its camera ``vcam (V,)`` and board pose
    ``vpose (V,)``.  ``valid``'s row-major order is the corners' order in ``views``."""

    def __init__(self, L: "_Layout", views, obj_pts: np.ndarray):
        cam_ix = {c: i for i, c in enumerate(L.cams)}
        pose_ix = {p: i for i, p in enumerate(L.poses)}
        n = np.array([len(v[2]) for v in views])
        self.V, self.N, self.M = len(views), int(n.sum()), int(n.max())
        self.vcam = np.array([cam_ix[v[0]] for v in views])
        self.vpose = np.array([pose_ix[v[1]] for v in views])
        self.valid = np.arange(self.M)[None, :] < n[:, None]
        obj = np.asarray(obj_pts, np.float64)
        ids = np.concatenate([v[2] for v in views])
        X = np.repeat(obj[ids[np.r_[0, np.cumsum(n)[:-1]]]][:, None, :], self.M, axis=1)
        X[self.valid] = obj[ids]
        px = np.zeros((self.V, self.M, 2))
        px[self.valid] = np.concatenate([np.asarray(v[3], np.float64).reshape(-1, 2) for v in views])
        self.X = np.ascontiguousarray(X.transpose(0, 2, 1))
        self.px = np.ascontiguousarray(px.transpose(0, 2, 1))

    def flat(self, a: np.ndarray) -> np.ndarray:
        """``(V, k, M)`` -> ``(N, k)``: one row per corner, in the order of ``views``."""
        return a.transpose(0, 2, 1)[self.valid]


def _unpack(L: "_Layout", x: np.ndarray):
    """``x`` -> per camera intrinsics ``(C, 9)``, rotation vectors and translations
    ``(C, 3)`` (the root's zero) and per board pose ``(P, 3)`` each."""
    C, P = len(L.cams), len(L.poses)
    intr = np.zeros((C, N_INTR))
    ex = np.zeros((C, 6))
    for i, c in enumerate(L.cams):
        intr[i, L.free] = x[L.intr0[c]:L.intr0[c] + L.nf]
        if c in L.extr0:
            ex[i] = x[L.extr0[c]:L.extr0[c] + 6]
    po = x[L.n - 6 * P:].reshape(P, 6)  # the board poses are the last block, in L.poses order
    return intr, ex[:, :3], ex[:, 3:], po[:, :3], po[:, 3:]


def _evaluate(L: "_Layout", x: np.ndarray, obs: _Obs, want_jac: bool):
    """Residuals ``(V, 2, M)`` px (projection - observation; 0 in the padding) and, if
    asked, the Jacobian ``(V, nf + 12, 2, M)`` of each corner's residual over its camera's
    free intrinsics, its camera's (rvec, t) (zero for the root) and its board pose's
    (rvec, t), in that order (the padding's is a real corner's: weight it 0).  OpenCV's
    model (pinhole, radial k1 k2 k3, tangential p1 p2), vectorised over all corners with
    every per-corner quantity a contiguous (V, M) array; derivatives analytic."""
    intr, rc, tc, rp, tp = _unpack(L, x)
    Rc, dRc = rotmats(rc)
    Rp, dRp = rotmats(rp)
    vc, vp = obs.vcam, obs.vpose
    V, M = obs.valid.shape
    Rcv = Rc[vc]
    Y = np.matmul(Rp[vp], obs.X) + tp[vp][:, :, None]                      # world, mm
    Xc = np.matmul(Rcv, Y) + tc[vc][:, :, None]                             # camera, mm
    iz = 1.0 / Xc[:, 2]
    a, b = Xc[:, 0] * iz, Xc[:, 1] * iz
    cam = tuple(v[:, None] for v in intr[vc].T)   # fx, fy, cx, cy, k1, k2, p1, p2, k3: (V, 1) each
    if not want_jac:
        u, v = pinhole_pixels(a, b, cam)
    else:
        u, v, J_intr, G = pinhole_pixels(a, b, cam, iz)
    res = np.stack([u, v], axis=1) - obs.px
    res *= obs.valid[:, None, :]
    if not want_jac:
        return res, None
    nf = L.nf
    J = np.empty((V, nf + 12, 2, M))
    # d(u, v) / d(fx, fy, cx, cy, k1, k2, p1, p2, k3), the free ones
    for k, j in enumerate(np.where(L.free)[0]):
        J[:, k, 0], J[:, k, 1] = J_intr[j]
    # G = d(u, v) / d Xc (camera.pinhole_pixels), chained with the two poses' derivatives
    # d Xc / d rc_j = dRc/dr_j Y, d Y / d rp_j = dRp/dr_j X: (V, 9, M), row 3 j + k
    dRY = np.matmul(dRc[vc].reshape(V, 9, 3), Y)
    dRX = np.matmul(dRp[vp].reshape(V, 9, 3), obs.X)
    GR = [[sum(G[i][k] * Rcv[:, k, m, None] for k in range(3)) for m in range(3)] for i in range(2)]
    for i in range(2):
        for j in range(3):
            J[:, nf + j, i] = sum(G[i][k] * dRY[:, 3 * j + k] for k in range(3))
            J[:, nf + 3 + j, i] = G[i][j]
            J[:, nf + 6 + j, i] = sum(GR[i][k] * dRX[:, 3 * j + k] for k in range(3))
            J[:, nf + 9 + j, i] = GR[i][j]
    if L.root in L.cams:
        J[vc == L.cams.index(L.root), nf:nf + 6] = 0.0
    return res, J


def _normal(L: "_Layout", obs: _Obs, res: np.ndarray, J: np.ndarray, w: np.ndarray):
    """Normal equations ``J^T W J`` and ``J^T W r`` (``w (N,)`` per-corner weights) in the
    block form :class:`_Normal` takes: camera unknowns ``A (m, m)``, camera x pose
    ``B (m, 6P)``, pose blocks ``(P, 6, 6)``, gradient ``(n,)``.  Summed per view (one
    camera, one pose: one batched product), then per camera and per pose."""
    nf = L.nf
    q = nf + 12
    sw = np.zeros(obs.valid.shape)
    sw[obs.valid] = np.sqrt(w)
    Jw = (J * sw[:, None, None, :]).reshape(obs.V, q, 2 * obs.M)
    rw = (res * sw[:, None, :]).reshape(obs.V, 2 * obs.M, 1)
    Hv = np.matmul(Jw, Jw.transpose(0, 2, 1))                               # (V, q, q)
    gv = np.matmul(Jw, rw)[:, :, 0]                                         # (V, q)
    C, P = len(L.cams), len(L.poses)
    nc = nf + 6
    Hc = np.zeros((C, nc, nc))
    np.add.at(Hc, obs.vcam, Hv[:, :nc, :nc])
    Dd = np.zeros((P, 6, 6))
    np.add.at(Dd, obs.vpose, Hv[:, nc:, nc:])
    gc = np.zeros((C, nc))
    np.add.at(gc, obs.vcam, gv[:, :nc])
    gp = np.zeros((P, 6))
    np.add.at(gp, obs.vpose, gv[:, nc:])
    m = L.n - 6 * P
    # each camera's columns; the root's (rvec, t) go to a sink row/column m, dropped
    ix = np.array([np.r_[L.intr0[c]:L.intr0[c] + nf, (L.extr0[c] + np.arange(6)) if c in L.extr0 else np.full(6, m)]
                   for c in L.cams])                                         # (C, nc)
    A = np.zeros((m + 1, m + 1))
    A[ix[:, :, None], ix[:, None, :]] += Hc
    B = np.zeros((m + 1, 6 * P))
    pc = 6 * obs.vpose[:, None] + np.arange(6)[None, :]                       # (V, 6) pose columns in B
    np.add.at(B, (ix[obs.vcam][:, :, None], pc[:, None, :]), Hv[:, :nc, nc:])
    gA = np.zeros(m + 1)
    np.add.at(gA, ix, gc)
    A, B, gA = A[:m, :m], B[:m], gA[:m]
    if len(L.held):   # held unknowns: identity rows, no coupling, no gradient: their step is 0
        A[L.held, :] = 0.0
        A[:, L.held] = 0.0
        A[L.held, L.held] = 1.0
        B[L.held, :] = 0.0
        gA[L.held] = 0.0
    return A, B, Dd, np.r_[gA, gp.ravel()]


def _huber_weights(r: np.ndarray, delta: float) -> tuple[np.ndarray, float]:
    """Per-corner IRLS weights ``(N,)`` from each corner's residual length (``r (N, 2)``)
    and the robust cost."""
    e = np.sqrt(np.sum(r * r, axis=1))
    w = np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-300))
    cost = np.where(e <= delta, e * e, 2 * delta * e - delta * delta).sum()
    return w, float(cost)


class _Normal:
    """The normal matrix ``H = J^T W J`` split at column ``m``: cameras' unknowns before,
    board poses' after.  Each residual involves one board pose, so the pose part is block
    diagonal (6 x 6 per pose): ``A`` (m, m) and ``B`` (m, 6P) are dense, the pose blocks
    ``(P, 6, 6)``; the full ``(n, n)`` matrix is never formed."""

    def __init__(self, A: np.ndarray, B: np.ndarray, Dd: np.ndarray):
        self.m = len(A)
        self.P = len(Dd)
        self.n = self.m + 6 * self.P
        self.diag = np.r_[np.diag(A), np.einsum("pii->pi", Dd).ravel()]
        # Jacobi scaling (unit diagonal): the unknowns' units differ by ~1e15 in H
        # (pixels of focal length against k3), which an unscaled inverse does not survive
        self.s = 1.0 / np.sqrt(np.maximum(self.diag, 1e-300))
        sA, sD = self.s[:self.m], self.s[self.m:]
        self.A = sA[:, None] * A * sA[None, :]
        self.B = sA[:, None] * B * sD[None, :]
        sDp = sD.reshape(self.P, 6)
        self.Dd = sDp[:, :, None] * Dd * sDp[:, None, :]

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


def _lm(L, x, obs, mask, huber_px, max_iter, tol):
    """Levenberg-Marquardt on the Huber cost of the corners with ``mask`` (N,) 1; returns
    the solution, its residuals (N, 2), the weights and the normal matrix there."""
    lam = 1e-3
    rpad, J = _evaluate(L, x, obs, True)
    r = obs.flat(rpad)
    w, cost = _huber_weights(r * mask[:, None], huber_px)
    w = w * mask
    it = 0
    for it in range(1, max_iter + 1):
        A, B, Dd, g = _normal(L, obs, rpad, J, w)
        N = _Normal(A, B, Dd)
        D = np.maximum(N.diag, 1e-9 * max(N.diag.max(), 1.0))
        improved = False
        for _ in range(12):
            dx = N.solve(-g, lam * D)
            xn = x + dx
            rn = obs.flat(_evaluate(L, xn, obs, False)[0])
            _, cn = _huber_weights(rn * mask[:, None], huber_px)
            if np.isfinite(cn) and cn < cost:
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        rel = (cost - cn) / max(cost, 1e-300)
        # gain ratio: actual over predicted decrease of the (IRLS-weighted) quadratic model,
        # F - L(dx) = lam dx^T D dx - g^T dx; where the model is good the damping goes
        # down fast (the k1/k2/k3 valley needs lam ~1e-7 of the scaled diagonal)
        pred = float(lam * dx @ (D * dx) - g @ dx)
        rho = (cost - cn) / pred if pred > 0 else 0.0
        x = xn
        lam = max(lam / (LM_FAST_DOWN if rho > 0.75 else 3.0), 1e-9)
        rpad, J = _evaluate(L, x, obs, True)
        r = obs.flat(rpad)
        w, cost = _huber_weights(r * mask[:, None], huber_px)
        w = w * mask
        if rel < tol or np.max(np.abs(dx)) < 1e-12:
            break
    A, B, Dd, _ = _normal(L, obs, rpad, J, w)
    return x, r, w, _Normal(A, B, Dd), it


def bundle_adjust(views: list[tuple[int, int, np.ndarray, np.ndarray]], obj_pts: np.ndarray,
                  K0: dict, dist0: dict, extr0: dict, board0: dict, *, model: str = "k1k2p1p2k3",
                  root: int = 0, huber_px: float = 1.0, outlier_px: float = 5.0,
                  outlier_sigmas: float = 5.0, max_iter: int = 100, tol: float = 1e-10,
                  hold: dict | None = None) -> BAResult:
    """Refine everything at once from initial values (``extr0[c] = (R, t)`` world-to-camera,
    ``board0[p] = (R, t)`` world-from-board).  Corners whose residual exceeds
    ``max(outlier_px, outlier_sigmas x robust sigma)`` after a first solve are dropped
    and the problem solved again.  ``hold[c]`` ``(9,)`` bool (fx, fy, cx, cy, k1, k2, p1,
    p2, k3): camera ``c``'s intrinsics held at their initial values (a camera whose lens
    model has fewer terms than ``model``, or known intrinsics); their covariance is 0."""
    from threadpoolctl import threadpool_limits

    # One BLAS thread: the products are small (q x q per view, (m, m) Schur complement),
    # and a busy second core makes threaded BLAS spin (an eigh 80x slower measured).
    with threadpool_limits(limits=1, user_api="blas"):
        return _bundle_adjust(views, obj_pts, K0, dist0, extr0, board0, model, root, huber_px,
                              outlier_px, outlier_sigmas, max_iter, tol, hold)


def _bundle_adjust(views, obj_pts, K0, dist0, extr0, board0, model, root, huber_px, outlier_px,
                   outlier_sigmas, max_iter, tol, hold=None) -> BAResult:
    t0 = time.perf_counter()
    cams = sorted({v[0] for v in views})
    poses = sorted({v[1] for v in views})
    L = _Layout(cams, poses, model, root, hold)
    rv = {c: rodrigues(extr0[c][0]) for c in cams}
    tv = {c: np.asarray(extr0[c][1], np.float64) for c in cams}
    prv = {p: rodrigues(board0[p][0]) for p in poses}
    ptv = {p: np.asarray(board0[p][1], np.float64) for p in poses}
    dist0 = {c: np.where(np.r_[MODELS[model]], np.asarray(dist0[c], np.float64)[:5], 0.0) for c in cams}
    x = _pack(L, K0, dist0, rv, tv, prv, ptv)
    obs = _Obs(L, views, obj_pts)
    mask = np.ones(obs.N)
    x, r, w, N, it1 = _lm(L, x, obs, mask, huber_px, max_iter, tol)
    e = np.sqrt(np.sum(r * r, axis=1))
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
        mask = inlier.astype(np.float64)
        x, r, w, N, it2 = _lm(L, x, obs, mask, huber_px, max_iter, tol)
    # Covariance at the optimum: sigma^2 (J^T W J)^-1 (Gauss-Newton approximation).
    dof = max(2 * int(mask.sum()) - L.n + len(L.held), 1)
    sigma2 = float(np.sum(w[:, None] * r * r) / dof)
    cov = N.inverse(sigma2)
    if len(L.held):   # held unknowns are known: no variance, no covariance
        cov.cams[L.held, :] = 0.0
        cov.cams[:, L.held] = 0.0
        cov.BD[L.held, :] = 0.0

    obs_cam = np.concatenate([np.full(len(v[2]), v[0]) for v in views])
    obs_pose = np.concatenate([np.full(len(v[2]), v[1]) for v in views])
    obs_px = np.concatenate([v[3] for v in views])
    res2 = r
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
