"""Bundle adjustment and rig solving on pure-math synthetic observations (tests/calib/simrig.py):
exactness without noise, accuracy consistent with the reported covariance with noise,
the vectorised projection against OpenCV's, the analytic Jacobian against finite
differences and the per-view normal equations against J^T W J, outlier handling, the
gauge and scale, and disconnected cameras."""

import cv2
import numpy as np
import pytest
import scipy.sparse as sp

from calib import bundle as B
from calib.evaluate import rig_errors, summary
from calib.solve import DisconnectedCameras, solve_rig
from calib.targets import BoardSpec
from capture_pipeline.exchange.rig import camera_entry
from tests.calib.simrig import make_observations, make_rig

SPEC = BoardSpec("charuco", 10, 8, 25.0, 18.0)
OBJ = SPEC.object_points()


def as_rig(cams, K=None, dist=None, extr=None):
    out = {"units": "mm", "cameras": {}}
    for c, cam in cams.items():
        out["cameras"][f"c{c}"] = camera_entry(cam["size"], cam["K"] if K is None else K[c],
                                               cam["dist"] if dist is None else dist[c],
                                               cam["R"] if extr is None else extr[c][0],
                                               cam["t"] if extr is None else extr[c][1])
    return out


def solved_rig(cams, sol):
    return as_rig(cams, sol.ba.K, sol.ba.dist, {c: (sol.ba.R[c], sol.ba.t[c]) for c in cams})


def _small_problem():
    cams = make_rig(3, seed=4)
    dets, board = make_observations(cams, OBJ, n_poses=8, seed=5)
    # Express everything in camera 0's frame (the solver's gauge: camera 0 fixed at I, 0).
    R0, t0 = cams[0]["R"], cams[0]["t"]
    for cam in cams.values():
        cam["R"], cam["t"] = cam["R"] @ R0.T, cam["t"] - cam["R"] @ R0.T @ t0
    board = {p: (R0 @ R, R0 @ t + t0) for p, (R, t) in board.items()}
    views = [(c, p, *dets[c][p]) for c in cams for p in dets[c]]
    L = B._Layout(sorted(cams), sorted({v[1] for v in views}), "k1k2p1p2k3", 0)
    x = B._pack(L, {c: cams[c]["K"] for c in cams}, {c: cams[c]["dist"] for c in cams},
                {c: B.rodrigues(cams[c]["R"]) + 0.01 for c in cams}, {c: cams[c]["t"] for c in cams},
                {p: B.rodrigues(board[p][0]) for p in board}, {p: board[p][1] for p in board})
    return L, x, views, B._Obs(L, views, OBJ)


def _sparse_jacobian(L, obs, J: np.ndarray) -> sp.csr_matrix:
    """:func:`_evaluate`'s Jacobian as the sparse ``(2N, n)`` matrix, rows (corner, u/v)
    in the order of ``views`` (for checks)."""
    nf = L.nf
    Jn = J.transpose(0, 3, 2, 1)[obs.valid]                                 # (N, 2, q)
    ci = np.broadcast_to(obs.vcam[:, None], obs.valid.shape)[obs.valid]
    pi = np.broadcast_to(obs.vpose[:, None], obs.valid.shape)[obs.valid]
    intr0 = np.array([L.intr0[c] for c in L.cams])
    extr0 = np.array([L.extr0.get(c, -1) for c in L.cams])
    pose0 = np.array([L.pose0[p] for p in L.poses])
    rr = np.arange(2 * obs.N).reshape(obs.N, 2)
    rows, cols, vals = [], [], []
    for k0, c0, width in ((0, intr0[ci], nf), (nf, extr0[ci], 6), (nf + 6, pose0[pi], 6)):
        keep = c0 >= 0
        rows.append(np.repeat(rr[keep][:, :, None], width, axis=2).ravel())
        cols.append(np.broadcast_to((c0[keep][:, None] + np.arange(width))[:, None, :],
                                    (int(keep.sum()), 2, width)).ravel())
        vals.append(Jn[keep][:, :, k0:k0 + width].ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(2 * obs.N, L.n))


def test_residuals_match_opencv_projection():
    """The vectorised projection (calib.bundle._evaluate) is OpenCV's: residuals equal
    cv2.projectPoints of the composed pose minus the observations to 1e-9 px."""
    L, x, views, obs = _small_problem()
    r = obs.flat(B._evaluate(L, x, obs, False)[0])
    ref = []
    for (c, p, ids, px) in views:
        K, d = B._intr(L, x, c)
        rc, tc = B._extr(L, x, c)
        k = L.pose0[p]
        r3, t3 = cv2.composeRT(x[k:k + 3], x[k + 3:k + 6], rc, tc)[:2]
        ref.append(cv2.projectPoints(OBJ[ids], r3, t3, K, d)[0].reshape(-1, 2) - px)
    assert np.abs(r - np.concatenate(ref)).max() < 1e-9


