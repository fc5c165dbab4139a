"""The run's JSON-lines event log and its progress display.

Events (one JSON object a line, appended to ``<workspace>/logs/events.jsonl``):
``run_start``, ``run_end``, ``stage_start``, ``stage_end``, ``cache_hit``,
``cache_miss``, ``chunk_done``, ``stage_error`` (a node failed: its ``message``, one line),
``error`` (the run stopped); each with ``t`` (unix time), ``run`` (run id)
and ``node`` (``subject/<id>/<stage>``) where it applies.  Timings live here, never in
artifacts, so artifacts stay byte-identical between runs.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import uuid
from pathlib import Path

log = logging.getLogger("capture_pipeline")


class EventLog:
    def __init__(self, path: str | os.PathLike | None, progress: bool | None = None):
        self.path = Path(path) if path else None
        if self.path:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.run_id = uuid.uuid4().hex[:12]
        self.events: list[dict] = []
        self.tty = sys.stderr.isatty() if progress is None else progress
        self._progress = None
        self._tasks: dict[str, int] = {}
        self._last_line = 0.0

    def emit(self, event: str, **fields) -> dict:
        rec = {"t": round(time.time(), 3), "run": self.run_id, "event": event, **fields}
        self.events.append(rec)
        if self.path:
            with open(self.path, "a") as f:
                f.write(json.dumps(rec, sort_keys=True) + "\n")
        return rec

    # -------------------------------------------------------- progress
    def start_progress(self, node: str, total: int) -> None:
        if self.tty:
            if self._progress is None:
                from rich.progress import (
                    BarColumn,
                    MofNCompleteColumn,
                    Progress,
                    TextColumn,
                    TimeElapsedColumn,
                    TimeRemainingColumn,
                )

                self._progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                          MofNCompleteColumn(), TimeElapsedColumn(),
                                          TimeRemainingColumn(), transient=False)
                self._progress.start()
            self._tasks[node] = self._progress.add_task(node, total=total)
        else:
            log.info("%s: %d chunk(s) to compute", node, total)

    def advance(self, node: str, done: int, total: int) -> None:
        if self._progress is not None and node in self._tasks:
            self._progress.update(self._tasks[node], completed=done)
        elif not self.tty:
            now = time.time()
            if now - self._last_line > 5 or done == total:
                log.info("%s: %d/%d chunks", node, done, total)
                self._last_line = now

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
