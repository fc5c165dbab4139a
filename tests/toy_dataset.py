"""A toy dataset-level stage for the engine tests (registered only by them).

``toy_gather`` (dataset level): its slot ``source`` is ``per_subject``, filled by every
subject's ``toy_source``; it stores the subjects it saw and, per subject, that artifact's
id, so a test can check what the planner handed it.
"""

from __future__ import annotations

from dataclasses import dataclass

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Input, Result, Stage, field_doc


@dataclass(frozen=True)
class GatherConfig:
    """Toy gathering stage."""

    salt: str = field_doc("", "mixed into the output")


def run_gather(inputs, cfg):
    views = inputs.per_subject("source")
    out = Result(schema="toy_gather")
    out.json("gathered.json", {"subjects": list(views), "ids": {k: v.id for k, v in views.items()},
                               "salt": cfg.salt})
    return out


STAGE = register(Stage("toy_gather", "dataset", (Input("source", ("toy_source",), per_subject=True),),
                       GatherConfig, "1", run=run_gather, module=__name__))
