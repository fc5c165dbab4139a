"""Calibration benchmark (issue 4): our global bundle adjustment against its peers on the
same corner detections of the synthetic 24-camera rig (1/4 scale, noise on).

Peers:
- ``chained``: what most labs write by hand: ``cv2.calibrateCamera`` per camera, then
  ``cv2.stereoCalibrate`` (intrinsics fixed) for every edge of the same maximum-weight
  spanning tree of the camera graph (on the corners both cameras saw of their shared
  board poses), relative poses composed from camera 0 down the tree.
- ``mrcal`` (Kogan, http://mrcal.secretsauce.net), when the system python has it
  (Debian ``python3-mrcal``): its ``mrcal.optimize`` on the same detections (LENSMODEL_
  OPENCV5, flat board), seeded with the chained solution, run in a subprocess by
  ``/usr/bin/python3`` on exported arrays, twice: "plain" (no outlier rejection, no
  regularisation: the least-squares problem ours solves; our Huber knee of 1 px touches
  6 of the 146k corners) and with mrcal's defaults (outlier rejection, regularisation).

Intrinsics comparison: per camera the RMS over a 24x18 imager grid of the projection
difference at the board's median distance after the implied rotation + translation
between the two cameras' frames (mrcal.projection_diff's definition), divided by the
compared mrcal solution's own projection uncertainty (mrcal.projection_uncertainty,
rms-stdev) at the same points.  The implied transform is fitted here by Gauss-Newton in
pixels over the whole grid to convergence: mrcal.projection_diff fits it on the central
min(W, H)/6 disc only, from a random start with scipy's default tolerances, and on this
rig its diff of a model with ITSELF is 0.03-0.06 px, 5-10x the uncertainty (reported as
``projection_diff_self_px_max``, and its ratios as ``mrcal_projection_diff_ratio_*``).
mrcal plain and mrcal defaults are also compared with each other, so the share of the
difference that is mrcal's own choices (outlier rejection, regularisation) is visible.

Reported: per method the worst / RMS camera-centre (mm) and orientation (deg) errors
against ground truth after the rigid gauge alignment (calib.evaluate), worst focal error,
worst lens projection error (px), solve seconds and peak memory (tracemalloc for the
in-process solvers, the child's max RSS for mrcal); ratios chained/ours; the intrinsics
comparisons above.  JSON to bench/results/calib.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from bench.common import peak_rss_mib, write

ROOT = Path(__file__).resolve().parents[1]
SYNTH = dict(frames=1, scale=0.25, cameras=24, seed=0, texture_size=512, calib_views=80)
MRCAL_PY = "/usr/bin/python3"


# ---------------------------------------------------------------- helpers

def _timed_peak(fn):
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return out, dt, peak / 2**20


def _rig(ids, size, K, dist, extr) -> dict:
    from capture_pipeline.exchange.rig import camera_entry
    return {"units": "mm", "cameras": {ids[c]: camera_entry(size, K[c], dist[c], *extr[c]) for c in range(len(ids))}}


def _errors(rig, gt) -> dict:
    from calib.evaluate import rig_errors
    e = rig_errors(rig, gt)
    cen = np.array([v["centre_mm"] for v in e.values()])
    ang = np.array([v["angle_deg"] for v in e.values()])
    return {"centre_mm_max": float(cen.max()), "centre_mm_rms": float(np.sqrt(np.mean(cen ** 2))),
            "angle_deg_max": float(ang.max()), "angle_deg_rms": float(np.sqrt(np.mean(ang ** 2))),
            "focal_rel_max": float(max(max(abs(v["fx_rel"]), abs(v["fy_rel"])) for v in e.values())),
            "lens_px_max": float(max(v["lens_px_max"] for v in e.values()))}


# ---------------------------------------------------------------- the chained peer

def chained(dets, obj, size, parent, flags=0):
    """Per-camera calibrateCamera + stereoCalibrate along the tree (intrinsics fixed)."""
    n = len(dets)
    K, dist = {}, {}
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    for c in range(n):
        ps = sorted(dets[c])
        _, K[c], d, _, _ = cv2.calibrateCamera([obj[dets[c][p][0]].astype(np.float32) for p in ps],
                                               [dets[c][p][1].astype(np.float32) for p in ps], size,
                                               None, None, flags=flags, criteria=crit)
        dist[c] = d.ravel()[:5]
    extr = {0: (np.eye(3), np.zeros(3))}
    children = {}
    for c, p in enumerate(parent):
        if p >= 0:
            children.setdefault(int(p), []).append(c)
    stack = [0]
    while stack:
        a = stack.pop()
        for b in children.get(a, []):
            objs, A, B = [], [], []
            for p in sorted(set(dets[a]) & set(dets[b])):
                ia, pa = dets[a][p]
                ib, pb = dets[b][p]
                common, ka, kb = np.intersect1d(ia, ib, return_indices=True)
                if len(common) < 6:
                    continue
                objs.append(obj[common].astype(np.float32))
                A.append(pa[ka].astype(np.float32))
                B.append(pb[kb].astype(np.float32))
            out = cv2.stereoCalibrate(objs, A, B, K[a], dist[a], K[b], dist[b], size,
                                         flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit)
            Rba, tba = out[5], out[6].ravel()
            Ra, ta = extr[a]
            extr[b] = (Rba @ Ra, Rba @ ta + tba)
            stack.append(b)
    return K, dist, extr


# ---------------------------------------------------------------- mrcal (subprocess)

_MRCAL_SCRIPT = (r'''
import json, resource, sys, time
import numpy as np
import mrcal
np.random.seed(0)  # mrcal.projection_diff's implied-transform fit starts at random
d = np.load(sys.argv[1])
others = [k[len("other_"):] for k in d.files if k.startswith("other_")]
grid = d["grid"]; depth = d["depth"]; size = d["imagersizes"][0]


def inputs(mode):
    plain = mode == "plain"
    return dict(intrinsics=d["intrinsics"].copy(), extrinsics_rt_fromref=d["extrinsics"].copy(),
                frames_rt_toref=d["frames"].copy(), points=None,
                observations_board=d["observations"].copy(),
                indices_frame_camintrinsics_camextrinsics=d["indices"].astype(np.int32),
                observations_point=None, indices_point_camintrinsics_camextrinsics=None,
                lensmodel="LENSMODEL_OPENCV5", imagersizes=d["imagersizes"].astype(np.int32),
                calibration_object_spacing=float(d["spacing"]), calobject_warp=None,
                do_optimize_intrinsics_core=True, do_optimize_intrinsics_distortions=True,
                do_optimize_extrinsics=True, do_optimize_frames=True, do_optimize_calobject_warp=False,
                do_apply_outlier_rejection=not plain, do_apply_regularization=not plain, verbose=False)


def implied_diff(other, ref, distance):
    """|ref's projection of T p - q| over a 24x18 imager grid, p the point ``other`` sees
    at pixel q and ``distance``; T (rt) the implied transform, fitted by Gauss-Newton in
    pixels from the identity to convergence.  mrcal.projection_diff fits T on the central
    min(W,H)/6 disc only, from a random start, minimising the sum of squared angles^2
    with scipy's default tolerances: its diff of a model with ITSELF is 0.03-0.06 px
    here, 5-10x the uncertainty (reported as mrcal_projection_diff_self_px)."""
    v, q0 = mrcal.sample_imager_unproject(24, 18, *size, *other.intrinsics(), normalize=True)
    p0 = (v * distance).reshape(-1, 3)
    q0 = q0.reshape(-1, 2)
    rt = np.zeros(6)
    for _ in range(30):
        p1, dp_drt, _ = mrcal.transform_point_rt(rt, p0, get_gradients=True)
        q1, dq_dp, _ = mrcal.project(p1, *ref.intrinsics(), get_gradients=True)
        J = np.einsum("nij,njk->nik", dq_dp, dp_drt).reshape(-1, 6)
        s = np.sqrt((J * J).sum(0)) + 1e-300
        step = np.linalg.lstsq(J / s, -(q1 - q0).ravel(), rcond=None)[0] / s
        rt = rt + step
        if np.abs(step).max() < 1e-14:
            break
    q1 = mrcal.project(mrcal.transform_point_rt(rt, p0), *ref.intrinsics())
    return np.linalg.norm(q1 - q0, axis=1), q0


out = {"version": getattr(mrcal, "__version__", "2.x"), "modes": {}}
models = {}
for mode in ("plain", "default"):
    oi = inputs(mode)
    missing = int((oi["observations_board"][..., 2] < 0).sum())   # corners the detector did not give
    t0 = time.perf_counter()
    stats = mrcal.optimize(**oi)
    dt = time.perf_counter() - t0
    x = mrcal.optimizer_callback(**oi, no_jacobian=True, no_factorization=True)[1]
    nm = mrcal.num_measurements_boards(**oi)
    ms = [mrcal.cameramodel(optimization_inputs=oi, icam_intrinsics=i) for i in range(len(oi["intrinsics"]))]
    models[mode] = ms
    unc, u_grid = [], []
    for i, m in enumerate(ms):
        # one uncertainty evaluation per camera (each costs a factorisation) for both
        # point sets: our grid (reported map) and mrcal's imager grid (the comparisons)
        _, q0 = mrcal.sample_imager_unproject(24, 18, *size, *m.intrinsics(), normalize=True)
        q = np.concatenate([grid, q0.reshape(-1, 2)])
        v = mrcal.unproject(q, *m.intrinsics(), normalize=True) * depth[i]
        u = np.asarray(mrcal.projection_uncertainty(v, model=m, atinfinity=False, what="rms-stdev"))
        unc.append(u[:len(grid)].tolist())
        u_grid.append(float(np.sqrt(np.mean(u[len(grid):] ** 2))))
    out["modes"][mode] = dict(
        seconds=dt, rms_px=float(stats["rms_reproj_error__pixels"]), cost_px2=float(np.sum(x[:nm] ** 2)),
        intrinsics=oi["intrinsics"].tolist(), extrinsics=oi["extrinsics_rt_fromref"].tolist(),
        outliers=int((oi["observations_board"][..., 2] < 0).sum()) - missing, uncertainty_px=unc,
        u_grid=u_grid)

# Every other solution's intrinsics against each mrcal solution's, divided by that
# solution's own projection uncertainty (rms-stdev) at the same points (the same imager
# grid for every comparison: u_grid above).
for mode in ("plain", "default"):
    cmp = {}
    cands = {n: [mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV5", d["other_" + n][i]), imagersize=size)
                 for i in range(len(depth))] for n in others}
    cands.update({"mrcal_" + m: models[m] for m in models if m != mode})
    u_grid = out["modes"][mode]["u_grid"]
    for name, oms in cands.items():
        ratios, diffs, pd_ratios = [], [], []
        for i, m in enumerate(models[mode]):
            e, _ = implied_diff(oms[i], m, float(depth[i]))
            diffs.append(float(np.sqrt(np.mean(e ** 2))))
            ratios.append(diffs[-1] / u_grid[i])
            dl = mrcal.projection_diff((oms[i], m), gridn_width=24, gridn_height=18,
                                       distance=float(depth[i]), use_uncertainties=False)[0]
            pd_ratios.append(float(np.sqrt(np.mean(dl ** 2))) / u_grid[i])
        cmp[name] = dict(diff_px_rms=diffs, ratio=ratios, projection_diff_ratio=pd_ratios)
    # the floor of mrcal.projection_diff itself: each model against itself
    self_px = [float(np.sqrt(np.mean(mrcal.projection_diff((m, m), gridn_width=24, gridn_height=18,
                                                           distance=float(depth[i]), use_uncertainties=False)[0] ** 2)))
               for i, m in enumerate(models[mode])]
    self_fit = [float(np.sqrt(np.mean(implied_diff(m, m, float(depth[i]))[0] ** 2)))'''
r''' for i, m in enumerate(models[mode])]
    out["modes"][mode].update(compare=cmp, projection_diff_self_px=self_px, implied_fit_self_px=self_fit)
out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
json.dump(out, open(sys.argv[2], "w"))
''')


def mrcal_available() -> bool:
    if not os.path.exists(MRCAL_PY):
        return False
    return subprocess.run([MRCAL_PY, "-c", "import mrcal"], capture_output=True).returncode == 0


def run_mrcal(dets, spec, size, seed_K, seed_d, seed_extr, seed_board, depth, grid, others):
    """mrcal.optimize on the same detections in a /usr/bin/python3 subprocess, twice: "plain"
    (no outlier rejection, no regularisation) and "default"; ``others`` ``{name: (n_cams, 9)
    intrinsics}`` and each mrcal solution are compared with each mrcal solution.  Returns
    ``{"plain": ..., "default": ...}`` with K, dist, extr per mode."""
    from calib.bundle import rodrigues, rotmat
    obj = spec.object_points()
    s = spec.square_mm
    gi = np.rint((obj[:, :2] - obj[:, :2].min(0)) / s).astype(int)  # corner id -> (col, row)
    o = np.r_[obj[:, :2].min(0), 0.0]                                 # mrcal grid origin in board mm
    nw, nh = gi[:, 0].max() + 1, gi[:, 1].max() + 1
    poses = sorted(seed_board)
    frame_of = {p: i for i, p in enumerate(poses)}
    rows, idx = [], []
    for p in poses:                                # mrcal wants frames in order
        for c in sorted(dets):
            if p not in dets[c]:
                continue
            ids, px = dets[c][p]
            ob = np.zeros((nh, nw, 3))
            ob[..., 2] = -1.0
            ob[gi[ids, 1], gi[ids, 0], :2] = px
            ob[gi[ids, 1], gi[ids, 0], 2] = 1.0
            rows.append(ob)
            idx.append((frame_of[p], c, c - 1))
    frames = np.array([np.r_[rodrigues(seed_board[p][0]), seed_board[p][1] + seed_board[p][0] @ o] for p in poses])
    intr = np.array([np.r_[seed_K[c][0, 0], seed_K[c][1, 1], seed_K[c][0, 2], seed_K[c][1, 2], seed_d[c][:5]]
                     for c in sorted(dets)])
    extr = np.array([np.r_[rodrigues(seed_extr[c][0]), seed_extr[c][1]] for c in sorted(dets) if c != 0])
    with tempfile.TemporaryDirectory() as td:
        inp, outp, scr = Path(td) / "in.npz", Path(td) / "out.json", Path(td) / "run.py"
        np.savez(inp, **{f"other_{k}": np.array(v) for k, v in others.items()}, intrinsics=intr, extrinsics=extr,
                 frames=frames, observations=np.array(rows), indices=np.array(idx),
                 imagersizes=np.array([size] * len(intr)), spacing=s, grid=grid,
                 depth=np.array([depth[c] for c in sorted(dets)]))
        scr.write_text(_MRCAL_SCRIPT)
        t0 = time.perf_counter()
        p = subprocess.run([MRCAL_PY, str(scr), str(inp), str(outp)], capture_output=True, text=True)
        t_sub = time.perf_counter() - t0
        if p.returncode:
            raise RuntimeError(f"mrcal failed: {p.stderr[-2000:]}")
        res = json.loads(outp.read_text())
    res["subprocess_seconds"] = t_sub
    for mode, r in res["modes"].items():
        K, dist, ext = {}, {}, {0: (np.eye(3), np.zeros(3))}
        for c, v in enumerate(r["intrinsics"]):
            K[c] = np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1.0]])
            dist[c] = np.array(v[4:9])
        for c, v in enumerate(r["extrinsics"], start=1):
            ext[c] = (rotmat(np.array(v[:3])), np.array(v[3:]))
        r["K"], r["dist"], r["extr"] = K, dist, ext
    return res


def intrinsics_vs_mrcal(K, dist, mr, grid, depth) -> dict:
    """Per camera: RMS over the image grid of |our projection - mrcal's| of the same ray
    (rays from mrcal's intrinsics at the board's distance), and that divided by the RMS of
    mrcal's own projection uncertainty over the same grid."""
    from calib.uncertainty import unproject
    diff, ratio = [], []
    for c in sorted(K):
        X = unproject(grid, mr["K"][c], mr["dist"][c], depth[c])
        q, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K[c], np.asarray(dist[c], np.float64))
        e = np.linalg.norm(q.reshape(-1, 2) - grid, axis=1)
        u = np.asarray(mr["uncertainty_px"][c])
        diff.append(float(np.sqrt(np.mean(e ** 2))))
        ratio.append(float(np.sqrt(np.mean(e ** 2)) / np.sqrt(np.mean(u ** 2))))
    return {"diff_px_rms_max": max(diff), "diff_px_rms_median": float(np.median(diff)),
            "ratio_to_mrcal_uncertainty_max": max(ratio), "ratio_to_mrcal_uncertainty_median": float(np.median(ratio))}


