"""The per-frame model prior of the track stage (stages.track.run.model_prediction): frame A's
mesh moved by the template's expressions and a rigid motion fitted to the frame's start."""

from __future__ import annotations

import numpy as np

from capture_pipeline.exchange.template import default_template
from capture_pipeline.geometry.rotation import rotmat
from stages.track import run


def _state(rest: np.ndarray, e_a: np.ndarray) -> run.State:
    z = np.zeros((1, 2))
    return run.State(rest, 0, rest, z, np.zeros(0), rest, z, np.zeros(2), np.zeros((2, 1, 3)),
                     np.zeros((1, 2, 1, 3)), np.zeros((1, 2, 1, 3)), e_a)


def _setup(seed: int):
    tpl = default_template()
    rng = np.random.default_rng(seed)
    E = len(tpl.expression_deltas)
    e_a = np.zeros(E)
    e_a[rng.choice(E, 5, replace=False)] = rng.uniform(0.1, 0.5, 5)
    rest = tpl.vertices.astype(np.float64) + np.tensordot(e_a, tpl.expression_deltas, 1)
    tracked = np.asarray(tpl.tracked_mask, bool)
    stable = tracked & np.isin(tpl.regions, [tpl.region_names.index(n) for n in run.STABLE_REGIONS
                                             if n in tpl.region_names])
    model = run.ExpressionModel.of(tpl, tracked)
    R = rotmat(np.radians(7.0) * np.array([0.6, 0.8, 0.0]))
    t = np.array([3.0, -12.0, 5.0])
    return tpl, rng, e_a, rest, tracked, stable, model, R, t


def test_model_prediction_of_a_rigid_motion_is_exact():
    """A start that is frame A's mesh rotated 7 deg and moved 12 mm (no expression change)
    is reproduced to 1e-6 mm."""
    tpl, _, e_a, rest, tracked, stable, model, R, t = _setup(4)
    start = rest @ R.T + t
    P = run.model_prediction(start, _state(rest, e_a), model, tracked, stable)
    assert np.abs(P - start)[tracked].max() <= 1e-6, np.abs(P - start)[tracked].max()


def test_model_prediction_follows_a_posed_expression_change():
    """Four mouth and jaw weights changed (up to 0.8) and the head posed: the prediction is
    within a tenth of the change's largest displacement everywhere on the tracked surface
    (the stable regions the pose is fitted to move a little with the mouth, so the
    pose, and with it the prediction, a little off; measured 0.019 mm of a 6.4 mm change)."""
    tpl, rng, e_a, rest, tracked, stable, model, R, t = _setup(4)
    e = e_a.copy()
    speech = [i for i, n in enumerate(tpl.expression_names) if n.startswith(("jaw", "mouth"))]
    e[rng.choice(speech, 4, replace=False)] = rng.uniform(0.0, 0.8, 4)
    change = np.tensordot(e - e_a, tpl.expression_deltas, 1)
    start = (rest + change) @ R.T + t
    P = run.model_prediction(start, _state(rest, e_a), model, tracked, stable)
    big = np.linalg.norm(change[tracked], axis=1).max()
    err = np.linalg.norm((P - start)[tracked], axis=1).max()
    print(f"largest change {big:.2f} mm, prediction error {err:.3f} mm")
    assert big > 3.0 and err <= 0.1 * big, (big, err)
