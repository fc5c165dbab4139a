"""Whole-subject projection (issue 16): seconds per frame per stage on this machine, and
the projected wall time of one minute of capture (3600 frames at 60 FPS) at 8K on 1, 4
and 16 workers.

Input: the texture bench's 8K scene (24 views of 4096x3000, 8-bit sRGB PNG, the ICT
head; ``bench.bench_texture.make_inputs``) as ``SUBJECTS`` subjects of ``FRAMES`` frames
(the same PNG bytes hard-linked per frame: decode, visibility and sampling cost the same for
any content; each capture.json names its own subject, so the artifacts differ), with the rig
folder and one OBJ per frame.  A stage's chunk is 60 frames, so the two subjects are the two
chunks that two workers share, as the 60 chunks of a one-minute subject would be.  A
workspace runs ``ingest``, ``import_rig``, ``import_meshes`` and ``texture`` (8192 x 8192)
through the CLI with ``--executor process`` on 1 and on 2 workers, each run forced
(``--force``) on a store where the 8K texel map is already built, so the one-time memo is
not in the per-frame numbers; the raw-file hash cache is emptied first, so ingest hashes the
PNGs again.

Each stage runs on its own (``--only``, so that ingest and import_meshes do not share the
wave); from the run's event log: the chunks' wall (first stage_start to last chunk_done),
the merge per node (``finalize``, the node's QA, in the run's own process: serial by design),
and seconds per frame = chunks' wall / frames.  ``by_workers_own_cores``: workers with
this machine's cores each (a cluster), ``3600 * s_per_frame(1 worker) / N`` plus one merge.
``by_workers``: workers sharing cores as here, for N workers and 3600
frames: ``3600 * s_per_frame(1 worker) / (N * e)`` plus one merge as measured per node,
where ``e`` is the parallel efficiency measured from 1 to 2 workers
(``s(1) / (2 * s(2))``), held for N > 2: an assumption (a cluster of N workers with a
core each and a store that keeps up), stated in the JSON.  What stays serial: the merge
of each chunked stage, calibration (once per rig, not per frame), and tracking, whose
frames run in order within a subject (no ``track`` stage exists yet: its row is absent,
not guessed).

Writes bench/results/subject.json.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.common import write

ROOT = Path(__file__).resolve().parents[1]
#: Subjects x frames measured per worker count: a chunk is 60 frames, so two subjects give
#: two chunks (what two workers share), each of two 8K frames.
SUBJECTS = 2
FRAMES = 2
#: One minute of capture at 60 FPS.
MINUTE_FRAMES = 3600
WORKERS_MEASURED = (1, 2)
WORKERS_PROJECTED = (1, 4, 16)
STAGES = ("ingest", "import_meshes", "texture")


def make_subjects(base: Path, out: Path, subjects: int, frames: int) -> Path:
    """``subjects`` captures of ``frames`` frames each (hard links to the one-frame 8K
    scene; each capture.json names its own subject, so their artifacts differ), the rig and
    one OBJ per frame, and a workspace over them."""
    import numpy as np

    from capture_pipeline.exchange.audio import write_wav

    cap = json.loads((base / "capture" / "capture.json").read_text())
    n = frames * 800  # 48 kHz / 60 FPS
    t = np.arange(n) / 48000.0
    tone = np.stack([0.01 * np.sin(2 * np.pi * 440 * t)] * 2, 1).astype(np.float32)
    subj = ""
    for k in range(subjects):
        c = out / f"capture{k}"
        (c / "cameras").mkdir(parents=True)
        for cam in cap["cameras"]:
            d = c / "cameras" / cam["id"]
            d.mkdir()
            for f in range(frames):
                os.link(base / "capture" / "cameras" / cam["id"] / "000000.png", d / f"{f:06d}.png")
        write_wav(c / "audio.wav", tone, 48000, 16)
        (c / "capture.json").write_text(json.dumps({**cap, "subject": f"bench{k}", "frame_count": frames,
                                                    "audio": {"file": "audio.wav", "offset_samples": 0}}, indent=2))
        subj += f'\n[subjects.s{k}]\ncapture = "{c}"\nmeshes = "{out / "meshes"}"\nrig = "rig01"\n'
    shutil.copytree(base / "rig", out / "rig")
    (out / "meshes").mkdir()
    for f in range(frames):
        os.link(base / "meshes" / "000000.obj", out / "meshes" / f"{f:06d}.obj")
    ws = out / "ws"
    ws.mkdir()
    (ws / "workspace.toml").write_text(f"""[workspace]
store = "store"
executor = "process"
workers = 1

