"""Progress inside one task: periodic log lines while a stage works through its frames.

The runner shows progress per chunk (a rich bar on a terminal, log lines otherwise);
a chunk of 60 frames at 8K can take minutes, so stages wrap their per-frame loop in
:func:`track`, which logs ``<label>: <done>/<total> <unit> (<rate>)`` at most every
``every_s`` seconds, from whichever process runs the task (process-pool workers log to
stderr, see :func:`capture_pipeline.engine.executors._worker_init`; Dask workers, local or
remote, forward the records to the client, which prints them, see
:class:`capture_pipeline.engine.executors.DaskExecutor`).  Logging only: results never
depend on it.
"""

from __future__ import annotations

import logging
import time
from typing import Iterable, Iterator, TypeVar

log = logging.getLogger("capture_pipeline.engine.progress")
T = TypeVar("T")

#: Seconds between two progress lines of one task.
EVERY_S = 10.0


def track(items: Iterable[T], label: str, unit: str = "frames", total: int | None = None,
          every_s: float = EVERY_S) -> Iterator[T]:
    """Yield ``items``, logging how far the loop got every ``every_s`` seconds."""
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    t0 = last = time.monotonic()
    n = 0
    for it in items:
        yield it
        n += 1
        now = time.monotonic()
        if now - last >= every_s:
            rate = n / (now - t0)
            of = f"/{total}" if total is not None else ""
            log.info("%s: %d%s %s (%.2f %s/s)", label, n, of, unit, rate, unit)
            last = now
