"""Toy stages that exercise the engine (never in the registry users see).

``toy_source`` (subject level, raw ``capture``): reads every file of the raw folder and
stores a per-file digest table.  ``toy_frames`` (chunked over ``n_frames`` from the
config): per chunk a deterministic array from a seeded Generator keyed by the frame
numbers and the upstream id (``$TOY_TRACK_S`` set: in-task progress lines every that many
seconds, logging only).  ``toy_sum`` reduces ``toy_frames``.  ``toy_rig`` is a rig
level stage consumed by ``toy_sum``.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass

import numpy as np

from capture_pipeline.engine.progress import track
from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Chunked, Input, Raw, Result, Stage, field_doc
from capture_pipeline.errors import InputError


@dataclass(frozen=True)
class SourceConfig:
    """Toy: no knobs but a salt."""

    salt: str = field_doc("", "mixed into the output, to test config changes")


def run_source(inputs, cfg):
    raw = inputs["capture"]
    rows = []
    for rel in raw.files():
        data = raw.read_bytes(rel)
        if rel.endswith(".bad"):
            raise InputError(f"{raw.location}: file '{rel}' is marked bad")
        rows.append([rel, hashlib.sha256(data + cfg.salt.encode()).hexdigest()])
    res = Result(schema="toy_source")
    res.json("files.json", rows)
    res.metric("n_files", len(rows), threshold=1, compare=">=", headline=True)
    return res


@dataclass(frozen=True)
class FramesConfig:
    """Toy chunked stage."""

    n_frames: int = field_doc(120, "frames to make")
    chunk_frames: int = field_doc(30, "frames per chunk")
    size: int = field_doc(16, "array size per frame")
    sleep: float = field_doc(0.0, "seconds to sleep per chunk (for kill tests)")


def _n_frames(inputs, cfg):
    return cfg.n_frames


def run_frames_chunk(inputs, cfg, frames: range):
    seed = int(inputs["source"].id[:8], 16)
    out = Result(schema="toy_frames")
    rng = np.random.default_rng([seed, frames.start])
    arr = rng.standard_normal((len(frames), cfg.size)).astype(np.float32)
    if cfg.sleep:
        time.sleep(cfg.sleep)
    # in-task progress lines, every TOY_TRACK_S seconds when set (logging only: ids unchanged)
    for _ in track(frames, f"toy_frames frames {frames.start}-{frames.stop - 1}",
                   every_s=float(os.environ.get("TOY_TRACK_S", "inf"))):
        pass
    out.array(f"frames/{frames.start:06d}", arr, units="au")
    return out


def finalize_frames(inputs, cfg, chunks):
    out = Result(schema="toy_frames", attrs={"n_frames": cfg.n_frames})
    total = sum(float(np.asarray(c.array(f"frames/{c.manifest['provenance']['chunk'][0]:06d}")).sum())
                for c in chunks)
    out.metric("total", total)
    return out


@dataclass(frozen=True)
class RigConfig:
    """Toy rig stage."""

    gain: float = field_doc(2.0, "a number")


def run_rig(inputs, cfg):
    raw = inputs["session"]
    res = Result(schema="toy_rig")
    res.json("rig.json", {"gain": cfg.gain, "n": len(raw.files())})
    return res


@dataclass(frozen=True)
class SumConfig:
    """Toy reducer."""

    scale: float = field_doc(1.0, "multiplies the sum")


def run_sum(inputs, cfg):
    fr = inputs["frames"]
    gain = inputs["rig"].json("rig.json")["gain"]
    names = [m for m in fr.members() if m.startswith("frames/")]
    s = sum(float(np.asarray(fr.array(m)).sum()) for m in names)
    res = Result(schema="toy_sum")
    res.array("sum", np.array([s * cfg.scale * gain]))
    res.metric("sum", s, threshold=1e9, headline=True)
    return res


STAGES = [
    register(Stage("toy_source", "subject", (Raw("capture"),), SourceConfig, "1", run=run_source, module=__name__)),
    register(Stage("toy_frames", "subject", (Input("source", ("toy_source",)),), FramesConfig, "1",
                   chunked=Chunked(_n_frames, run_frames_chunk, finalize_frames), module=__name__)),
    register(Stage("toy_rig", "rig", (Raw("session"),), RigConfig, "1", run=run_rig, module=__name__)),
    register(Stage("toy_sum", "subject", (Input("frames", ("toy_frames",)), Input("rig", ("toy_rig",))),
                   SumConfig, "1", run=run_sum, module=__name__)),
]
