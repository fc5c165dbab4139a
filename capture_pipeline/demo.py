"""`make demo`: build a small synthetic LightStage capture, run every registered stage on
it through a workspace, write the reports and print where ``index.html`` is.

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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="capture_pipeline.demo", description=__doc__)
    ap.add_argument("--out", default="demo", help="workspace folder to create (default: demo)")
    ap.add_argument("--frames", type=int, default=DEMO_SYNTH["frames"])
    ap.add_argument("--executor", default="process")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stderr)

    from fixtures.assets import speech_wav  # noqa: PLC0415
    from fixtures.cache import cached_synth  # noqa: PLC0415

    from . import registry  # noqa: PLC0415
    from . import workspace as wsmod  # noqa: PLC0415
    from .errors import PipelineError  # noqa: PLC0415
    from .events import EventLog  # noqa: PLC0415
    from .executors import make_executor  # noqa: PLC0415
    from .report.html import Site, render_site  # noqa: PLC0415
    from .report_data import pages_from_status  # noqa: PLC0415
    from .runner import Runner  # noqa: PLC0415

    out = Path(args.out).absolute()
    params = dict(DEMO_SYNTH, frames=args.frames, audio=str(speech_wav()))
    print(f"[demo] synthetic capture {params} (cached by content)")
    data = cached_synth(**params)
    (out).mkdir(parents=True, exist_ok=True)
    wsmod.init(out, rigs={"rig01": {"session": str(data / "session")}},
               subjects={"subj01": {"capture": str(data / "capture"), "rig": "rig01",
                                    "meshes": str(data / "gt" / "meshes")}}, force=True)
    try:
        ws = wsmod.load(out)
        ex = make_executor(args.executor)
        runner = Runner(ws, executor=ex, events=EventLog(ws.log_dir / "events.jsonl"))
        try:
            done = runner.run()
        finally:
            ex.close()
        states = runner.status()
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    stages = registry.all_stages()
    pages = pages_from_status(runner.store, states, {n: s.version for n, s in stages.items()})
    order = [n for n in stages if any(s.node.stage == n for s in states)]
    index = render_site(Site(title="capture-pipeline demo", stages=order, pages=pages,
                             workspace=str(out)), ws.report_dir)
    print(f"[demo] {len(done)} stage run(s) done: {', '.join(sorted(n.ref for n in done))}")
    print(f"[demo] synthetic capture QA: {data / 'qa' / 'index.html'}")
    print(f"[demo] report: {index}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
