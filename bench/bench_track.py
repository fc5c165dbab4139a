"""The track stage on a whole synthetic take (issue 12): speed by phase with peak memory,
accuracy against the ground truth, the blink ablation, drift, and a blendshape-only bound.

Input: ``cached_synth(frames=60, scale=0.25, cameras=12, seed=100, blink_interval_s=0.35,
...)`` (the track tests' capture: 1024x750 views, speech, head motion, a blink every 0.35 s),
tracked twice on the serial executor in this process (so its peak RSS is the stage's):
with the blink initialisation and without (``blink_init=false``: the ablation).  From each
run's event log the seconds per phase (``register``: frame A's landmarks, silhouettes,
consensus and the take's closure measure; ``flow``, ``optimise``, ``io``: per frame).

Accuracy over the template's tracked vertices, per frame: absolute error (mean, 95th
percentile, lips' and eyelids' 95th percentiles), motion error (the displacement from frame
0 against the true one); blink frames (a true blink weight >= 0.3): the eyelids' mean error
and mean motion error with and without the initialisation (their ratios: the ablation; the
motion error leaves out frame A's static error, which neither run changes); the closure measure against the true weights
(correlation per eye, the lowest true weight detected as >= 0.5); drift: the mean absolute
error of the last ten frames over the first ten.  ``blendshape_only_bound``: per frame the
least-squares fit of identity + 53 expressions + pose to the *true* mesh (bounded weights),
i.e. the best any blendshape-only fit could do; the issue asks the tracker to halve a real
blendshape-only tracker's error, which is at least this.

``second_subject``: :data:`SECOND` tracked the same way (no parameter tuned on it).

Writes bench/results/track.json.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mib, write
from stages.track.qa import series

SYNTH = dict(frames=60, scale=0.25, cameras=12, seed=100, texture_size=512, session=False, blink_interval_s=0.35)



def _track(root: Path, store, overrides: dict) -> tuple:
    from capture_pipeline.engine.events import EventLog
    from capture_pipeline.engine.standalone import run_standalone

    t0 = time.perf_counter()
    view, runner = run_standalone("track", {"capture": root / "capture", "rig_dir": root / "gt" / "rig.json"},
                                  store=store, overrides={"track": overrides}, events=EventLog(None))
    wall = time.perf_counter() - t0
    phases: dict[str, float] = {}
    for e in runner.events.events:
        if e["event"] == "chunk_done" and e["node"].endswith("/track"):
            for k, v in (e.get("timings") or {}).items():
                phases[k] = phases.get(k, 0.0) + float(v)
    return view, wall, phases


def _blendshape_bound(template, G: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """Per frame the mean error over ``tracked`` of the best bounded identity + expression +
    pose fit to the true mesh ``G (F, V, 3)`` (alternating Umeyama and bounded least squares)."""
    from scipy.optimize import lsq_linear

    from stages.track.register import umeyama

    N = np.asarray(template.vertices, np.float64)
    B = np.concatenate([template.identity_deltas, template.expression_deltas]).astype(np.float64)
    K = len(template.identity_deltas)
    A = B[:, tracked].reshape(len(B), -1).T
    lo = np.r_[np.full(K, -4.0), np.zeros(len(B) - K)]
    hi = np.r_[np.full(K, 4.0), np.ones(len(B) - K)]
    out = []
    for g in G:
        S = N.copy()
        for _ in range(3):
            _, R, t = umeyama(S[tracked], g[tracked], with_scale=False)
            target = ((g - t) @ R)[tracked] - N[tracked]
            c = lsq_linear(A, target.ravel(), bounds=(lo, hi)).x
            S = N + np.tensordot(c, B, 1)
        _, R, t = umeyama(S[tracked], g[tracked], with_scale=False)
        out.append(float(np.linalg.norm((S @ R.T + t)[tracked] - g[tracked], axis=1).mean()))
    return np.asarray(out)


#: A second subject the tests never tuned on: other seed, identity, skin tone, 24 cameras at
#: 1/8 scale (the demo's capture).
SECOND = dict(frames=30, scale=0.125, cameras=24, seed=7, texture_size=1024)


def _measure(root: Path, store, ov: dict, tpl) -> tuple[dict, object]:
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    gt = np.load(root / "gt" / "tracking.npz")
    tr = gt["tracked_mask"].astype(bool)
    lips = tpl.region_mask("lips")[tr]
    lids = (tpl.region_mask("eyelid_L") | tpl.region_mask("eyelid_R"))[tr]
    G = gt["vertices"].astype(np.float64)
    true_blink = gt["blink"].astype(np.float64)
    view, wall, phases = _track(root, store, ov)
    ms = MeshSequence(view)
    V = np.stack([ms.vertices(f) for f in range(ms.n_frames)]).astype(np.float64)
    err = np.linalg.norm(V[:, tr] - G[:len(V), tr], axis=2)                 # (F, T)
    motion = np.linalg.norm((V[:, tr] - V[:1, tr]) - (G[:len(V), tr] - G[:1, tr]), axis=2)
    blink_frames = true_blink[:len(V)].max(axis=1) >= 0.3
    out = dict(
        frames=int(ms.n_frames), wall_s=round(wall, 1), phases_s={k: round(v, 2) for k, v in phases.items()},
        s_per_frame=round(sum(v for k, v in phases.items() if k != "register") / max(1, ms.n_frames - 1), 2),
        mean_mm=round(float(err.mean()), 3), p95_mm=round(float(np.percentile(err, 95)), 3),
        lips_p95_mm=round(float(np.percentile(err[:, lips], 95)), 3),
        eyelids_p95_mm=round(float(np.percentile(err[:, lids], 95)), 3),
        motion_median_mm=round(float(np.median(motion[1:])), 3),
        motion_p95_mm=round(float(np.percentile(motion[1:], 95)), 3),
        blink_frames=int(blink_frames.sum()),
        eyelids_blink_mean_mm=(round(float(err[blink_frames][:, lids].mean()), 3)
                               if blink_frames.any() else None),
        eyelids_blink_motion_mean_mm=(round(float(motion[blink_frames][:, lids].mean()), 3)
                                      if blink_frames.any() else None),
        drift_last10_over_first10=round(float(err[-10:].mean() / err[:10].mean()), 3),
        per_frame_mean_mm=[round(float(x), 3) for x in err.mean(axis=1)])
    w = series([view], "blink")
    closure = {}
    for e, eye in enumerate(("left", "right")):
        tb = true_blink[:len(w), e]
        r = float(np.corrcoef(w[:, e], tb)[0, 1]) if np.std(w[:, e]) > 0 and np.std(tb) > 0 else None
        det = tb[w[:, e] >= 0.5]
        closure[eye] = {"r": None if r is None else round(r, 3),
                        "lowest_true_weight_detected": round(float(det.min()), 3) if len(det) else None}
    out["closure_vs_truth"] = closure
    return out, (G, tr)


def main() -> None:
    from capture_pipeline.engine.testing import run_stage
    from capture_pipeline.exchange.template import default_template
    from capture_pipeline.store import Store
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    tpl = default_template()
    root = cached_synth(**SYNTH, audio=speech_wav())
    second = cached_synth(**SECOND, audio=speech_wav())
    runs = {}
    with tempfile.TemporaryDirectory(prefix="bench-track-") as tmp:
        store = Store(str(Path(tmp) / "store"))
        for r in (root, second):
            run_stage("ingest", {"capture": r / "capture"}, store)        # ingest outside the timings
        for name, ov in (("blink_init", {}), ("no_blink_init", {"blink_init": False})):
            runs[name], (G, tr) = _measure(root, store, ov, tpl)
        runs["second_subject"], _ = _measure(second, store, {}, tpl)
        peak = peak_rss_mib()
    bound = _blendshape_bound(tpl, G, tr)
    a, b = runs["blink_init"], runs["no_blink_init"]
    write("track", {
        "input": {"capture": f"cached_synth({SYNTH})", "cameras": SYNTH["cameras"], "image": "1024x750",
                  "frames": a["frames"], "tracked_vertices": int(tr.sum()),
                  "second_subject": f"cached_synth({SECOND}) (512x375 views)"},
        "runs": runs,
        "peak_rss_mib": round(peak, 1),
        "blink_ablation_eyelid_ratio": (round(a["eyelids_blink_mean_mm"] / b["eyelids_blink_mean_mm"], 3)
                                        if a["eyelids_blink_mean_mm"] and b["eyelids_blink_mean_mm"] else None),
        "blink_ablation_eyelid_motion_ratio": (
            round(a["eyelids_blink_motion_mean_mm"] / b["eyelids_blink_motion_mean_mm"], 3)
            if a["eyelids_blink_motion_mean_mm"] and b["eyelids_blink_motion_mean_mm"] else None),
        "blendshape_only_bound_mean_mm": round(float(bound.mean()), 3),
        "issue_bounds": {"mean_mm": 0.3, "p95_mm": 1.0, "s_per_frame": 10.0, "blink_ablation_ratio": 0.5,
                         "drift_ratio": 1.2},
    })


if __name__ == "__main__":
    sys.exit(main())
