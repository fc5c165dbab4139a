"""The track stage end to end (issue 12) on the blink tests' capture (seed 100, 12 cameras
at 1024x750, speech, head motion, a blink every 0.35 s; tests/stages/track/test_blink.py),
frames 0..3 in chunks of 2 (so the second chunk starts from the first's carried state),
against the simulator's ground truth over the template's tracked vertices.

What holds today: the *motion* (each frame's displacement from frame 0) and the head pose
are tracked to a fraction of the true motion; the *absolute* shape inherits frame 0's
registration error (landmark + silhouette fit, ~3 mm mean on this subject, mostly
tangential), so issue 12's absolute bound (mean <= 0.3 mm) is a strict xfail until the
frame-A registration reaches it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import InputError
from capture_pipeline.geometry.rotation import rodrigues
from capture_pipeline.schemas.mesh_sequence import MeshSequence
from capture_pipeline.store import Store
from stages.track.qa import series
from tests.stages.track.test_photometric import SYNTH

FRAMES = [0, 4]
OV = {"track": {"frames": FRAMES, "chunk_frames": 2}}


@pytest.fixture(scope="module")
def capture() -> Path:
    pytest.importorskip("mediapipe")
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(**SYNTH, audio=speech_wav())


def _raws(root: Path, **kw) -> dict:
    return {"capture": root / "capture", "rig_dir": root / "gt" / "rig.json", **kw}


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Store:
    return Store(str(tmp_path_factory.mktemp("track") / "store"))


@pytest.fixture(scope="module")
def bad_store(tmp_path_factory) -> Store:
    """One store for the bad-input tests (the capture ingested once); none of them may leave a track."""
    return Store(str(tmp_path_factory.mktemp("bad") / "store"))


@pytest.fixture(scope="module")
def tracked(capture, store):
    view = run_stage("track", _raws(capture), store, OV)
    gt = np.load(capture / "gt" / "tracking.npz")
    ms = MeshSequence(view)
    V = np.stack([ms.vertices(f) for f in range(ms.n_frames)]).astype(np.float64)
    return dict(view=view, ms=ms, V=V, G=gt["vertices"][FRAMES[0]:FRAMES[1]].astype(np.float64),
                tr=gt["tracked_mask"].astype(bool), gt=gt)



@pytest.mark.slow
def test_sequence_is_the_templates_topology_with_per_frame_data(tracked):
    """A mesh_sequence texture can read (the template's faces and packed UVs), one mesh per
    frame, and per frame a pose, closure weights, residuals and the views seen."""
    from capture_pipeline.exchange.template import default_template

    tpl = default_template()
    ms, view = tracked["ms"], tracked["view"]
    assert ms.n_frames == FRAMES[1] - FRAMES[0] and view.attrs["first_frame"] == FRAMES[0]
    np.testing.assert_array_equal(ms.faces, tpl.faces)
    assert ms.uvs.min() >= 0 and ms.uvs.max() <= 1
    n = ms.n_frames
    assert series([view], "pose").shape == (n, 3, 4)
    assert series([view], "blink").shape == (n, 2)
    assert series([view], "residual").shape == (n, 2)
    assert series([view], "views").shape == (n, len(view.attrs["cameras"]))
    assert np.isfinite(tracked["V"]).all()


@pytest.mark.slow
def test_motion_and_pose_follow_the_ground_truth(tracked):
    """Each frame's displacement from frame 0 against the true one, over the tracked
    vertices: median <= 0.2 mm and <= 0.35 x the true motion's median by the last frame
    (measured 0.09-0.11 mm against 0.3-0.46 mm of true motion); the head rotation relative
    to frame 0 within 0.1 deg of the truth (measured <= 0.04)."""
    V, G, tr = tracked["V"], tracked["G"], tracked["tr"]
    pose = series([tracked["view"]], "pose")
    gt = tracked["gt"]
    report = []
    for f in range(1, len(V)):
        err = np.linalg.norm((V[f] - V[0])[tr] - (G[f] - G[0])[tr], axis=1)
        true = np.linalg.norm((G[f] - G[0])[tr], axis=1)
        Rt = pose[f, :, :3] @ pose[0, :, :3].T
        Rg = gt["head_R"][FRAMES[0] + f] @ gt["head_R"][FRAMES[0]].T
        rot = float(np.degrees(np.linalg.norm(rodrigues(Rt @ Rg.T))))
        report.append((f, float(np.median(err)), float(np.median(true)), rot))
        assert np.median(err) <= 0.2, report[-1]
        assert rot <= 0.1, report[-1]
    f, e, t, _ = report[-1]
    assert e <= 0.35 * t, report


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 12's absolute bound: frame 0's registration (landmarks + "
                                       "silhouettes) leaves ~3 mm mean (3.0 measured, mostly tangential) that the "
                                       "per-frame refinement keeps; strict, so the day it passes the mark must go")
def test_absolute_error_meets_the_issue_bound(tracked):
    V, G, tr = tracked["V"], tracked["G"], tracked["tr"]
    err = np.linalg.norm(V[:, tr] - G[:, tr], axis=2)
    assert err.mean() <= 0.3 and np.percentile(err, 95) <= 1.0


# ---------------------------------------------------------------- cache, resume, gt


def _run_events(raws: dict, store: Store, ov: dict) -> tuple:
    """The track run's artifact and its chunk_done / cache_hit events for the track node."""
    from capture_pipeline.engine.standalone import run_standalone

    view, runner = run_standalone("track", raws, store=store, overrides=ov)
    evs = [e for e in runner.events.events if e.get("node", "").endswith("/track")]
    return view, evs


@pytest.mark.slow
def test_rerun_is_a_cache_hit_and_gt_is_never_read(tracked, capture, store, tmp_path):
    """The same inputs again: the same artifact with nothing computed.  The capture and rig
    copied where no gt/ exists beside them, tracked into a fresh store (so it computes):
    the same id (the tracker cannot have read gt/)."""
    again, evs = _run_events(_raws(capture), store, OV)
    assert again.id == tracked["view"].id
    assert [e["event"] for e in evs] == ["cache_hit"]
    bare = tmp_path / "bare"
    (bare / "rig").mkdir(parents=True)
    shutil.copytree(capture / "capture", bare / "capture", copy_function=os.link)
    shutil.copy(capture / "gt" / "rig.json", bare / "rig" / "rig.json")
    assert not (bare / "gt").exists()
    view, evs = _run_events({"capture": bare / "capture", "rig_dir": bare / "rig" / "rig.json"},
                            Store(str(tmp_path / "fresh")), OV)
    assert [e for e in evs if e["event"] == "chunk_done" and not e.get("cached")], "nothing was computed"
    assert view.id == tracked["view"].id


@pytest.mark.slow
def test_a_lost_last_chunk_is_recomputed_from_the_carried_state(tracked, capture, store):
    """The last chunk's action entry and the stage's deleted (a run killed after chunk 1):
    the rerun takes chunk 1 from the cache, recomputes chunk 2 from chunk 1's state, and
    the artifact is the same bytes."""
    view = tracked["view"]
    chunks = view.manifest["provenance"]["chunks"]
    for k, aid in list(store.actions()):
        if aid in (chunks[-1], view.id):
            store.backend.delete(f"actions/{k[:2]}/{k[2:]}")
    again, evs = _run_events(_raws(capture), store, OV)
    done = [(e["chunk"], bool(e.get("cached"))) for e in evs if e["event"] == "chunk_done"]
    assert done == [([0, 2], True), ([2, 4], False)], done
    assert again.id == view.id


# ---------------------------------------------------------------- bad input


def test_template_without_blink_deltas_is_an_input_error(capture, bad_store, tmp_path):
    """A template package whose template.json lists no blink member (the blendshapes the
    blink initialisation drives): one line naming the folder and the member; nothing stored."""
    from capture_pipeline.exchange.template import TEMPLATE_JSON, default_template, write_template

    folder = write_template(default_template(), tmp_path / "tpl")
    doc = json.loads((folder / TEMPLATE_JSON).read_text())
    del doc["members"]["blink"]
    (folder / TEMPLATE_JSON).write_text(json.dumps(doc))
    st = bad_store
    with pytest.raises(InputError, match=r"^template .*tpl: member 'blink': missing from template.json"):
        run_stage("track", _raws(capture, template=folder), st, OV)
    assert st.get_ref("subject/adhoc/track") is None


def test_rig_lacking_capture_cameras_is_an_input_error(capture, bad_store, tmp_path):
    doc = json.loads((capture / "gt" / "rig.json").read_text())
    keep = sorted(doc["cameras"])[:2]
    doc["cameras"] = {k: doc["cameras"][k] for k in keep}
    (tmp_path / "rig.json").write_text(json.dumps(doc))
    st = bad_store
    with pytest.raises(InputError, match=rf"^rig: has 2 of the capture's cameras \({keep[0]}, {keep[1]}\); "
                                         r"tracking needs at least 3; the rig lacks "):
        run_stage("track", {"capture": capture / "capture", "rig_dir": tmp_path / "rig.json"}, st, OV)
    assert st.get_ref("subject/adhoc/track") is None


@pytest.mark.slow
def test_a_frame_that_diverges_stops_the_run_naming_it(capture, tmp_path):
    """Frame 2's views replaced by noise: the fit cannot match it, its residual jumps, the
    run stops with TrackDivergence naming frame 2, and nothing of the track is stored."""
    from stages.track import TrackDivergence

    bad = tmp_path / "capture"
    shutil.copytree(capture / "capture", bad, copy_function=os.link)
    rng = np.random.default_rng(0)
    import cv2

    for cam in sorted((bad / "cameras").iterdir()):
        p = cam / "000002.png"
        img = cv2.imread(str(p))
        p.unlink()
        cv2.imwrite(str(p), rng.integers(0, 256, img.shape, dtype=np.uint8))
    st = Store(str(tmp_path / "store"))
    ov = {"track": {"frames": [0, 3], "divergence_min_frames": 1, "reference_rounds": 0,
                    "silhouette_iterations": 0}}
    with pytest.raises(TrackDivergence, match=r"^track: frame 2 diverged: photometric residual .* is [\d.]+x the "
                                              r"median .* of frames 0..1"):
        run_stage("track", {"capture": bad, "rig_dir": capture / "gt" / "rig.json"}, st, ov)
    assert st.get_ref("subject/adhoc/track") is None


@pytest.mark.slow
def test_gt_report_measures_the_error_against_the_simulator(tracked, capture):
    """The QA's ground-truth section (raw ``gt_tracking``, the simulator's tracking.npz):
    its mean and 95th percentile are the errors computed here, and it draws the error per
    frame and on the template; a tracking.npz of other frames is one line naming it."""
    from capture_pipeline.engine.stage import Result
    from capture_pipeline.engine.testing import DirFolder
    from capture_pipeline.exchange.template import default_template
    from stages.track.qa import gt_report

    V, G, tr = tracked["V"], tracked["G"], tracked["tr"]
    res = Result(schema="mesh_sequence")
    gt_report(res, DirFolder(capture / "gt" / "tracking.npz"), V, default_template(), *FRAMES)
    err = np.linalg.norm(V[:, tr] - G[:, tr], axis=2)
    assert res.metrics["gt_mean_mm"].value == pytest.approx(err.mean(), rel=1e-9)
    assert res.metrics["gt_p95_mm"].value == pytest.approx(np.percentile(err, 95), rel=1e-9)
    assert res.metrics["gt_mean_mm"].ok is False          # issue 12's 0.3 mm: not met yet (see the xfail)
    assert {"gt_error", "gt_error_map"} <= set(res.figures)
    with pytest.raises(InputError, match=r"tracking.npz: vertices of frames 0..3 have shape \(4, \d+, 3\), the "
                                         r"tracked sequence \(3, "):
        gt_report(Result(schema="mesh_sequence"), DirFolder(capture / "gt" / "tracking.npz"), V[:3],
                  default_template(), 0, 4)