def test_jacobian_matches_finite_differences():
    """Analytic Jacobian blocks against central differences (40 random unknowns), and the
    block normal equations (calib.bundle._normal) equal J^T W J, J^T W r of the sparse
    Jacobian with random per-corner weights to 1e-10 relative."""
    L, x, views, obs = _small_problem()
    rpad, Jpad = B._evaluate(L, x, obs, True)
    r = obs.flat(rpad)
    Jsp = _sparse_jacobian(L, obs, Jpad)
    J = Jsp.toarray()
    rng = np.random.default_rng(0)
    for k in rng.choice(L.n, 40, replace=False):
        h = 1e-6 * max(1.0, abs(x[k]))
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        fd = ((B._evaluate(L, xp, obs, False)[0] - B._evaluate(L, xm, obs, False)[0])
              .transpose(0, 2, 1)[obs.valid].ravel() / (2 * h))
        assert np.abs(J[:, k] - fd).max() <= 1e-4 * max(1.0, np.abs(fd).max()), k
    w = rng.uniform(0.2, 1.0, obs.N)
    A, Bm, Dd, g = B._normal(L, obs, rpad, Jpad, w)
    H = J.T @ (np.repeat(w, 2)[:, None] * J)
    m = len(A)
    scale = np.abs(H).max()
    assert np.abs(A - H[:m, :m]).max() <= 1e-10 * scale
    assert np.abs(Bm - H[:m, m:]).max() <= 1e-10 * scale
    for p in range(len(Dd)):
        assert np.abs(Dd[p] - H[m + 6 * p:m + 6 * p + 6, m + 6 * p:m + 6 * p + 6]).max() <= 1e-10 * scale
    assert np.count_nonzero(np.abs(H[m:, m:]) > 0) == np.count_nonzero(Dd)  # block diagonal
    gr = J.T @ (np.repeat(w, 2) * r.ravel())
    assert np.abs(g - gr).max() <= 1e-10 * np.abs(gr).max()


def test_noise_free_rig_is_recovered_exactly():
    cams = make_rig(6, seed=1)
    dets, _ = make_observations(cams, OBJ, n_poses=40, noise_px=0.0, seed=2)
    sol = solve_rig(dets, OBJ, {c: cams[c]["size"] for c in cams})
    s = summary(rig_errors(solved_rig(cams, sol), as_rig(cams)))
    assert s["centre_mm"] < 1e-5 and s["angle_deg"] < 1e-5 and s["fx_rel"] < 1e-9
    assert max(sol.ba.rms_px.values()) < 1e-6
    # Gauge: camera 0 at the origin; scale: metric (the board's 25 mm squares).
    assert np.allclose(sol.ba.R[0], np.eye(3)) and np.allclose(sol.ba.t[0], 0)
    Rg0, tg0 = cams[0]["R"], cams[0]["t"]
    Cg1 = -cams[1]["R"].T @ cams[1]["t"]
    d_gt = np.linalg.norm(Rg0 @ Cg1 + tg0)
    assert np.linalg.norm(-sol.ba.R[1].T @ sol.ba.t[1]) == pytest.approx(d_gt, rel=1e-8)


@pytest.fixture(scope="module")
def noisy():
    cams = make_rig(8, seed=0)
    dets, board = make_observations(cams, OBJ, n_poses=120, noise_px=0.2, seed=1)
    sol = solve_rig(dets, OBJ, {c: cams[c]["size"] for c in cams})
    return cams, dets, sol


def test_noisy_rig_accuracy_and_reported_uncertainty(noisy):
    cams, dets, sol = noisy
    # RMS of a 2-D residual with 0.2 px per axis: 0.2*sqrt(2) minus the fitted share.
    for c in cams:
        assert 0.25 < sol.ba.rms_px[c] < 0.29
    assert np.sqrt(sol.ba.sigma2) == pytest.approx(0.2, rel=0.05)
    errs = rig_errors(solved_rig(cams, sol), as_rig(cams))
    for c in cams:
        std = np.sqrt(np.diag(sol.ba.cov_intr[c]))
        e = errs[f"c{c}"]
        # Focal and principal point errors are within 4 of their reported sigmas.
        assert abs(e["fx_rel"] * cams[c]["K"][0, 0]) < 4 * std[0] + 1e-9
        assert abs(e["cx_px"]) < 4 * std[2] and abs(e["cy_px"]) < 4 * std[3]
        # This simulated rig has narrow lenses (f = 2 W) seeing a small board: the
        # principal point is the weakest parameter (sigma ~1 px) and dominates the
        # orientation error; centres are sub-millimetre.
        assert e["centre_mm"] < 1.0 and e["angle_deg"] < 0.15


