"""capture_pipeline: LightStage captures -> content-addressed 4D talking-head datasets.

The engine (store, stage registry, DAG runner, executors, CLI, reports) lives here;
per-subject stages live in the top-level package ``stages``, rig calibration in
``calib`` and the synthetic LightStage in ``fixtures``.
"""

__version__ = "0.1.0"
