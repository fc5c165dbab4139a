"""capture_pipeline.engine.progress: in-task progress lines."""

import logging

from capture_pipeline.engine import progress


def test_track_yields_everything_and_logs_counts(caplog):
    """Every item comes through unchanged and in order; with every_s=0 each item logs a
    line whose count is the number of items done so far out of the total."""
    caplog.set_level(logging.INFO, logger="capture_pipeline.engine.progress")
    out = list(progress.track(range(5), "texture frames 0-4", every_s=0.0))
    assert out == [0, 1, 2, 3, 4]
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 5
    assert lines[2].startswith("texture frames 0-4: 3/5 frames (")


def test_track_is_quiet_for_short_loops_and_takes_generators(caplog):
    """A loop shorter than every_s logs nothing; a generator (no len) is fine."""
    caplog.set_level(logging.INFO, logger="capture_pipeline.engine.progress")
    assert list(progress.track((i * i for i in range(4)), "x", unit="cameras")) == [0, 1, 4, 9]
    assert caplog.records == []
