"""``capture-pipeline synth``: the simulator's command.

It lives outside the engine because it imports ``fixtures`` (the simulator), which only
tests, the demo and this command may import; :mod:`capture_pipeline.cli` adds it to the
engine's command line.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from capture_pipeline.engine.cli import _echo, app


@app.command()
def synth(out: Path, frames: int = typer.Option(60, help="frames to render"),
          scale: float = typer.Option(0.125, help="fraction of 4096x3000"),
          cameras: int = typer.Option(24, help="cameras on the dome"),
          seed: int = typer.Option(0, help="random seed (same seed, same bytes)"),
          audio: Optional[Path] = typer.Option(None, help="48 kHz WAV to drive the performance (else espeak-ng)"),
          texture_size: int = typer.Option(1024, "--texture-size", help="ground-truth texture size"),
          specular: float = typer.Option(0.0, help="weak specular sheen strength (0 = off)"),
          vignetting: bool = typer.Option(False, "--vignetting", help="lens vignetting"),
          static: bool = typer.Option(False, "--static",
                                      help="neutral face, no blinks, head still: frames differ by sensor noise only"),
          calib_views: int = typer.Option(0, "--calib-views",
                                          help="board views per camera in the calibration session "
                                               "(0: shared poses only; 80: what pins down the lens edges)")):
    """Render a synthetic LightStage capture, its calibration session and ground truth."""
    from fixtures.synth import synthesize

    summary = synthesize(out, frames=frames, scale=scale, cameras=cameras, seed=seed, audio=audio,
                         texture_size=texture_size, specular=specular, vignetting=vignetting,
                         static=static, calib_views=calib_views)
    _echo(json.dumps(summary, indent=2, default=str) if summary else str(out))
