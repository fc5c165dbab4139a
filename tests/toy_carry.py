"""A toy ``Chunked(carry=True)`` stage for the engine tests (registered only by them).

``toy_walk`` (subject level, input ``toy_source``): a random walk over ``n_frames``
frames, each chunk starting from the last position its predecessor stored
(``state/<start>``), steps from a Generator seeded by the frame number, so the walk is the
same numbers however it was chunked.  ``$TOY_WALK_FAIL_AT=<frame>`` makes the chunk that
holds that frame raise (a crash mid-chain for the resume test; the id is unchanged).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import PREVIOUS_CHUNK, Chunked, Input, Result, Stage, field_doc


@dataclass(frozen=True)
class WalkConfig:
    """Toy carried stage."""

    n_frames: int = field_doc(100, "frames to walk")
    chunk_frames: int = field_doc(25, "frames per chunk")


def walk(seed: int, frames: range, start: float) -> np.ndarray:
    out, pos = [], start
    for f in frames:  # one addition per frame, so chunk boundaries do not change the rounding
        pos += np.random.default_rng([seed, f]).standard_normal()
        out.append(pos)
    return np.array(out)


def _seed(inputs) -> int:
    return int(inputs["source"].id[:8], 16)


def run_walk_chunk(inputs, cfg, frames: range):
    fail = os.environ.get("TOY_WALK_FAIL_AT")
    if fail is not None and int(fail) in frames:
        raise RuntimeError(f"toy_walk: told to fail at frame {fail}")
    prev = inputs.get(PREVIOUS_CHUNK)
    if (prev is None) != (frames.start == 0):
        raise AssertionError(f"toy_walk: chunk {frames.start} got previous={prev}")
    start = 0.0 if prev is None else float(np.asarray(prev.array(_state(prev)))[0])
    pos = walk(_seed(inputs), frames, start)
    out = Result(schema="toy_walk")
    out.array(f"walk/{frames.start:06d}", pos.astype(np.float64), units="au")
    out.array(f"state/{frames.start:06d}", pos[-1:].astype(np.float64), units="au")
    return out


def _state(view) -> str:
    (name,) = [m for m in view.members() if m.startswith("state/")]
    return name


def finalize_walk(inputs, cfg, chunks):
    res = Result(schema="toy_walk", attrs={"n_frames": cfg.n_frames})
    res.metric("end", float(np.asarray(chunks[-1].array(_state(chunks[-1])))[0]))
    return res


STAGE = register(Stage("toy_walk", "subject", (Input("source", ("toy_source",)),), WalkConfig, "1",
                       chunked=Chunked(lambda inputs, cfg: cfg.n_frames, run_walk_chunk, finalize_walk, carry=True),
                       module=__name__))
