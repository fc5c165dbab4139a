"""``capture-pipeline report``: a workspace's static HTML report, with each per-frame page's
frame scrubber and each subject's 4D player (:mod:`capture_pipeline.report.sequences`).

It lives beside the report rather than in the engine's CLI because the scrubbers and players
draw meshes (the maths packages), which the engine never imports; ``capture_pipeline.cli``
registers it on the app, as it does ``synth`` and ``metrics``.  ``make demo`` calls
:func:`write_report` too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from capture_pipeline.engine.cli import _echo, _runner, app


def write_report(runner, out: Path | None = None, title: str | None = None) -> Path:
    """Render ``runner``'s workspace (status of every node, the dataset's included) into
    ``out`` (default ``<workspace>/reports``); returns the index's path."""
    from capture_pipeline.report.data import pages_from_status
    from capture_pipeline.report.html import Site, render_site
    from capture_pipeline.report.sequences import add_players, add_strips

    states = runner.status()
    pages = pages_from_status(runner.store, states, {n: s.version for n, s in runner.stages.items()})
    add_strips(runner.store, pages)      # the frame scrubbers of texture, blend, track, align
    add_players(runner.store, pages)     # each subject's 4D player
    order = [n for n in runner.stages if any(s.node.stage == n for s in states)]
    return render_site(Site(title=title or f"capture-pipeline report: {runner.ws.root.name}", stages=order,
                            pages=pages, workspace=str(runner.ws.root)), out or runner.ws.report_dir)


@app.command()
def report(workspace: Path = typer.Option(..., "--workspace", "-w"),
           out: Optional[Path] = typer.Option(None, help="output folder (default <workspace>/reports)")):
    """Render the static HTML report (index, one page per stage per rig/subject/dataset, frame
    scrubbers, each subject's 4D player)."""
    _echo(str(write_report(_runner(workspace, "serial", 1, None, progress=False), out)))
