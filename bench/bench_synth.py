"""Simulator benchmarks: frames rendered per second and peak memory of ``synthesize``.

Scenarios (each in a fresh subprocess, so its peak RSS is its own):

- ``eighth``: the issue's target, a 60-frame, 24-camera capture at 1/8 scale (512x375)
  with its calibration session and ground truth: must finish in < 180 s on 2 cores;
- ``full``: 1 frame from 24 cameras at full resolution (4096x3000, 295 M pixels), no
  calibration session (``session=False``), to show the renderer's cost and memory at
  scale 1.

Reported per scenario: wall time of the whole call, of the per-camera ray set-up, of
the frame loop (frames / s = frames / loop time; each frame renders every camera and
writes its PNGs, the GT mesh and the GT texture) and of the session, plus the peak
resident memory.  CPU time (all threads) is reported beside wall time: on a shared
machine wall time includes waiting for the CPU, while the CPU time bounds what an
otherwise idle 2-core machine needs (wall >= CPU / 2; the renderer uses 2 worker
threads plus open3d's own).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import peak_rss_mib, write

ROOT = Path(__file__).resolve().parents[1]

SCENARIOS = {
    "eighth": dict(frames=60, scale=0.125, cameras=24, seed=0),
    "full": dict(frames=1, scale=1.0, cameras=24, seed=0, session=False),
}
TARGET_EIGHTH_S = 180.0


def _child(name: str) -> dict:
    """Run one scenario in this process; return its timings and peak memory."""
    sys.path.insert(0, str(ROOT))
    from fixtures.assets import speech_wav
    from fixtures.synth import synthesize

    params = dict(SCENARIOS[name], audio=speech_wav())
    marks: dict[str, float] = {}
    cpu: dict[str, float] = {}
    t0 = time.perf_counter()
    c0 = time.process_time()

    def progress(step: str, done: int, total: int) -> None:
        now, cnow = time.perf_counter() - t0, time.process_time() - c0
        marks.setdefault(f"{step}_start", now)
        cpu.setdefault(f"{step}_start", cnow)
        marks[f"{step}_end"] = now
        cpu[f"{step}_end"] = cnow

    with tempfile.TemporaryDirectory() as td:
        summary = synthesize(Path(td) / "out", progress=progress, **params)
        total = time.perf_counter() - t0
        total_cpu = time.process_time() - c0
        size = sum(p.stat().st_size for p in (Path(td) / "out").rglob("*") if p.is_file())
    # "frames" fires with done=0 just before the loop and after every frame
    frames_s = marks["frames_end"] - marks["frames_start"]
    out = {
        "params": {k: (str(v) if k == "audio" else v) for k, v in params.items() if k != "audio"},
        "resolution": summary["resolution"], "pixels_per_frame": summary["resolution"][0]
        * summary["resolution"][1] * params["cameras"],
        "total_s": round(total, 2), "total_cpu_s": round(total_cpu, 2),
        "frame_loop_s": round(frames_s, 2),
        "frame_loop_cpu_s": round(cpu["frames_end"] - cpu["frames_start"], 2),
        "frames_per_s": round(params["frames"] / frames_s, 4),
        "s_per_frame": round(frames_s / params["frames"], 3),
        "rays_setup_s": round(marks["rays_end"] - marks["rays_start"], 2) if "rays_end" in marks else None,
        "session_s": round(marks["session_end"] - marks["session_start"], 2) if "session_end" in marks else None,
        "output_mib": round(size / 2**20, 1), "peak_rss_mib": round(peak_rss_mib(), 1),
    }
    return out


def run_scenario(name: str, timeout: float = 1800) -> dict:
    p = subprocess.run([sys.executable, "-m", "bench.bench_synth", "--child", name], cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"bench_synth {name} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(names: list[str] | None = None) -> None:
    res = {}
    for name in names or list(SCENARIOS):
        print(f"[bench_synth] {name} ...", file=sys.stderr, flush=True)
        res[name] = run_scenario(name)
        print(f"[bench_synth] {name}: {res[name]}", file=sys.stderr, flush=True)
    report(res)


def report(res: dict) -> None:
    """Write bench/results/synth.json from scenario results (as ``_child`` returns them)."""
    if "eighth" in res:
        res["eighth"]["target_s"] = TARGET_EIGHTH_S
        res["eighth"]["meets_target"] = res["eighth"]["total_s"] < TARGET_EIGHTH_S
        # CPU seconds the render used: on 2 otherwise idle cores its wall time is at most this
        res["eighth"]["cpu_within_target"] = res["eighth"]["total_cpu_s"] < TARGET_EIGHTH_S
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    write("synth", {"scenarios": res, "load_average_1min_at_end": load,
                    "note": "wall times on this machine include waiting for CPUs shared with other "
                            "load (see load_average); total_cpu_s is the CPU the render itself used"})


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--child":
        print(json.dumps(_child(sys.argv[2])))
    else:
        main(sys.argv[1:] or None)
