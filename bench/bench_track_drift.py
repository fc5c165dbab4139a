"""Issue 12's drift figure: the track stage over a 600-frame take (10 s at 60 FPS), the mean
vertex error of the last 60 frames against the first 60 (the issue: <= 1.2).

Input: ``cached_synth(frames=600, scale=0.125, cameras=12, seed=100, blink_interval_s=2.0,
texture_size=512, session=False)``: the track tests' subject and rig (12 cameras) at 1/8
scale (512x375 views, so that the 600 frames render and track in about half an hour on two
cores; the 60-frame figures at 1/4 scale are bench_track's), speech, head motion, a blink
every 2 s.  Tracked on the serial executor in chunks of 60 frames (each chunk starts from its
predecessor's carried state, as a long take runs in production).

Per frame over the template's tracked vertices: absolute error (mean), motion error (the
displacement from frame 0 against the true one, which leaves out frame 0's registration
error that every frame shares); per 60-frame window their means; ``drift_last60_over_first60``
on both.  Seconds per frame by phase and peak RSS.

Writes bench/results/track_drift.json.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mib, write

SYNTH = dict(frames=600, scale=0.125, cameras=12, seed=100, texture_size=512, session=False, blink_interval_s=2.0)
WINDOW = 60


def main() -> None:
    from bench.bench_track import _track
    from capture_pipeline.engine.testing import run_stage
    from capture_pipeline.schemas.mesh_sequence import MeshSequence
    from capture_pipeline.store import Store
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    t0 = time.perf_counter()
    root = cached_synth(**SYNTH, audio=speech_wav())
    render_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="bench-track-drift-") as tmp:
        store = Store(str(Path(tmp) / "store"))
        run_stage("ingest", {"capture": root / "capture"}, store)       # outside the timings
        view, wall, phases = _track(root, store, {"chunk_frames": WINDOW})
        ms = MeshSequence(view)
        V = np.stack([ms.vertices(f) for f in range(ms.n_frames)]).astype(np.float64)
        peak = peak_rss_mib()
    gt = np.load(root / "gt" / "tracking.npz")
    tr = gt["tracked_mask"].astype(bool)
    G = gt["vertices"][:len(V)].astype(np.float64)
    err = np.linalg.norm(V[:, tr] - G[:, tr], axis=2).mean(axis=1)
    motion = np.linalg.norm((V[:, tr] - V[:1, tr]) - (G[:, tr] - G[:1, tr]), axis=2).mean(axis=1)
    n = len(V) // WINDOW
    win = [round(float(err[k * WINDOW:(k + 1) * WINDOW].mean()), 3) for k in range(n)]
    wmot = [round(float(motion[k * WINDOW:(k + 1) * WINDOW].mean()), 3) for k in range(n)]
    write("track_drift", {
        "input": {"capture": f"cached_synth({SYNTH})", "cameras": SYNTH["cameras"], "image": "512x375",
                  "frames": int(len(V)), "tracked_vertices": int(tr.sum()), "chunk_frames": WINDOW},
        "render_s": round(render_s, 1), "track_wall_s": round(wall, 1),
        "phases_s": {k: round(v, 1) for k, v in phases.items()},
        "s_per_frame": round(sum(v for k, v in phases.items() if k != "register") / max(1, len(V) - 1), 2),
        "peak_rss_mib": round(peak, 1),
        "mean_mm_per_window": win, "motion_mm_per_window": wmot,
        "drift_last60_over_first60": round(win[-1] / win[0], 3),
        "motion_last60_over_first60": round(wmot[-1] / max(wmot[0], 1e-9), 3),
        "issue_bound": {"drift_ratio": 1.2},
    })


if __name__ == "__main__":
    sys.exit(main())
