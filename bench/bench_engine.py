"""Engine benchmarks: hashing throughput (vs b3sum) and the no-op rerun of a finished
3600-frame, 60-chunk subject (toy stages).

Targets (issue 2): hashing >= 1.5 GB/s on one core for files in the page cache; a
no-op rerun under 2 s wall.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import peak_rss_mib, write

ROOT = Path(__file__).resolve().parents[1]


def bench_hash(size_mib: int = 1024) -> dict:
    from capture_pipeline.store.hashing import digest_file

    d = Path(tempfile.mkdtemp())
    f = d / "blob.bin"
    rng = np.random.default_rng(0)
    with open(f, "wb") as fh:
        for _ in range(size_mib // 64):
            fh.write(rng.integers(0, 256, 64 << 20, dtype=np.uint8).tobytes())
    digest_file(f)  # into the page cache
    os.environ["RAYON_NUM_THREADS"] = "1"
    best = min(_timed(lambda: digest_file(f)) for _ in range(3))
    out = {"size_mib": size_mib, "seconds": round(best, 4), "gb_per_s": round(size_mib * 2**20 / best / 1e9, 3),
           "target_gb_per_s": 1.5}
    if shutil.which("b3sum"):
        t = min(_timed(lambda: subprocess.run(["b3sum", "--num-threads", "1", str(f)], check=True,
                                              capture_output=True)) for _ in range(3))
        out["b3sum_1thread_gb_per_s"] = round(size_mib * 2**20 / t / 1e9, 3)
        out["ratio_vs_b3sum"] = round(t / best, 3)
    shutil.rmtree(d)
    return out


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def bench_noop() -> dict:
    d = Path(tempfile.mkdtemp())
    sys.path.insert(0, str(ROOT))
    from tests.conftest import toy_workspace

    toy_workspace(d, n_frames=3600, chunk=60)
    env = dict(os.environ, CAPTURE_PIPELINE_STAGES="tests.toy_stages", CAPTURE_PIPELINE_NO_BUILTIN="1",
               PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "capture_pipeline.cli", "run", "-w", str(d), "--executor", "process"]
    t_first = _timed(lambda: subprocess.run(cmd, env=env, check=True, capture_output=True))
    times = [_timed(lambda: subprocess.run(cmd, env=env, check=True, capture_output=True)) for _ in range(3)]
    shutil.rmtree(d)
    return {"frames": 3600, "chunks": 60, "first_run_s": round(t_first, 3),
            "noop_rerun_wall_s": round(min(times), 3), "noop_rerun_runs_s": [round(t, 3) for t in times],
            "target_s": 2.0, "peak_rss_children_mib": round(peak_rss_mib(children=True), 1)}


def main() -> None:
    noop = bench_noop()  # first, so that its children peak RSS is its own
    write("engine", {"noop_rerun": noop, "hashing": bench_hash(),
                     "peak_rss_mib": round(peak_rss_mib(), 1)})


if __name__ == "__main__":
    main()
