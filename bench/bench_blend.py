"""Blend benchmark (issue 13): one 8192 x 8192 frame, seconds and peak memory.

Input: the texture tests' capture (fixtures.cache, 12 cameras, seed 0) textured at 512 by
the texture stage, its frame 0 (RGB and coverage) enlarged bilinearly to 8192 and written
as the texture stage writes it (half RGBA EXR, A = coverage), cached under
``.cache/bench_blend``.  Each run is a fresh process doing what the blend stage does per
frame with the tone already in the memo: decode the EXR, blend (alpha, log-domain
Laplacian pyramid, compiled composite), encode the half RGB EXR (the tiles beyond the
blend's reach deflated once in the set-up; on a thread) and the 1024 preview;
the per-frame set-up (template mask feathered at 8K, toned albedo enlarged, the blend's
reach, the work arrays) is timed apart, as it is made once per chunk of 60 frames; two
frames are timed, the chunk's first and one after it (the stage keeps its work arrays
from frame to frame).  Target: <= 4 s a frame on 2 cores.  Three runs; the median of the
second frames and every run are reported, with each run's peak RSS.

Writes bench/results/blend.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from bench.common import write

ROOT = Path(__file__).resolve().parents[1]
CACHE = ROOT / ".cache" / "bench_blend"
R = 8192


def make_input() -> Path:
    out = CACHE / f"texture_{R}.exr"
    if out.exists():
        return out
    import tempfile

    import cv2
    import numpy as np

    from capture_pipeline.engine.testing import run_stage
    from capture_pipeline.exchange.images import decode_exr, encode_exr
    from capture_pipeline.store import Store
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    root = cached_synth(frames=3, scale=0.125, cameras=12, seed=0, texture_size=512, audio=speech_wav())
    with tempfile.TemporaryDirectory() as td:
        view = run_stage("texture", {"capture": root / "capture", "rig_dir": root / "gt" / "rig.json",
                                     "meshes": root / "gt" / "meshes"}, Store(td),
                         overrides={"texture": {"resolution": 512, "frames": [0, 1]}})
        small = decode_exr(view.bytes("textures/000000.exr"))
    big = cv2.resize(small, (R, R), interpolation=cv2.INTER_LINEAR)
    big[:, :, 3] = np.clip(big[:, :, 3], 0, 1)
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_bytes(encode_exr(big.astype(np.float32), "half"))
    tmp.replace(out)
    return out


def one_frame(path: str) -> dict:
    """Run in a fresh process: the set-up, then one frame; timings and peak RSS."""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from bench.common import peak_rss_mib
    from capture_pipeline.exchange.images import decode_exr_planes, encode_exr_planes
    from capture_pipeline.exchange.template import default_template
    from stages.blend import Config
    from stages.blend.kernels import Blender, auto_levels, blend_frame, feathered_mask, log_template
    from stages.blend.run import EXR_LEVEL, EXR_TILE, _preview
    from stages.blend.tone import to_grid

    cfg = Config()
    t = default_template()
    data = Path(path).read_bytes()
    # warm the compiled kernels on a small frame (numba's cache loads once per process)
    small = np.zeros((64, 64, 4), np.float32)
    blend_frame(small, np.ones((64, 64), np.float32), np.zeros((64, 64, 3), np.float32), 1, cfg.feather)
    decode_exr_planes(encode_exr_planes(np.zeros((4, 64, 64), np.float16), ("R", "G", "B", "A")))
    t0 = time.perf_counter()
    fm = feathered_mask(t.alpha_weight(), R, cfg.feather)
    logP = log_template(to_grid(t.albedo_linear(), R))  # the toned albedo costs the same
    blender = Blender(R, auto_levels(R), cfg.feather, fm, logP)  # with the blend's reach
    # the tiles beyond the blend's reach, deflated once per chunk (stages/blend/run.py)
    reuse = blender.template_chunks(EXR_TILE, EXR_LEVEL)
    setup = time.perf_counter() - t0
    out = {"setup_s": round(setup, 3), "static_tiles": len(reuse)}
    buf = None
    encoder = ThreadPoolExecutor(max_workers=1)
    for k in ("first", "second"):  # the chunk's first frame, and one after it (buffers reused)
        t0, c0 = time.perf_counter(), time.process_time()
        # as the stage: the chunk's first frame decoded whole, later ones where the blend reads
        buf, names = decode_exr_planes(data, path, out=buf, select=None if buf is None else blender.needed)
        t1, c1 = time.perf_counter(), time.process_time()
        planes, a = blender(buf, names)
        t2, c2 = time.perf_counter(), time.process_time()
        # as the stage: the EXR on a thread while the preview is made
        job = encoder.submit(encode_exr_planes, planes, ("R", "G", "B"), "half", tile=EXR_TILE, level=EXR_LEVEL,
                             reuse=reuse)
        png = _preview(planes, 1024)
        tx = time.perf_counter()
        exr = job.result()
        t3, c3 = time.perf_counter(), time.process_time()
        out[k] = {"decode_s": round(t1 - t0, 3), "blend_s": round(t2 - t1, 3), "encode_s": round(t3 - t2, 3),
                  "preview_s": round(tx - t2, 3), "frame_s": round(t3 - t0, 3),
                  "cpu_s": {"decode": round(c1 - c0, 2), "blend": round(c2 - c1, 2),
                            "encode_and_preview": round(c3 - c2, 2), "frame": round(c3 - c0, 2)},
                  "load_avg_1min": round(os.getloadavg()[0], 2)}
    encoder.shutdown()
    out.update(exr_mib=round(len(exr) / 2 ** 20, 1), preview_kib=round(len(png) / 1024, 1),
               peak_rss_mib=round(peak_rss_mib(), 1))
    return out


def main() -> None:
    src = make_input()
    runs = []
    for _ in range(3):
        p = subprocess.run([sys.executable, "-m", "bench.bench_blend", "--frame", str(src)], cwd=ROOT,
                           capture_output=True, text=True, timeout=900)
        if p.returncode != 0:
            raise RuntimeError(p.stderr[-2000:])
        runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    med = {k: sorted(r["second"][k] for r in runs)[1] for k in ("frame_s", "decode_s", "blend_s", "encode_s")}
    write("blend", {"resolution": R, "target_frame_s": 4.0, "median_frame_s": med["frame_s"],
                    "median_parts_s": med, "ok": med["frame_s"] <= 4.0,
                    "median_peak_rss_mib": sorted(r["peak_rss_mib"] for r in runs)[1], "runs": runs,
                    "note": "frame = decode EXR + blend + encode EXR and preview, tone in the memo, work arrays "
                            "kept from the chunk's first frame (the median is of the second frame); setup once "
                            "per chunk"})


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--frame":
        print(json.dumps(one_frame(sys.argv[2])))
    else:
        main()
