"""Calibration benchmark (issue 4): our global bundle adjustment against its peers on the
same corner detections of the synthetic 24-camera rig (1/4 scale, noise on).

Peers:
- ``chained``: what most labs write by hand: ``cv2.calibrateCamera`` per camera, then
  ``cv2.stereoCalibrate`` (intrinsics fixed) for every edge of the same maximum-weight
  spanning tree of the camera graph (on the corners both cameras saw of their shared
  board poses), relative poses composed from camera 0 down the tree.
- ``mrcal`` (Kogan, http://mrcal.secretsauce.net), when the system python has it
  (Debian ``python3-mrcal``): its ``mrcal.optimize`` on the same detections (LENSMODEL_
  OPENCV5, flat board, its outlier rejection and regularisation), seeded with the chained
  solution, run in a subprocess by ``/usr/bin/python3`` on exported arrays; its own
  projection uncertainty (``mrcal.projection_uncertainty``, rms-stdev) at the board's
  median distance is the yardstick for the intrinsics comparison (``mrcal.projection_diff``,
  implied transform fitted).  Run twice: with mrcal's defaults, and "plain" (no outlier
  rejection, no regularisation: the least-squares problem ours solves).

Reported: per method the worst / RMS camera-centre (mm) and orientation (deg) errors
against ground truth after the rigid gauge alignment (calib.evaluate), worst focal error,
worst lens projection error (px), solve seconds and peak memory (tracemalloc for the
in-process solvers, the child's max RSS for mrcal); ratios chained/ours; our and the
chained intrinsics' projection difference to mrcal's over the image divided by mrcal's
uncertainty there.  JSON to bench/results/calib.json.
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
            O, A, B = [], [], []
            for p in sorted(set(dets[a]) & set(dets[b])):
                ia, pa = dets[a][p]
                ib, pb = dets[b][p]
                common, ka, kb = np.intersect1d(ia, ib, return_indices=True)
                if len(common) < 6:
                    continue
                O.append(obj[common].astype(np.float32))
                A.append(pa[ka].astype(np.float32))
                B.append(pb[kb].astype(np.float32))
            out = cv2.stereoCalibrate(O, A, B, K[a], dist[a], K[b], dist[b], size,
                                      flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit)
            Rba, tba = out[5], out[6].ravel()
            Ra, ta = extr[a]
            extr[b] = (Rba @ Ra, Rba @ ta + tba)
            stack.append(b)
    return K, dist, extr


# ---------------------------------------------------------------- mrcal (subprocess)

_MRCAL_SCRIPT = r'''
import json, resource, sys, time
import numpy as np
import mrcal
d = np.load(sys.argv[1])
plain = sys.argv[3] == "plain"
oi = dict(intrinsics=d["intrinsics"].copy(), extrinsics_rt_fromref=d["extrinsics"].copy(),
          frames_rt_toref=d["frames"].copy(), points=None,
          observations_board=d["observations"].copy(),
          indices_frame_camintrinsics_camextrinsics=d["indices"].astype(np.int32),
          observations_point=None, indices_point_camintrinsics_camextrinsics=None,
          lensmodel="LENSMODEL_OPENCV5", imagersizes=d["imagersizes"].astype(np.int32),
          calibration_object_spacing=float(d["spacing"]), calobject_warp=None,
          do_optimize_intrinsics_core=True, do_optimize_intrinsics_distortions=True,
          do_optimize_extrinsics=True, do_optimize_frames=True, do_optimize_calobject_warp=False,
          do_apply_outlier_rejection=not plain, do_apply_regularization=not plain, verbose=False)
missing = int((oi["observations_board"][..., 2] < 0).sum())   # corners the detector did not give
t0 = time.perf_counter()
stats = mrcal.optimize(**oi)
dt = time.perf_counter() - t0
grid = d["grid"]; depth = d["depth"]
unc = []
for i in range(len(oi["intrinsics"])):
    m = mrcal.cameramodel(optimization_inputs=oi, icam_intrinsics=i)
    v = mrcal.unproject(grid, *m.intrinsics(), normalize=True) * depth[i]
    unc.append(np.asarray(mrcal.projection_uncertainty(v, model=m, atinfinity=False, what="rms-stdev")).tolist())
# Intrinsics of other solvers (ours, chained) against mrcal's, the way mrcal compares two
# calibrations: mrcal.projection_diff fits the implied rotation/translation between the
# two cameras' frames (a shift of the principal point that a small rotation undoes is
# no difference), at the board's distance; divided by mrcal's own uncertainty there.
cmp = {}
for name in ("ours", "chained"):
    ratios, diffs = [], []
    for i in range(len(oi["intrinsics"])):
        m = mrcal.cameramodel(optimization_inputs=oi, icam_intrinsics=i)
        other = mrcal.cameramodel(intrinsics=("LENSMODEL_OPENCV5", d[name][i]), imagersize=d["imagersizes"][i])
        difflen, _, q0, _ = mrcal.projection_diff((other, m), gridn_width=24, gridn_height=18,
                                                  distance=float(depth[i]), use_uncertainties=False)
        v = mrcal.unproject(q0, *m.intrinsics(), normalize=True) * depth[i]
        u = mrcal.projection_uncertainty(v, model=m, atinfinity=False, what="rms-stdev")
        diffs.append(float(np.sqrt(np.mean(difflen ** 2))))
        ratios.append(float(np.sqrt(np.mean(difflen ** 2)) / np.sqrt(np.mean(u ** 2))))
    cmp[name] = dict(diff_px_rms=diffs, ratio=ratios)
out = dict(seconds=dt, compare=cmp, rms_px=float(stats["rms_reproj_error__pixels"]),
           intrinsics=oi["intrinsics"].tolist(), extrinsics=oi["extrinsics_rt_fromref"].tolist(),
           outliers=int((oi["observations_board"][..., 2] < 0).sum()) - missing, uncertainty_px=unc,
           version=getattr(mrcal, "__version__", "2.x"),
           peak_rss_mib=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
json.dump(out, open(sys.argv[2], "w"))
'''


def mrcal_available() -> bool:
    if not os.path.exists(MRCAL_PY):
        return False
    return subprocess.run([MRCAL_PY, "-c", "import mrcal"], capture_output=True).returncode == 0


def run_mrcal(dets, spec, size, seed_K, seed_d, seed_extr, seed_board, depth, grid, others, plain=False):
    """mrcal.optimize on the same detections in a /usr/bin/python3 subprocess; ``others``
    ``{name: (n_cams, 9) intrinsics}`` are compared with mrcal's by mrcal.projection_diff."""
    from calib.bundle import rodrigues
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
        np.savez(inp, ours=np.array(others["ours"]), chained=np.array(others["chained"]), intrinsics=intr, extrinsics=extr, frames=frames, observations=np.array(rows),
                 indices=np.array(idx), imagersizes=np.array([size] * len(intr)), spacing=s,
                 grid=grid, depth=np.array([depth[c] for c in sorted(dets)]))
        scr.write_text(_MRCAL_SCRIPT)
        p = subprocess.run([MRCAL_PY, str(scr), str(inp), str(outp), "plain" if plain else "default"],
                           capture_output=True, text=True)
        if p.returncode:
            raise RuntimeError(f"mrcal failed: {p.stderr[-2000:]}")
        res = json.loads(outp.read_text())
    from calib.bundle import rotmat
    K, dist, ext = {}, {}, {0: (np.eye(3), np.zeros(3))}
    for c, v in enumerate(res["intrinsics"]):
        K[c] = np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1.0]])
        dist[c] = np.array(v[4:9])
    for c, v in enumerate(res["extrinsics"], start=1):
        ext[c] = (rotmat(np.array(v[:3])), np.array(v[3:]))
    res["K"], res["dist"], res["extr"] = K, dist, ext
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
    from calib.stage import Config, detect_session, read_session, _median_depth
    from calib.uncertainty import grid_pixels
    from capture_pipeline.testing import DirFolder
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
                       "rms_px_max": max(sol.ba.rms_px.values())},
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
        others = {"ours": vec(sol.ba.K, sol.ba.dist), "chained": vec(Kc, dc)}
        for plain in (True, False):
            mr = run_mrcal(dets, spec, size, Kc, dc, ec, board_w, depth, grid, others, plain=plain)
            if plain:
                # The same least-squares problem as ours: no outlier rejection, no regularisation.
                cm = mr["compare"]["ours"]
                e_pl = _errors(_rig(ids, size, mr["K"], mr["dist"], mr["extr"]), gt)
                result["mrcal_plain"] = {
                    **e_pl, "seconds": mr["seconds"], "rms_px": mr["rms_px"], "outliers": mr["outliers"],
                    "note": "mrcal.optimize without outlier rejection or regularisation (our problem)",
                    "uncertainty_px_rms_max": float(max(np.sqrt(np.mean(np.square(u))) for u in mr["uncertainty_px"])),
                    "ours_diff_px_rms_max": max(cm["diff_px_rms"]),
                    "ours_diff_px_rms_median": float(np.median(cm["diff_px_rms"])),
                    "ours_ratio_to_mrcal_uncertainty_max": max(cm["ratio"]),
                    "ours_ratio_to_mrcal_uncertainty_median": float(np.median(cm["ratio"])),
                    "cameras_within_mrcal_uncertainty": int(sum(r <= 1.0 for r in cm["ratio"]))}
        e_mr = _errors(_rig(ids, size, mr["K"], mr["dist"], mr["extr"]), gt)
        result["mrcal"] = {**e_mr, "seconds": mr["seconds"], "peak_rss_mib": mr["peak_rss_mib"],
                           "rms_px": mr["rms_px"], "outliers": mr["outliers"], "version": mr["version"],
                           "uncertainty_px_rms_max": float(max(np.sqrt(np.mean(np.square(u)))
                                                               for u in mr["uncertainty_px"]))}
        for name in ("ours", "chained"):
            cm = mr["compare"][name]
            result[f"{name}_vs_mrcal_intrinsics"] = {
                "method": "mrcal.projection_diff (implied transform fitted) at the board distance, RMS over a 24x18 grid",
                "diff_px_rms_max": max(cm["diff_px_rms"]), "diff_px_rms_median": float(np.median(cm["diff_px_rms"])),
                "ratio_to_mrcal_uncertainty_max": max(cm["ratio"]),
                "ratio_to_mrcal_uncertainty_median": float(np.median(cm["ratio"])),
                "cameras_within_mrcal_uncertainty": int(sum(r <= 1.0 for r in cm["ratio"])),
                "cameras_within_2x_mrcal_uncertainty": int(sum(r <= 2.0 for r in cm["ratio"]))}
            result[f"{name}_vs_mrcal_same_ray"] = (intrinsics_vs_mrcal(sol.ba.K, sol.ba.dist, mr, grid, depth)
                                                    if name == "ours" else intrinsics_vs_mrcal(Kc, dc, mr, grid, depth))
        from calib.uncertainty import projection_uncertainty_frames
        ours_u = [float(np.sqrt(np.mean(projection_uncertainty_frames(sol.ba, c, size, depth[c], *cfg.uncertainty_grid) ** 2)))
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
