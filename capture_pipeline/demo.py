"""`make demo`: build a small synthetic LightStage capture, run every registered stage on
it through a workspace, write the reports and print where ``index.html`` is.  The capture
is entered twice: ``subj01`` with the simulator's true meshes (``import_meshes``),
``subj01_tracked`` without (the ``track`` stage makes them); both textures are scored
against the true textures and the two PSNRs printed.

The synthetic capture is cached by its parameters (fixtures.cache), so a second
``make demo`` re-renders nothing and every stage is a cache hit.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

#: Small but convincing: the full 24-camera dome at 1/8 of 4096x3000, half a second.
DEMO_SYNTH = dict(frames=30, scale=0.125, cameras=24, seed=7, texture_size=1024)
#: At 1/8 scale (512x375 views) a 1024 texture has about one texel per camera pixel on
#: the skin: more texels would only interpolate.
DEMO_STAGES = {"texture": {"resolution": 1024, "geometry_resolution": 1024}}
#: The demo's takes are half a second (15 frames at 30 FPS): the export is shown on them with
#: its length rule and windows scaled down (a real dataset keeps min_frames = 301).
DEMO_EXPORT = {"min_frames": 10, "window": 8, "prev": 2, "shard_texture_size": 64}


def _progress_lines(every_s: float = 5.0):
    """A ``progress(step, done, total)`` callback that logs a line at most every few seconds."""
    import time

    last = {"t": 0.0, "step": None}

    def report(step: str, done: int, total: int) -> None:
        now = time.monotonic()
        if step != last["step"] or done == total or now - last["t"] >= every_s:
            logging.info("[demo] rendering %s %d/%d", step, done, total)
            last.update(t=now, step=step)

    return report


#: ``--dataset N``: N synthetic subjects long enough for TexTalker's rules (620 capture frames
#: = 310 at 30 FPS, over min_frames = 301) at 1/8 scale; 6 cameras keep the render near
#: 0.5 s a frame on two cores; the last subject is Test-B.
DATASET_SYNTH = dict(frames=620, scale=0.125, cameras=6, texture_size=512, session=False)
DATASET_STAGES = {"texture": {"resolution": 512, "geometry_resolution": 512}}


def dataset_demo(n: int, out: Path, frames: int, cameras: int, executor: str) -> int:
    """`make export-demo`: ``n`` synthetic subjects (seeds 101..), their true meshes textured,
    blended and aligned, exported with the default rules; prints where the package and the
    report are, the package's size and the time each part took."""
    import shutil
    import time

    from capture_pipeline.engine import workspace as wsmod
    from capture_pipeline.engine.events import EventLog
    from capture_pipeline.engine.executors import make_executor
    from capture_pipeline.engine.runner import Runner
    from capture_pipeline.errors import PipelineError
    from capture_pipeline.report.command import write_report
    from capture_pipeline.store.checkout import checkout
    from fixtures.cache import cached_synth

    t0 = time.perf_counter()
    ids = [f"ID{k + 1:03d}" for k in range(n)]
    caps = {}
    for k, sid in enumerate(ids):
        params = dict(DATASET_SYNTH, frames=frames, cameras=cameras, seed=101 + k)
        print(f"[export-demo] {sid}: synthetic capture {params} (cached by content)")
        caps[sid] = cached_synth(progress=_progress_lines(), **params)
    t_render = time.perf_counter() - t0
    out = out.absolute()
    wsmod.init(out, rigs={f"rig_{sid}": {"rig_dir": str(c / "gt" / "rig.json")} for sid, c in caps.items()},
               subjects={sid: {"capture": str(c / "capture"), "rig": f"rig_{sid}", "meshes": str(c / "gt" / "meshes")}
                         for sid, c in caps.items()},
               stages={**DATASET_STAGES, "export": {"test_b": [ids[-1]]} if n > 1 else {}}, force=True)
    try:
        ws = wsmod.load(out)
        ex = make_executor(executor)
        runner = Runner(ws, executor=ex, events=EventLog(ws.log_dir / "events.jsonl"))
        try:
            t1 = time.perf_counter()
            runner.run(until="export")
            t_run = time.perf_counter() - t1
        finally:
            ex.close()
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    ref = f"dataset/{ws.dataset.id}/export"
    shutil.rmtree(out / "export", ignore_errors=True)
    files = checkout(runner.store.view(runner.store.get_ref(ref)), out / "export", label=ref)
    index = write_report(runner, title="capture-pipeline export demo")
    size = sum(p.stat().st_size for p in (out / "export").rglob("*") if p.is_file())
    print(f"[export-demo] {n} subjects x {frames} capture frames: render {t_render:.0f} s, "
          f"stages {t_run:.0f} s; package {len(files)} files, {size / 1e9:.2f} GB")
    for sub in ("textalker", "vocaset", "shards"):
        print(f"[export-demo] {sub}: {out / 'export' / sub}")
    print(f"[export-demo] report: {index}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="capture_pipeline.demo", description=__doc__)
    ap.add_argument("--out", default="demo", help="workspace folder to create (default: demo)")
    ap.add_argument("--frames", type=int, default=DEMO_SYNTH["frames"])
    ap.add_argument("--scale", type=float, default=DEMO_SYNTH["scale"], help="fraction of 4096x3000")
    ap.add_argument("--cameras", type=int, default=DEMO_SYNTH["cameras"])
    ap.add_argument("--texture-resolution", type=int,
                    default=DEMO_STAGES["texture"]["resolution"], help="texture stage output size")
    ap.add_argument("--executor", default="process")
    ap.add_argument("--dataset", type=int, default=0,
                    help="instead: N subjects of 620 frames each, exported (make export-demo)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)
    if args.dataset:
        frames = args.frames if args.frames != DEMO_SYNTH["frames"] else DATASET_SYNTH["frames"]
        cams = args.cameras if args.cameras != DEMO_SYNTH["cameras"] else DATASET_SYNTH["cameras"]
        return dataset_demo(args.dataset, Path(args.out), frames, cams, args.executor)

    from capture_pipeline.engine import workspace as wsmod
    from capture_pipeline.engine.events import EventLog
    from capture_pipeline.engine.executors import make_executor
    from capture_pipeline.engine.runner import Runner
    from capture_pipeline.errors import PipelineError
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    out = Path(args.out).absolute()
    params = dict(DEMO_SYNTH, frames=args.frames, scale=args.scale, cameras=args.cameras,
                  audio=str(speech_wav()))
    stages = {"texture": {"resolution": args.texture_resolution,
                          "geometry_resolution": args.texture_resolution}, "export": DEMO_EXPORT}
    print(f"[demo] synthetic capture {params} (cached by content)")
    data = cached_synth(progress=_progress_lines(), **params)
    (out).mkdir(parents=True, exist_ok=True)
    # subj01 is textured from the simulator's true meshes (import_meshes), subj01_tracked
    # from the same capture tracked (no meshes folder: the track stage); both texture pages
    # score against the true textures, which the pipeline itself never reads
    gt_tex = {"gt_textures": str(data / "gt" / "textures")} if (data / "gt" / "textures").is_dir() else {}
    wsmod.init(out, rigs={"rig01": {"session": str(data / "session")}},
               subjects={"subj01": {"capture": str(data / "capture"), "rig": "rig01",
                                    "meshes": str(data / "gt" / "meshes"), **gt_tex},
                         "subj01_tracked": {"capture": str(data / "capture"), "rig": "rig01", **gt_tex,
                                            "gt_tracking": str(data / "gt" / "tracking.npz")}},
               stages=stages, force=True)
    try:
        ws = wsmod.load(out)
        ex = make_executor(args.executor)
        runner = Runner(ws, executor=ex, events=EventLog(ws.log_dir / "events.jsonl"))
        try:
            done = runner.run()
            # the dataset's package (every subject together) is built only when asked for, and
            # only from takes as long as its (scaled-down) length rule
            if args.frames // 2 >= DEMO_EXPORT["min_frames"]:
                done.update(runner.run(until="export"))
            else:
                print(f"[demo] export skipped: {args.frames} frames give {args.frames // 2} at 30 FPS, "
                      f"under the demo's min_frames = {DEMO_EXPORT['min_frames']}")
        finally:
            ex.close()
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    from capture_pipeline.report.command import write_report

    index = write_report(runner, title="capture-pipeline demo")
    evs = runner.events.events
    computed = sorted(e["node"] for e in evs if e["event"] == "stage_end")
    cached = sorted(e["node"] for e in evs if e["event"] == "cache_hit")
    print(f"[demo] {len(done)} stage(s) done: {len(computed)} computed"
          f"{' (' + ', '.join(computed) + ')' if computed else ''}, {len(cached)} cache hit(s)")
    for subj in ("subj01", "subj01_tracked"):
        aid = runner.store.get_ref(f"subject/{subj}/texture")
        if aid:
            m = runner.store.get_manifest(aid).get("qa", {}).get("metrics", {})
            psnr = m.get("gt_psnr_db", {}).get("value")
            src = "true meshes (import_meshes)" if subj == "subj01" else "tracked meshes (track)"
            print(f"[demo] texture from {src}: "
                  + (f"PSNR {psnr:.2f} dB against the true texture" if psnr is not None else "no ground truth"))
    print(f"[demo] synthetic capture QA: {data / 'qa' / 'index.html'}")
    from capture_pipeline.report.html import fmt_size, player_page, player_sizes

    for subj in ("subj01", "subj01_tracked"):
        if player_page(ws.report_dir, subj).is_file():
            z = player_sizes(ws.report_dir, subj)
            print(f"[demo] 4D player {subj}: {player_page(ws.report_dir, subj)} ({fmt_size(z['total'])} for "
                  f"{z['n_frames']} frames; a one-minute subject at 60 FPS: {fmt_size(z['projected_minute_60fps'])})")
    aid = runner.store.get_ref(f"dataset/{ws.dataset.id}/export")
    if aid:
        import shutil

        from capture_pipeline.store.checkout import checkout

        shutil.rmtree(out / "export", ignore_errors=True)
        checkout(runner.store.view(aid), out / "export", label=f"dataset/{ws.dataset.id}/export")
        print(f"[demo] training package (TexTalker, VOCASET, shards): {out / 'export'}")
    print(f"[demo] report: {index}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
