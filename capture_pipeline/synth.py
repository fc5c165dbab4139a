"""``capture-pipeline synth``: the simulator's command.

It lives outside the engine because it imports ``fixtures`` (the simulator), which only
tests, the demo and this command may import; :mod:`capture_pipeline.cli` adds it to the
engine's command line.

Before anything renders it checks every argument (the ``--audio`` file is read as a WAV)
and whether the calibration session it would render can be calibrated
(:func:`calibration_warning`: the board poses are planned exactly as the render plans
them, no image is made); it then renders into a temporary folder beside ``OUT``
(``.OUT.synth-<pid>``) and moves it into place at the end, so a failed or killed render
leaves no half ``OUT`` and a retry removes what a killed one left.  None of this is in
``fixtures/``: the fixture cache keys every capture by the simulator's source, and these
checks do not change a rendered byte.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Optional

import numpy as np
import typer

from capture_pipeline import thresholds as TH
from capture_pipeline.engine.cli import _echo, app
from capture_pipeline.errors import ConfigError, InputError

log = logging.getLogger("capture_pipeline.synth")

#: Suggested ``--scale`` values are rounded up to a multiple of this (1/32: the scales the
#: docs and tests use are 1/32, 1/16, 1/8, 1/4).
SCALE_STEP = 1 / 32


def _square_sides_px(cams, poses) -> list[list[float]]:
    """Per camera, the median side (px) of the board's squares in each pose it records."""
    from capture_pipeline.geometry.camera import project
    from fixtures import calib_session as cs

    b = cs.BOARD
    corners = cs.make_board().getChessboardCorners().astype(np.float64)
    nx, ny = b["squares_x"] - 1, b["squares_y"] - 1
    out: list[list[float]] = [[] for _ in cams]
    for p in poses:
        Xw = corners @ np.asarray(p["R"]).T + np.asarray(p["t"])
        for i in p["cameras"]:
            c = cams[i]
            uv, _ = project(Xw, c.K, c.dist, c.R, c.t)
            g = uv.reshape(ny, nx, 2)
            sides = np.r_[np.linalg.norm(np.diff(g, axis=1), axis=2).ravel(),
                          np.linalg.norm(np.diff(g, axis=0), axis=2).ravel()]
            out[i].append(float(np.median(sides)))
    return out


def _plan(scale: float, cameras: int, seed: int, calib_views: int):
    """The rig at ``scale`` and the board poses the render would use (same seeded streams)."""
    from fixtures import calib_session as cs
    from fixtures.rig import make_rig
    from fixtures.synth import _S_CALIB, _S_RIG, _rng

    cams = [c.scaled(scale) for c in make_rig(cameras, _rng(seed, _S_RIG))]
    return cams, cs.plan_board_poses(cams, _rng(seed, _S_CALIB), views_per_camera=calib_views)


def _short_cameras(sides: list[list[float]], need: float) -> list[int]:
    return [i for i, s in enumerate(sides) if sum(v >= need for v in s) < TH.CALIB_MIN_VIEWS]


def calibration_warning(scale: float, cameras: int, seed: int, calib_views: int = 0) -> str | None:
    """Why the calibration session ``synth`` would render cannot be calibrated, or None.

    A camera is short when fewer than thresholds.CALIB_MIN_VIEWS of its board views show
    squares of thresholds.CALIB_CHARUCO_MIN_SQUARE_PX or more (what calib's detector needs;
    the session's images are far below OpenCV's 3 %-perimeter floor).  The message gives
    the squares' median size and the smallest multiple of :data:`SCALE_STEP` at which no
    camera is short (checked by planning the poses again at that scale).
    """
    need = TH.CALIB_CHARUCO_MIN_SQUARE_PX
    cams, poses = _plan(scale, cameras, seed, calib_views)
    sides = _square_sides_px(cams, poses)
    short = _short_cameras(sides, need)
    if not short:
        return None
    every = [v for s in sides for v in s]
    median = float(np.median(every)) if every else 0.0
    # squares grow with the scale (the intrinsics scale with it); the 4th largest view of
    # the worst camera must reach the need
    kth = [sorted(s, reverse=True)[TH.CALIB_MIN_VIEWS - 1] if len(s) >= TH.CALIB_MIN_VIEWS else 0.0 for s in sides]
    worst = min(kth)
    advice = "no --scale up to 1 fixes it (too few board views per camera: raise --calib-views)"
    if worst > 0:
        k = int(np.ceil(scale * need / worst / SCALE_STEP - 1e-9))
        while k * SCALE_STEP <= 1.0:
            s2 = k * SCALE_STEP
            c2, p2 = _plan(s2, cameras, seed, calib_views)
            if not _short_cameras(_square_sides_px(c2, p2), need):
                advice = f"use --scale {s2:g} or more"
                break
            k += 1
    names = ", ".join(cams[i].id for i in short[:6]) + (f" and {len(short) - 6} more" if len(short) > 6 else "")
    return (f"the calibration session at --scale {scale:g} cannot be calibrated: its board squares span a median "
            f"{median:.1f} px over {len(every)} views, and {len(short)} of {cameras} camera(s) ({names}) have fewer "
            f"than {TH.CALIB_MIN_VIEWS} views with squares of >= {need:.0f} px, what calibrate's ChArUco detector "
            f"needs (thresholds.CALIB_CHARUCO_MIN_SQUARE_PX); {advice}, or texture with the ground-truth rig "
            f"(--rig OUT/gt, see README)")