def test_global_bundle_beats_chained_initialisation(noisy):
    cams, dets, sol = noisy
    chained = as_rig(cams, {c: sol.fits[c].K for c in cams}, {c: sol.fits[c].dist for c in cams}, sol.init_extr)
    e_chain = summary(rig_errors(chained, as_rig(cams)))
    e_ba = summary(rig_errors(solved_rig(cams, sol), as_rig(cams)))
    assert e_ba["centre_mm"] < 0.7 * e_chain["centre_mm"]
    assert e_ba["angle_deg"] < 0.7 * e_chain["angle_deg"]


def test_outlier_corners_are_dropped():
    cams = make_rig(5, seed=7)
    dets, _ = make_observations(cams, OBJ, n_poses=40, noise_px=0.1, seed=8)
    rng = np.random.default_rng(9)
    bad = 0
    for c in dets:
        for p in list(dets[c])[:3]:
            ids, px = dets[c][p]
            px = px.copy()
            k = rng.choice(len(ids), 3, replace=False)
            px[k] += rng.choice([-1, 1], (3, 2)) * rng.uniform(8, 20, (3, 2))
            dets[c][p] = (ids, px)
            bad += 3
    sol = solve_rig(dets, OBJ, {c: cams[c]["size"] for c in cams})
    assert (~sol.ba.inlier).sum() == bad
    s = summary(rig_errors(solved_rig(cams, sol), as_rig(cams)))
    assert s["centre_mm"] < 2.0 and max(sol.ba.rms_px.values()) < 0.16


def test_disconnected_cameras_are_named():
    cams = make_rig(4, seed=3)
    dets, _ = make_observations(cams, OBJ, n_poses=30, noise_px=0.1, seed=4)
    # Cameras 2 and 3 only ever see poses no other camera sees: renumber theirs.
    for c in (2, 3):
        dets[c] = {p + 1000: v for p, v in dets[c].items()}
    with pytest.raises(DisconnectedCameras) as exc:
        solve_rig(dets, OBJ, {c: cams[c]["size"] for c in cams})
    assert exc.value.cams == [2, 3]


def test_frames_projection_uncertainty_matches_monte_carlo():
    """calib.uncertainty.projection_uncertainty_frames (mrcal's definition: a point fixed
    relative to the observed board poses) predicts the spread of that point's projection
    over re-calibrations with fresh pixel noise: the median ratio of the observed to the
    predicted worst-direction sigma over the image is within [0.6, 1.6] (12 trials)."""
    from calib.uncertainty import grid_pixels, projection_uncertainty_frames, unproject
    from capture_pipeline.geometry.camera import project

    cams = make_rig(3, seed=11)
    clean, board = make_observations(cams, OBJ, n_poses=30, noise_px=0.0, seed=12)
    rng = np.random.default_rng(13)
    size, c, depth, noise = cams[1]["size"], 1, 1200.0, 0.2
    px = grid_pixels(size, 8, 6)
    cam = cams[c]
    p_true = (unproject(px, cam["K"], cam["dist"], depth) - cam["t"]) @ cam["R"]
    b = {p: (p_true - tb) @ Rb for p, (Rb, tb) in board.items()}   # the point in each board's frame
    qs, pred = [], None
    for k in range(13):
        dets = {cc: {p: (ids, uv + rng.normal(0, noise, uv.shape)) for p, (ids, uv) in d.items()}
                for cc, d in clean.items()}
        sol = solve_rig(dets, OBJ, {cc: cams[cc]["size"] for cc in cams})
        if k == 0:
            pred = projection_uncertainty_frames(sol.ba, c, size, depth, 8, 6).ravel()
            continue
        poses = sorted(sol.ba.board)
        pw = np.mean([b[p] @ sol.ba.board[p][0].T + sol.ba.board[p][1] for p in poses], axis=0)
        q, _ = project(pw, sol.ba.K[c], sol.ba.dist[c], sol.ba.R[c], sol.ba.t[c])
        qs.append(q)
    qs = np.array(qs)                                   # (trials, n, 2)
    d = qs - qs.mean(0)
    C = np.einsum("tni,tnj->nij", d, d) / (len(qs) - 1)
    lam = np.linalg.eigvalsh(C)[:, -1]
    ratio = np.sqrt(lam) / pred
    print("median observed/predicted", np.median(ratio), "predicted mean px", pred.mean())
    assert 0.6 < np.median(ratio) < 1.6, (np.median(ratio), pred.mean())