[rigs.rig01]
rig_dir = "{out / 'rig'}"
{subj}
[stages.texture]
resolution = 8192
""")
    return ws


def _run(ws: Path, workers: int, force: tuple[str, ...], only: str | None = None
         ) -> tuple[float, float, list[dict]]:
    """One CLI run; (wall s, peak RSS of its largest process MiB, its new events)."""
    log = ws / "logs" / "events.jsonl"
    n0 = len(log.read_text().splitlines()) if log.exists() else 0
    cmd = [sys.executable, "-m", "capture_pipeline.cli", "run", "-w", str(ws), "--executor", "process",
           "--workers", str(workers), *[a for s in force for a in ("--force", s)],
           *(("--only", only) if only else ())]
    out = ws / "logs" / f"run-{workers}-{only or 'all'}.out"
    out.parent.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    with open(out, "wb") as fh:
        p = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT,
                             env=dict(os.environ, PYTHONPATH=str(ROOT)))
        _, status, ru = os.wait4(p.pid, 0)  # ru_maxrss: the largest process of the run's tree
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(out.read_text()[-4000:])
    events = [json.loads(x) for x in log.read_text().splitlines()[n0:] if x.strip()]
    return wall, ru.ru_maxrss / 1024, events


def _per_stage(events: list[dict], stages=STAGES) -> dict:
    """Per stage over all its computed nodes: chunks' wall (first stage_start to last
    chunk_done), the merges after it (one per node, in the run's process, in turn), frames
    computed (from the chunks' ranges)."""
    out = {}
    for st in stages:
        ev = [e for e in events if str(e.get("node", "")).endswith(f"/{st}")]
        start = [e["t"] for e in ev if e["event"] == "stage_start"]
        done = [e for e in ev if e["event"] == "chunk_done"]
        end = [e["t"] for e in ev if e["event"] == "stage_end"]
        if not (start and done and end):
            continue
        frames = sum(int(e["chunk"][1]) - int(e["chunk"][0]) for e in done)
        last = max(e["t"] for e in done)
        work, merge = last - min(start), max(end) - last
        nodes = len({e["node"] for e in done})
        out[st] = {"chunks_wall_s": round(work, 3), "merge_s_per_node": round(merge / nodes, 3), "frames": frames,
                   "nodes": nodes, "s_per_frame": round(work / frames, 3)}
    return out


def project(measured: dict, workers: tuple[int, ...] = WORKERS_PROJECTED, frames: int = MINUTE_FRAMES) -> dict:
    """Projected wall seconds per stage and in all for ``frames`` frames on each N workers."""
    one, two = measured[1], measured[2]
    out: dict = {"efficiency_1_to_2": {}, "by_workers": {}}
    for st in one:
        e = one[st]["s_per_frame"] / (2 * two[st]["s_per_frame"]) if two[st]["s_per_frame"] > 0 else 1.0
        out["efficiency_1_to_2"][st] = round(e, 3)
    out["by_workers_own_cores"] = {}
    for n in workers:
        per, own = {}, {}
        for st in one:
            e = 1.0 if n == 1 else out["efficiency_1_to_2"][st]
            # serial: one merge (finalize: QA of the whole node) per subject, as measured per node
            merge = one[st]["merge_s_per_node"]
            per[st] = round(frames * one[st]["s_per_frame"] / (n * e) + merge, 1)
            own[st] = round(frames * one[st]["s_per_frame"] / n + merge, 1)
        out["by_workers_own_cores"][str(n)] = {"stages_s": own, "total_s": round(sum(own.values()), 1),
                                               "total_h": round(sum(own.values()) / 3600, 2)}
        out["by_workers"][str(n)] = {"stages_s": per, "total_s": round(sum(per.values()), 1),
                                     "total_h": round(sum(per.values()) / 3600, 2)}
    return out


def main() -> None:
    from bench.bench_texture import make_inputs

    t0 = time.perf_counter()
    base = make_inputs(24, 1.0, 2048)
    gen = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="bench_subject_", dir=ROOT / ".cache") as td:
        ws = make_subjects(base, Path(td), SUBJECTS, FRAMES)
        warm_wall, _, _ = _run(ws, 2, ())  # builds the 8K texel map (memo) once
        measured, walls, rss = {}, {}, {}
        for w in WORKERS_MEASURED:
            (ws / "store" / "hashcache.sqlite").unlink(missing_ok=True)  # ingest hashes the PNGs again
            measured[w], walls[w], rss[w] = {}, {}, {}
            for st in STAGES:  # one stage a run: the runner would run ingest and import_meshes side by side
                wall, peak, ev = _run(ws, w, (st,), only=st)
                measured[w].update(_per_stage(ev, (st,)))
                walls[w][st], rss[w][st] = round(wall, 2), round(peak, 1)
    proj = project(measured)
    write("subject", {
        "inputs": {"views": 24, "image": [4096, 3000], "texture": 8192, "subjects": SUBJECTS,
                   "frames_per_subject": FRAMES,
                   "input_generation_s": round(gen, 1)},
        "measured": {str(w): {"stages": measured[w], "run_wall_s": walls[w]} for w in WORKERS_MEASURED},
        "note": "run_wall_s and peak_rss_child_mib per stage run include the CLI's start (imports, planning)",
        "first_run_wall_s": round(warm_wall, 2),
        "peak_rss_child_mib": rss,
        "projection_minute": {"frames": MINUTE_FRAMES, **proj},
        "serial": ["each chunked stage's merge (finalize: its QA), once per subject", "calibrate: once per rig",
                   "track: frames in order within a subject (stage not built yet: not in the totals)"],
        "assumptions": "by_workers: the 1->2 worker efficiency measured on this machine holds beyond 2; "
                       "by_workers_own_cores: each worker has this machine's cores to itself (a cluster node "
                       "per worker), so throughput scales with N; both: the store keeps up, and the cost per "
                       "frame does not depend on content",
        "why_efficiency_is_low_here": "one texture worker already keeps both of this machine's cores busy "
                                      "(two PNG reader threads, numba's parallel kernels): a second worker on "
                                      "the same two cores cannot add throughput, so the measured 1->2 "
                                      "efficiency is this machine's, not the executor's",
        "load_average_1min": round(os.getloadavg()[0], 2),
    })


if __name__ == "__main__":
    main()
