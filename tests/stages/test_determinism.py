"""The real stages give byte-identical artifacts whatever the executor and thread count.

Worker processes run with one BLAS/OpenCV/torch thread, an inline or serial run with
every core; a reduction whose order depends on the thread count would change the bytes
and so the artifact ids.  The demo-sized synthetic workspace (all stages) is run into two
fresh stores: once serially with the default thread counts, once on the Dask executor
(worker processes, single-threaded), and every node's artifact id must match."""

from __future__ import annotations

import pytest

from capture_pipeline.engine import workspace as wsmod
from capture_pipeline.engine.executors import make_executor
from capture_pipeline.engine.runner import Runner

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def capture():
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    # the same capture as tests/capture_pipeline/test_demo.py: rendered once for both
    return cached_synth(frames=2, scale=0.125, cameras=24, seed=7, texture_size=1024,
                        audio=str(speech_wav()))


def _run(root, data, executor: str) -> dict[str, str]:
    wsmod.init(root, rigs={"r": {"session": str(data / "session")}},
               subjects={"s": {"capture": str(data / "capture"), "rig": "r",
                               "meshes": str(data / "gt" / "meshes")}},
               stages={"texture": {"resolution": 512, "geometry_resolution": 512}})
    ex = make_executor(executor, workers=2)
    try:
        done = Runner(wsmod.load(root), executor=ex).run()
    finally:
        ex.close()
    return {n.ref: aid for n, aid in done.items()}


def test_serial_and_dask_give_identical_artifacts(capture, tmp_path):
    a = _run(tmp_path / "serial", capture, "serial")
    b = _run(tmp_path / "dask", capture, "dask")
    assert set(a) == {"rig/r/calibrate", "subject/s/ingest", "subject/s/import_meshes",
                      "subject/s/texture", "subject/s/blend", "subject/s/align"}
    assert a == b
