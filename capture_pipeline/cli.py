"""The ``capture-pipeline`` command: the engine's commands plus ``report`` (the HTML report),
``metrics`` (capture_pipeline.evaluate) and the simulator's ``synth``."""

from capture_pipeline import evaluate as _evaluate  # noqa: F401  (registers ``metrics`` on the app)
from capture_pipeline import synth as _synth  # noqa: F401  (registers ``synth`` on the app)
from capture_pipeline.engine.cli import app, main
from capture_pipeline.report import command as _report  # noqa: F401  (registers ``report``)

__all__ = ["app", "main"]

if __name__ == "__main__":
    main()