def check_arguments(out: Path, frames: int, scale: float, cameras: int, texture_size: int, specular: float,
                    audio: Optional[Path], calib_views: int) -> None:
    """Every argument, before anything renders: one-line ConfigError / InputError naming it."""
    from capture_pipeline.exchange.audio import read_wav
    from fixtures.synth import _check_params

    if out.exists() and not out.is_dir():
        raise ConfigError(f"synth: OUT {out} exists and is not a folder")
    _check_params(out, frames, scale, cameras, texture_size, specular, audio)
    if calib_views < 0:
        raise ConfigError(f"synth: --calib-views must be >= 0, got {calib_views}")
    if audio is not None:
        x, sr, _ = read_wav(audio)  # InputError "<file>: not a readable WAV file (...)"
        if len(x) == 0 or sr <= 0:
            raise InputError(f"{audio}: the WAV file holds no samples (expected a speech recording)")
    parent = out.absolute().parent
    probe = parent
    while not probe.exists():
        probe = probe.parent
    if not os.access(probe, os.W_OK):
        raise ConfigError(f"synth: cannot create {out}: {probe} is not writable")


def _temp_prefix(out: Path) -> str:
    return f".{out.name}.synth-"


def _remove_leftovers(out: Path) -> None:
    """Temp folders of earlier synth runs on ``out`` whose process is gone."""
    parent = out.absolute().parent
    if not parent.is_dir():
        return
    for p in parent.glob(_temp_prefix(out) + "*"):
        pid = p.name[len(_temp_prefix(out)):]
        alive = False
        if pid.isdigit():
            try:
                os.kill(int(pid), 0)
                alive = int(pid) != os.getpid()
            except ProcessLookupError:
                alive = False
            except PermissionError:
                alive = True
        if not alive:
            log.info("synth: removing %s (left by a synth that did not finish)", p)
            shutil.rmtree(p, ignore_errors=True)


def render(out: Path, **kw) -> dict:
    """``fixtures.synth.synthesize(**kw)`` into a temp folder beside ``out``, moved to
    ``out`` (absent or an empty folder) when complete; removed when the render fails."""
    from fixtures.synth import synthesize

    out = Path(out)
    _remove_leftovers(out)
    tmp = out.absolute().parent / f"{_temp_prefix(out)}{os.getpid()}"
    tmp.parent.mkdir(parents=True, exist_ok=True)
    try:
        summary = synthesize(tmp, **kw)
        if out.is_dir():
            out.rmdir()  # empty (checked before rendering); a non-empty one raises here
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if isinstance(summary, dict):
        summary["out"] = str(out)
    return summary


@app.command()
def synth(out: Path, frames: int = typer.Option(60, help="frames to render"),
          scale: float = typer.Option(0.125, help="fraction of 4096x3000 (>= 1/8 for a session that calibrates)"),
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
                                               "(0: shared poses only; 80: what pins down the lens edges)"),
          offset_mm: float = typer.Option(1.75, "--offset-mm",
                                          help="RMS (mm) of the subject's shape offset outside the identity "
                                               "basis (0: the ground truth lies in the template's span)"),
          soft_tissue_mm: float = typer.Option(1.0, "--soft-tissue-mm",
                                               help="largest per-frame soft-tissue motion outside the 53 "
                                                    "expressions (mm; 0: off)")):
    """Render a synthetic LightStage capture (OUT/capture), its calibration session
    (OUT/session) and ground truth (OUT/gt, with the true rig OUT/gt/rig.json)."""
    check_arguments(out, frames, scale, cameras, texture_size, specular, audio, calib_views)
    for name, v in (("--offset-mm", offset_mm), ("--soft-tissue-mm", soft_tissue_mm)):
        if not v >= 0:
            raise ConfigError(f"synth: {name} must be >= 0 (mm), got {v}")
    warning = calibration_warning(scale, cameras, seed, calib_views)
    if warning:
        log.warning("synth: %s", warning)
    summary = render(out, frames=frames, scale=scale, cameras=cameras, seed=seed, audio=audio,
                     texture_size=texture_size, specular=specular, vignetting=vignetting,
                     static=static, calib_views=calib_views, offset_mm=offset_mm, soft_tissue_mm=soft_tissue_mm)
    if warning and isinstance(summary, dict):
        summary["warnings"] = [warning]
    _echo(json.dumps(summary, indent=2, default=str) if summary else str(out))
    if warning:
        typer.echo(f"warning: {warning}", err=True)