# ---------------------------------------------------------------- main

def main(data: Path | None = None) -> dict:
    """``data``: a synthetic capture folder to use instead of ``cached_synth(**SYNTH)``
    (``python -m bench.bench_calib --data DIR``, e.g. a capture rendered earlier)."""
    from calib import graph
    from calib.solve import solve_rig
    from calib.stage import Config, _median_depth, detect_session, read_session
    from calib.uncertainty import grid_pixels
    from capture_pipeline.engine.testing import DirFolder
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    data = Path(data) if data is not None else cached_synth(**SYNTH, audio=speech_wav())
    gt = json.loads((data / "gt" / "rig.json").read_text())
    folder = DirFolder(data / "session")
    session = read_session(folder)
    cfg = Config()
    t0 = time.perf_counter()
    dets, rejected, counts = detect_session(folder, session, cfg)
    t_detect = time.perf_counter() - t0
    spec = session["board_spec"]
    obj = spec.object_points()
    size = tuple(session["resolution"])
    ids = session["cameras"]
    n_corners = sum(len(v[0]) for d in dets.values() for v in d.values())

    sol, t_ours, mem_ours = _timed_peak(lambda: solve_rig(
        dets, obj, {c: size for c in dets}, model=cfg.distortion_model, huber_px=cfg.huber_px,
        outlier_factor=cfg.view_outlier_factor, outlier_px=cfg.outlier_px, min_views=cfg.min_views))
    ours = _rig(ids, size, sol.ba.K, sol.ba.dist, {c: (sol.ba.R[c], sol.ba.t[c]) for c in dets})
    e_ours = _errors(ours, gt)

    W = graph.camera_graph(len(dets), {c: set(dets[c]) for c in dets})
    parent, _ = graph.spanning_tree(W, 0)
    (Kc, dc, ec), t_ch, mem_ch = _timed_peak(lambda: chained(dets, obj, size, parent))
    e_ch = _errors(_rig(ids, size, Kc, dc, ec), gt)

    result = {"input": {"synth": SYNTH, "data": str(data), "cameras": len(dets), "resolution": list(size),
                        "board_views": sum(len(d) for d in dets.values()), "corners": n_corners,
                        "board_poses": len({p for d in dets.values() for p in d}),
                        "views_rejected_by_detector": len(rejected), "detect_seconds": round(t_detect, 2)},
              "ours": {**e_ours, "seconds": t_ours, "ba_seconds": sol.ba.seconds, "peak_mib": mem_ours,
                       "rms_px_max": max(sol.ba.rms_px.values()),
                       "cost_px2": float(np.sum(sol.ba.residuals ** 2)), "iterations": sol.ba.iterations},
              "chained": {**e_ch, "seconds": t_ch, "peak_mib": mem_ch},
              "ratios_chained_over_ours": {k: e_ch[k] / max(e_ours[k], 1e-12)
                                           for k in ("centre_mm_max", "centre_mm_rms", "angle_deg_max",
                                                     "angle_deg_rms", "focal_rel_max", "lens_px_max")},
              "ours_beats_chained": bool(e_ours["centre_mm_rms"] < e_ch["centre_mm_rms"]
                                         and e_ours["angle_deg_rms"] < e_ch["angle_deg_rms"])}
    if mrcal_available():
        board_w = graph.board_world_poses(ec, {c: {p: _pose(dets[c][p], obj, Kc[c], dc[c]) for p in dets[c]}
                                               for c in dets})
        depth = {c: _median_depth(sol, c, obj) for c in dets}
        grid = grid_pixels(size, *cfg.uncertainty_grid)
        def vec(K, d):
            return [np.r_[K[c][0, 0], K[c][1, 1], K[c][0, 2], K[c][1, 2], np.asarray(d[c])[:5]] for c in sorted(dets)]
        # ours with the Huber loss off (pure L2, from our solution): mrcal plain's problem exactly
        sol_l2 = solve_rig(dets, obj, {c: size for c in dets}, model=cfg.distortion_model, huber_px=1e12,
                           outlier_factor=cfg.view_outlier_factor, outlier_px=cfg.outlier_px,
                           min_views=cfg.min_views, init=sol)
        result["ours_l2"] = {"note": "our bundle adjustment with the Huber loss off (L2), started from ours",
                             "cost_px2": float(np.sum(sol_l2.ba.residuals ** 2)), "iterations": sol_l2.ba.iterations,
                             "ba_seconds": sol_l2.ba.seconds}
        others = {"ours": vec(sol.ba.K, sol.ba.dist), "ours_l2": vec(sol_l2.ba.K, sol_l2.ba.dist),
                  "chained": vec(Kc, dc)}
        mres = run_mrcal(dets, spec, size, Kc, dc, ec, board_w, depth, grid, others)
        modes = mres["modes"]
        n_huber = int((np.linalg.norm(sol.ba.residuals, axis=1) > cfg.huber_px).sum())
        result["ours"]["corners_beyond_huber_knee"] = n_huber
        notes = {"plain": "mrcal.optimize without outlier rejection or regularisation: the same least-squares "
                          f"problem as ours (our Huber knee {cfg.huber_px:g} px acts on {n_huber} of "
                          f"{n_corners} corners)",
                 "default": "mrcal.optimize with its defaults (outlier rejection, regularisation)"}
        for mode, key in (("plain", "mrcal_plain"), ("default", "mrcal")):
            mr = modes[mode]
            unc = [float(np.sqrt(np.mean(np.square(u)))) for u in mr["uncertainty_px"]]
            result[key] = {**_errors(_rig(ids, size, mr["K"], mr["dist"], mr["extr"]), gt),
                           "seconds": mr["seconds"], "rms_px": mr["rms_px"], "cost_px2": mr["cost_px2"],
                           "outliers": mr["outliers"], "note": notes[mode],
                           "uncertainty_px_rms_max": max(unc), "uncertainty_px_rms_median": float(np.median(unc)),
                           "projection_diff_self_px_max": max(mr["projection_diff_self_px"]),
                           "implied_fit_self_px_max": max(mr["implied_fit_self_px"])}
            for name, cm in mr["compare"].items():
                r = cm["ratio"]
                result[key][f"{name}_vs"] = {
                    "diff_px_rms_max": max(cm["diff_px_rms"]),
                    "diff_px_rms_median": float(np.median(cm["diff_px_rms"])),
                    "ratio_to_uncertainty_max": max(r), "ratio_to_uncertainty_median": float(np.median(r)),
                    "ratio_to_uncertainty_per_camera": [round(v, 4) for v in r],
                    "cameras_within_uncertainty": int(sum(v <= 1.0 for v in r)),
                    "cameras_within_2x_uncertainty": int(sum(v <= 2.0 for v in r)),
                    "mrcal_projection_diff_ratio_max": max(cm["projection_diff_ratio"]),
                    "mrcal_projection_diff_ratio_median": float(np.median(cm["projection_diff_ratio"]))}
        result["mrcal"]["version"] = mres["version"]
        result["mrcal"]["peak_rss_mib"] = mres["peak_rss_mib"]
        result["mrcal"]["subprocess_seconds"] = mres["subprocess_seconds"]
        result["intrinsics_comparison_method"] = (
            "per camera: RMS over a 24x18 imager grid of the projection difference at the board's median "
            "distance after the implied rotation+translation between the two cameras' frames "
            "(mrcal.projection_diff's definition, the transform fitted by Gauss-Newton in pixels over the "
            "whole grid to convergence), divided by the RMS of the mrcal solution's own projection uncertainty "
            "(mrcal.projection_uncertainty, rms-stdev) at the same points. '<x>_vs' under 'mrcal_plain' / "
            "'mrcal': solution x against that mrcal solution. mrcal_projection_diff_ratio_*: the same with "
            "mrcal.projection_diff's own fit (central disc, random start, loose tolerance), whose diff of a "
            "model with itself (projection_diff_self_px_max) is several times the uncertainty: not usable "
            "at this precision")
        mr = modes["default"]
        result["ours_vs_mrcal_same_ray"] = intrinsics_vs_mrcal(sol.ba.K, sol.ba.dist, mr, grid, depth)
        result["chained_vs_mrcal_same_ray"] = intrinsics_vs_mrcal(Kc, dc, mr, grid, depth)
        result["ours_vs_mrcal_plain_same_ray"] = intrinsics_vs_mrcal(sol.ba.K, sol.ba.dist, modes["plain"], grid, depth)
        result["same_ray_note"] = (
            "*_same_ray: the identity transform instead of the implied one (rays of mrcal's intrinsics "
            "projected by the other's); counts a principal-point shift that a camera rotation undoes, which "
            "these long lenses barely constrain (ours and ours_l2 differ so on the cameras whose Huber-weighted "
            "corners move them), so it is not comparable with the rms-stdev uncertainty")
        e_mr = _errors(_rig(ids, size, mr["K"], mr["dist"], mr["extr"]), gt)
        from calib.uncertainty import projection_uncertainty_frames
        ours_u = [float(np.sqrt(np.mean(
                      projection_uncertainty_frames(sol.ba, c, size, depth[c], *cfg.uncertainty_grid) ** 2)))
                  for c in sorted(dets)]
        result["ours"]["uncertainty_px_rms_max"] = max(ours_u)
        result["ratios_mrcal_over_ours"] = {k: e_mr[k] / max(e_ours[k], 1e-12)
                                            for k in ("centre_mm_rms", "angle_deg_rms", "focal_rel_max")}
        result["time_ratio_ours_over_mrcal"] = t_ours / mr["seconds"]
    else:
        result["mrcal"] = "not installed (Debian python3-mrcal for /usr/bin/python3)"
    result["peak_rss_mib"] = peak_rss_mib()
    write("calib", result)
    return result


def _pose(det, obj, K, d):
    ok, r, t = cv2.solvePnP(obj[det[0]].astype(np.float64), det[1].astype(np.float64), K, d)
    from calib.bundle import rotmat
    return rotmat(r.ravel()), t.ravel()


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="synthetic capture folder (default: cached_synth)")
    main(ap.parse_args().data)
