"""The ``capture-pipeline`` command: the engine's commands plus the simulator's ``synth``."""

from capture_pipeline import evaluate as _evaluate  # noqa: F401  (registers ``metrics`` on the app)
from capture_pipeline import synth as _synth  # noqa: F401  (registers ``synth`` on the app)
from capture_pipeline.engine.cli import app, main

__all__ = ["app", "main"]

if __name__ == "__main__":
    main()
