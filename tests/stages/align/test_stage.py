"""Align stage against the simulator's ground truth.

Ground-truth sequence (no rendering: the simulator's head model itself): a subject of
the simulator (seed 3: identity, the shape offset outside the blendshape span), speech
driving the jaw and mouth (``fixtures.performance`` on the bundled speech recording, 180
frames = 3 s at 60 fps), blinks, soft tissue (``fixtures.deform``, driven by the speech and
the head's accelerations), and head motion of the issue's size: each rotation axis a smooth
sway reaching +-15 deg, each translation axis +-20 mm.  World vertices are
``R (shape + soft) + t`` as in the renderer.

Pose error: the stage's head pose ``H_f`` (canonical -> world) composed with the truth
``G_f`` (head frame -> world) gives ``E_f = H_f^-1 G_f``, head frame -> canonical, which
must be one constant ``C`` for the whole sequence: the placement of this subject's head in
the template's frame (its shape is not the template's, so ``C`` is not the identity; it is
reported).  The error of frame ``f`` is ``C^-1 E_f`` (rotation angle, translation length)
with ``C`` the mean over frames.

Jaw correlation (issue 13's |r| < 0.2): on takes designed for it (``takes``: 3 subjects x 3
takes of 8 s with head motion drawn independently of the speech, plus one still take each),
with the chance level derived from the signals' autocorrelations (docs/align.md).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from capture_pipeline.engine.stage import Inputs
from capture_pipeline.engine.testing import run_stage
from capture_pipeline.errors import InputError
from capture_pipeline.store import Store
from tests.conftest import ROOT, store_snapshot

FPS = 60
F = 180
ROT_DEG, TRANS_MM = 15.0, 20.0
#: The issue's bounds (from ground-truth meshes): mean pose error, and its correlation
#: with the jaw-open weight.
POSE_DEG, POSE_MM, JAW_R = 0.05, 0.1, 0.2


def _sequence(seed: int = 3):
    from fixtures.assets import speech_wav
    from fixtures.deform import soft_tissue
    from fixtures.head import make_head
    from fixtures.performance import _smooth_random, make_performance
    from fixtures.synth import AUDIO_SR, load_speech

    rng = lambda k: np.random.default_rng([seed, k])  # noqa: E731
    head = make_head(rng(1))
    wav = load_speech(speech_wav(), int(np.ceil(F * AUDIO_SR / FPS)), rng(5))
    perf = make_performance(head.expression_names, wav.mean(1), AUDIO_SR, F, FPS, rng(4), blink_interval_s=1.0)
    mr = rng(9)
    ang = np.stack([_smooth_random(mr, F, FPS, (1.5, 4.0)) for _ in range(3)], 1)
    ang *= np.radians(ROT_DEG) / np.abs(ang).max(axis=0)
    trans = np.stack([_smooth_random(mr, F, FPS, (1.5, 4.0)) for _ in range(3)], 1)
    trans *= TRANS_MM / np.abs(trans).max(axis=0)
    perf = dataclasses.replace(perf, head_R=Rotation.from_rotvec(ang).as_matrix(), head_t=trans)
    soft = soft_tissue(head, perf, FPS, rng(7))
    canon = np.stack([head.shape(perf.weights[f], extra=soft[f]) for f in range(F)])
    world = np.einsum("fij,fvj->fvi", perf.head_R, canon.astype(np.float64)) + perf.head_t[:, None]
    jaw = perf.weights[:, head.expr_index("jawOpen")]
    return head, perf, canon, world.astype(np.float32), jaw


class _Meshes:
    """A ``mesh_sequence`` artifact view over arrays (what import_meshes would store)."""

    def __init__(self, head, vertices: np.ndarray, chunk: int = 60, first_frame: int = 0):
        self.attrs = {"n_frames": len(vertices), "n_vertices": head.n_vertices, "chunk_frames": chunk,
                      "first_frame": first_frame}
        self._a = {"faces.npy": head.faces, "uvs.npy": head.uvs, "face_uvs.npy": head.face_uvs}
        for s in range(0, len(vertices), chunk):
            self._a[f"vertices/{s:06d}.npy"] = vertices[s:s + chunk]

    def array(self, name: str) -> np.ndarray:
        return self._a[name]


class _Result:
    """A stage Result read back like an artifact view."""

    def __init__(self, res):
        import io

        self.res = res
        self.attrs = res.attrs
        self._io = io

    def array(self, name: str) -> np.ndarray:
        return np.load(self._io.BytesIO(self.res._members[name]["data"]))


@pytest.fixture(scope="module")
def gt():
    from stages.align import Config
    from stages.align.run import run

    head, perf, canon, world, jaw = _sequence()
    # a sequence that starts at capture frame 5 (a track run on --frames 5:...)
    ins = Inputs({"meshes": _Meshes(head, world, first_frame=5), "template": None})
    return head, perf, canon, world, jaw, _Result(run(ins, Config()))


def _pose_errors(perf, out) -> tuple[np.ndarray, np.ndarray, Rotation, np.ndarray]:
    Rh, th = out.array("pose/R.npy"), out.array("pose/t.npy")
    RE = np.einsum("fji,fjk->fik", Rh, perf.head_R)                  # R_h^T G_R
    tE = np.einsum("fji,fj->fi", Rh, perf.head_t - th)                # R_h^T (G_t - t_h)
    C = Rotation.from_matrix(RE).mean()
    Ct = tE.mean(axis=0)
    ang = np.degrees((C.inv() * Rotation.from_matrix(RE)).magnitude())
    dt = np.linalg.norm(tE - Ct, axis=1)
    return ang, dt, C, Ct


def test_pose_from_ground_truth_meshes(gt):
    """From ground-truth meshes with +-15 deg, +-20 mm head motion and speech: mean pose
    error <= 0.05 deg and <= 0.1 mm (measured 0.0003 deg, 0.0007 mm), and the part of it
    that the jaw explains (least-squares slope of each signed error component on the
    jaw-open weight x the jaw's range) <= a tenth of those bounds: an opening jaw does
    not tilt or shift the head."""
    head, perf, _, _, jaw, out = gt
    moved = np.degrees(Rotation.from_matrix(perf.head_R).magnitude())
    assert moved.max() > 14 and np.ptp(perf.head_t, axis=0).min() > 30 and jaw.max() > 0.3
    ang, dt, C, Ct = _pose_errors(perf, out)
    print(f"subject placement C: {np.degrees(C.magnitude()):.3f} deg, {np.linalg.norm(Ct):.3f} mm; "
          f"pose error mean {ang.mean():.5f} deg (max {ang.max():.5f}), {dt.mean():.5f} mm (max {dt.max():.5f})")
    assert ang.mean() <= POSE_DEG and dt.mean() <= POSE_MM
    rot, tr = _signed_errors(perf, out)
    span = np.ptp(jaw)
    for name, e, bound in (("rotation (deg)", rot, POSE_DEG), ("translation (mm)", tr, POSE_MM)):
        slope = np.polyfit(jaw, e, 1)[0] * span
        print(f"jaw-explained {name}: {np.round(slope, 6)}")
        assert np.abs(slope).max() <= 0.1 * bound


def _signed_errors(perf, out) -> tuple[np.ndarray, np.ndarray]:
    """Per frame the error ``C^-1 E_f`` as a rotation vector (deg) and a translation (mm)."""
    Rh, th = out.array("pose/R.npy"), out.array("pose/t.npy")
    RE = Rotation.from_matrix(np.einsum("fji,fjk->fik", Rh, perf.head_R))
    tE = np.einsum("fji,fj->fi", Rh, perf.head_t - th)
    C = RE.mean()
    return np.degrees((C.inv() * RE).as_rotvec()), C.inv().apply(tE - tE.mean(axis=0))


def test_aligned_meshes_against_ground_truth_canonical(gt):
    """The aligned meshes against the truth's head-frame meshes (placed by ``C``): mean
    vertex error over the tracked surface <= the input's own error (0: ground truth) +
    0.05 mm, every frame; the topology, frame count and first capture frame are the input's."""
    head, perf, canon, _, _, out = gt
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    ms = MeshSequence(out)
    assert ms.n_frames == F and np.array_equal(ms.faces, head.faces.astype(np.int64))
    assert ms.first_frame == 5
    _, _, C, Ct = _pose_errors(perf, out)
    m = head.tracked_mask
    err = np.array([np.linalg.norm(ms.vertices(f)[m] - (C.apply(canon[f][m]) + Ct), axis=1).mean()
                    for f in range(F)])
    print(f"aligned vs truth: mean {err.mean():.4f} mm, worst frame {err.max():.4f} mm")
    assert err.max() <= 0.05


def test_pose_kept_as_data_and_residuals(gt):
    """The head pose per frame (world = s R canonical + t) reproduces the input meshes
    from the aligned ones; the stable weights come from the template's deltas (scalp and
    back of the head ~1, lips and jaw 0); residuals are small and no frame is flagged."""
    from capture_pipeline.exchange.template import default_template

    head, _, _, world, _, out = gt
    R, t, s = out.array("pose/R.npy"), out.array("pose/t.npy"), out.array("pose/scale.npy")
    assert R.shape == (F, 3, 3) and t.shape == (F, 3) and np.all(s == 1.0)
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    ms = MeshSequence(out)
    back = np.einsum("ij,vj->vi", R[100], ms.vertices(100).astype(np.float64)) + t[100]
    assert np.abs(back - world[100]).max() < 1e-3
    w = out.array("stable_weights.npy")
    tpl = default_template()
    assert w[tpl.region_mask("lips")].max() == 0 and np.percentile(w[tpl.region_mask("scalp_neck")], 75) > 0.9
    assert (w > 0).sum() > 1000
    res = out.array("residual.npy")
    print(f"residual median {np.median(res):.4f} mm, max {res.max():.4f} mm")
    assert res.max() < 0.5
    assert out.res.metrics["residual_max_mm"].ok is True
    for fig in ("pose", "residual", "stable_weights"):
        assert fig in out.res.figures


def test_robust_weights_keep_the_head_still_when_the_jaw_opens():
    """One head, no head motion, jaw from closed to wide open with mouth shapes, the neck
    kept in the stable region and a deliberately wide stable sigma (3 mm, so jaw-moved
    vertices enter it): with Huber IRLS the head pose moves < 0.02 deg; a plain weighted
    least-squares fit (0 iterations) tilts it more."""
    from capture_pipeline.exchange.template import default_template
    from fixtures.head import make_head
    from stages.align import Config
    from stages.align.fit import stable_weights
    from stages.align.run import fit_sequence

    head = make_head(np.random.default_rng([2, 1]))
    n = 30
    W = np.zeros((n, len(head.expression_names)), np.float32)
    W[:, head.expr_index("jawOpen")] = np.linspace(0, 1, n)
    W[:, head.expr_index("mouthFunnel")] = np.linspace(0, 0.5, n)
    V = np.stack([head.shape(W[f]) for f in range(n)])
    tpl = default_template()
    angles = {}
    for it in (0, 20):
        cfg = Config(stable_sigma_mm=3.0, below_chin=True, iterations=it)
        w0 = stable_weights(tpl, cfg.stable_sigma_mm, cfg.below_chin)
        fit = fit_sequence(lambda f: V[f], tpl.vertices, w0, cfg, n)
        rel = Rotation.from_matrix(fit["R"]) * Rotation.from_matrix(fit["R"][0]).inv()
        angles[it] = float(np.degrees(rel.magnitude()).max())
    print(f"head tilt from closed to open jaw: plain LSQ {angles[0]:.4f} deg, Huber IRLS {angles[20]:.4f} deg")
    assert angles[20] < 0.02 and angles[20] < angles[0]


# ------------------------------------------- the jaw, decorrelated from the head motion by design

#: Takes of the jaw-correlation design: per subject (seeds 10, 11, 12) three takes with head
#: motion and one with the head still, each the bundled 8 s recording from its own start
#: (looped), simulated at 60 fps and given to the stage at 10 fps (every 6th frame: the
#: effective sample count of these signals is the same as at 20 fps, measured).
SUBJECTS, MOVING_TAKES, TAKE_S, STEP = 3, 3, 8.0, 6


class _Take:
    """One simulated take streamed frame by frame (memory: the soft tissue's 8 spatial modes,
    not ``(F, V, 3)``): speech from ``offset_s`` into the recording, blinks, soft tissue, and
    head motion drawn from its own stream (``moving``: each axis a smooth sway reaching +-15
    deg / +-20 mm, independent of the speech by construction) or none."""

    def __init__(self, head, surface, speech: np.ndarray, seed: int, offset_s: float, moving: bool,
                 seconds: float = TAKE_S):
        from fixtures.deform import SOFT_TISSUE_MM, soft_tissue_modes, soft_tissue_signals
        from fixtures.performance import _smooth_random, make_performance
        from fixtures.synth import AUDIO_SR

        rng = lambda k: np.random.default_rng([seed, k])  # noqa: E731
        n = int(seconds * FPS)
        a, m = int(offset_s * AUDIO_SR), int(np.ceil(n * AUDIO_SR / FPS))
        wav = speech[(a + np.arange(m)) % len(speech)]
        perf = make_performance(head.expression_names, wav, AUDIO_SR, n, FPS, rng(4), blink_interval_s=1.0)
        ang, trans = np.zeros((n, 3)), np.zeros((n, 3))
        if moving:
            mr = rng(9)
            ang = np.stack([_smooth_random(mr, n, FPS, (1.5, 4.0)) for _ in range(3)], 1)
            ang *= np.radians(ROT_DEG) / np.abs(ang).max(axis=0)
            trans = np.stack([_smooth_random(mr, n, FPS, (1.5, 4.0)) for _ in range(3)], 1)
            trans *= TRANS_MM / np.abs(trans).max(axis=0)
        self.perf = dataclasses.replace(perf, head_R=Rotation.from_rotvec(ang).as_matrix(), head_t=trans)
        self.head, self.moving, self.max_mm = head, moving, SOFT_TISSUE_MM
        sig, _ = soft_tissue_signals(head, self.perf, FPS)
        self.sig = (sig * SOFT_TISSUE_MM).astype(np.float32)
        self.modes = soft_tissue_modes(head, rng(7), surface).astype(np.float32)
        self.jaw = self.perf.weights[:, head.expr_index("jawOpen")].astype(np.float64)
        self.seed = seed

    def soft(self, f: int) -> np.ndarray:
        """Frame ``f`` of :func:`fixtures.deform.soft_tissue` (its per-frame saturation)."""
        from fixtures.deform import saturate_frames

        d = np.tensordot(self.sig[f], self.modes, axes=1)
        return saturate_frames(d[None], self.head.tracked_mask, self.max_mm)[0]

    def world(self, f: int) -> np.ndarray:
        v = self.head.shape(self.perf.weights[f], extra=self.soft(f)).astype(np.float64)
        return (v @ self.perf.head_R[f].T + self.perf.head_t[f]).astype(np.float32)


def _speech() -> np.ndarray:
    from fixtures.assets import speech_wav
    from fixtures.synth import AUDIO_SR, load_speech

    return load_speech(speech_wav(), int(TAKE_S * AUDIO_SR), np.random.default_rng(0)).mean(1)


@pytest.fixture(scope="module")
def takes():
    """Per take: ``moving``, ``jaw`` (n,), the signed pose error ``rot`` (n, 3) deg and
    ``trans`` (n, 3) mm (``C^-1 E_f``, ``C`` the subject's mean over all its frames) on the
    frames the stage saw.  One stage fit per subject over all its takes' frames (the stage
    fits every frame on its own against the subject's reference; the order does not matter)."""
    from capture_pipeline.exchange.template import default_template
    from fixtures.deform import Surface
    from fixtures.head import make_head
    from stages.align import Config
    from stages.align.fit import stable_weights
    from stages.align.run import fit_sequence, placement_weights

    tpl, cfg, speech = default_template(), Config(), _speech()
    w0 = stable_weights(tpl, cfg.stable_sigma_mm, cfg.below_chin)
    frames = np.arange(0, int(TAKE_S * FPS), STEP)
    out = []
    for s in range(SUBJECTS):
        head = make_head(np.random.default_rng([10 + s, 1]))
        surface = Surface(head)
        tk = [_Take(head, surface, speech, 1000 * s + k, (2.9 * k + 1.3 * s) % TAKE_S, k < MOVING_TAKES)
              for k in range(MOVING_TAKES + 1)]
        idx = [(k, f) for k in range(len(tk)) for f in frames]
        fit = fit_sequence(lambda i: tk[idx[i][0]].world(idx[i][1]), tpl.vertices, w0, cfg, len(idx),
                           w_place=placement_weights(tpl))
        Rh = np.transpose(fit["R"], (0, 2, 1))                      # the stage's pose, canonical -> world
        th = -np.einsum("fij,fj->fi", Rh, fit["t"])
        G_R = np.concatenate([t.perf.head_R[frames] for t in tk])
        G_t = np.concatenate([t.perf.head_t[frames] for t in tk])
        RE = Rotation.from_matrix(np.einsum("fji,fjk->fik", Rh, G_R))
        tE = np.einsum("fji,fj->fi", Rh, G_t - th)
        C = RE.mean()
        rot = np.degrees((C.inv() * RE).as_rotvec())
        trans = C.inv().apply(tE - tE.mean(axis=0))
        for k, t in enumerate(tk):
            sl = slice(k * len(frames), (k + 1) * len(frames))
            out.append({"subject": 10 + s, "moving": t.moving, "jaw": t.jaw[frames], "rot": rot[sl],
                        "trans": trans[sl]})
    return out


def _chance_sd(x: np.ndarray, y: np.ndarray) -> float:
    """Standard deviation of Pearson's r between two *independent* stationary series of these
    autocorrelations (Bartlett, "Some aspects of the time-correlation problem in regard to
    tests of significance", J. R. Statist. Soc. 98(3), 1935):
    ``var r ~ (1/N) sum_|k|<L (1 - |k|/N) rho_x(k) rho_y(k)``, the sample autocorrelations
    summed to lag ``L = N/4``; ``1 / var`` is the effective number of independent samples."""
    N, L = len(x), len(x) // 4

    def acf(z):
        z = z - z.mean()
        return np.array([(z[:N - k] * z[k:]).sum() for k in range(L + 1)]) / (z * z).sum()

    k = np.arange(1, L + 1)
    a = acf(x) * acf(y)
    return float(np.sqrt((a[0] + 2 * ((1 - k / N) * a[1:]).sum()) / N))


def _signals(t: dict) -> dict[str, np.ndarray]:
    """The issue's measures (angle, translation length) and the six signed components."""
    out = {"angle": np.linalg.norm(t["rot"], axis=1), "translation": np.linalg.norm(t["trans"], axis=1)}
    out.update({f"r{a}": t["rot"][:, i] for i, a in enumerate("xyz")})
    out.update({f"t{a}": t["trans"][:, i] for i, a in enumerate("xyz")})
    return out


def _pooled(sel: list[dict]) -> dict[str, tuple]:
    """Per measure: per-take r and chance sd, the pooled r (frame-weighted mean of the takes'
    r) with its chance sd ``sqrt(sum N^2 var) / sum N``, and the pooled least-squares slope
    on the jaw-open weight (per unit of jawOpen; each take's means removed)."""
    res = {}
    for name in _signals(sel[0]):
        e = [_signals(t)[name] for t in sel]
        j = [t["jaw"] for t in sel]
        n = np.array([len(x) for x in e], np.float64)
        r = np.array([np.corrcoef(a, b)[0, 1] for a, b in zip(e, j)])
        sd = np.array([_chance_sd(a, b) for a, b in zip(e, j)])
        E = np.concatenate([a - a.mean() for a in e])
        J = np.concatenate([b - b.mean() for b in j])
        res[name] = (r, sd, float((n * r).sum() / n.sum()), float(np.sqrt((n ** 2 * sd ** 2).sum()) / n.sum()),
                     float((E * J).sum() / (J * J).sum()))
    return res


def _print(title: str, res: dict, span: float) -> None:
    print(title)
    for name, (r, sd, rp, sdp, slope) in res.items():
        unit = "deg" if name.startswith(("a", "r")) else "mm"
        print(f"  {name:11s} r per take {np.array2string(r, precision=2, sign='+')} (chance sd "
              f"{sd.min():.2f}-{sd.max():.2f}); pooled r {rp:+.3f}, chance sd {sdp:.3f}; slope "
              f"{slope:+.1e} {unit} per unit jawOpen, x jaw range {slope * span:+.1e} {unit}")


def test_pose_error_uncorrelated_with_jaw_over_independent_takes(takes):
    """Issue 13's |corr(pose error, jawOpen)| < 0.2, on a design where it means something:
    9 takes (3 subjects x 3, 72 s) whose head motion (+-15 deg, +-20 mm) is drawn
    independently of the speech, so the head-driven soft tissue that dominates the error
    (docs/align.md) can only correlate with the jaw by chance, and that chance is derived:
    the pooled r's chance standard deviation (Bartlett's formula from the signals' own
    autocorrelations) must be <= 0.2 / 3, so |r| >= 0.2 would be a 3-sigma effect, not a
    take's luck (one 3 s take: chance sd 0.2-0.3), and the derived per-take chance level must
    agree within 25 % with the spread of r over truly independent pairs (each take's error
    against the other takes' jaw tracks).  Checked: the pose error's angle and
    translation length have pooled |r| < 0.2; and for every signed component the part the
    jaw explains (pooled slope x the jaw's range) is <= a tenth of the issue's bound."""
    sel = [t for t in takes if t["moving"]]
    span = float(np.ptp(np.concatenate([t["jaw"] for t in sel])))
    assert len(sel) == SUBJECTS * MOVING_TAKES and span > 0.4
    res = _pooled(sel)
    _print(f"head moving, {len(sel)} takes ({len(sel) * TAKE_S:.0f} s), jaw range {span:.2f}:", res, span)
    for name in ("angle", "translation"):
        _, sd, rp, sdp, _ = res[name]
        # the derived chance level against an empirical one: each take's error paired with the
        # other takes' jaw tracks (other speech, so truly independent pairs), 72 pairs
        null = np.array([np.corrcoef(_signals(a)[name], b["jaw"])[0, 1]
                         for a in sel for b in sel if b is not a])
        print(f"  {name}: chance sd per take, Bartlett mean {sd.mean():.3f}, empirical null {null.std():.3f}")
        assert 0.75 <= null.std() / sd.mean() <= 1.25
        assert sdp <= JAW_R / 3, (name, sdp)
        assert abs(rp) < JAW_R, (name, rp)
    for name, (_, _, _, _, slope) in res.items():
        if name not in ("angle", "translation"):
            assert abs(slope) * span <= 0.1 * (POSE_DEG if name[0] == "r" else POSE_MM), (name, slope)


def test_pose_error_caused_by_the_face_alone(takes):
    """Speech, blinks and soft tissue with the head held still (one take per subject): the
    stage's pose error is then caused by the face alone.  It must stay within a tenth of the
    issue's bounds in every frame (0.005 deg, 0.01 mm), and the part the jaw explains (pooled
    slope x the jaw's range, signed components) within a hundredth: the budget left for the
    tracker's own error is the issue's, not eaten by the expressions."""
    sel = [t for t in takes if not t["moving"]]
    span = float(np.ptp(np.concatenate([t["jaw"] for t in sel])))
    assert len(sel) == SUBJECTS and span > 0.4
    ang = np.concatenate([_signals(t)["angle"] for t in sel])
    dt = np.concatenate([_signals(t)["translation"] for t in sel])
    print(f"head still: pose error mean {ang.mean():.6f} deg (max {ang.max():.6f}), {dt.mean():.6f} mm "
          f"(max {dt.max():.6f})")
    res = _pooled(sel)
    _print(f"head still, {len(sel)} takes, jaw range {span:.2f}:", res, span)
    assert ang.max() <= 0.1 * POSE_DEG and dt.max() <= 0.1 * POSE_MM
    for name, (_, _, _, _, slope) in res.items():
        if name not in ("angle", "translation"):
            assert abs(slope) * span <= 0.01 * (POSE_DEG if name[0] == "r" else POSE_MM), (name, slope)


def test_streamed_takes_are_the_simulators_soft_tissue():
    """The streamed soft tissue of a take is :func:`fixtures.deform.soft_tissue`'s (same
    modes, same per-frame saturation) to float32 rounding, so the takes above are the
    simulator's ground truth."""
    from fixtures.deform import Surface, soft_tissue
    from fixtures.head import make_head

    head = make_head(np.random.default_rng([10, 1]))
    surface = Surface(head)
    tk = _Take(head, surface, _speech(), 0, 0.0, True, seconds=1.0)
    ref = soft_tissue(head, tk.perf, FPS, np.random.default_rng([0, 7]), surface=surface)
    fr = range(0, len(ref), 5)
    assert np.abs(ref).max() > 0.3
    assert max(np.abs(tk.soft(f) - ref[f]).max() for f in fr) < 1e-6


# ---------------------------------------------------------------- through the store

def _capture():
    from fixtures.assets import speech_wav
    from fixtures.cache import cached_synth

    return cached_synth(frames=3, scale=0.125, cameras=12, seed=0, texture_size=512, audio=speech_wav())


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    root = _capture()
    store = Store(str(tmp_path_factory.mktemp("align") / "store"))
    return root, store, run_stage("align", {"meshes": root / "gt" / "meshes"}, store)


def test_stage_on_a_capture_and_cache_hit(stored):
    """import_meshes -> align on the texture tests' capture (3 frames of its ground-truth
    meshes): a mesh_sequence of the same topology with the pose, residuals and figures;
    the rerun is a cache hit with nothing new stored."""
    from capture_pipeline.schemas.mesh_sequence import MeshSequence

    root, store, view = stored
    ms = MeshSequence(view)
    assert view.schema == "mesh_sequence" and ms.n_frames == 3 and view.attrs["frame"] == "canonical"
    g = np.load(root / "gt" / "tracking.npz")
    R = view.array("pose/R.npy")
    rel = Rotation.from_matrix(np.einsum("fji,fjk->fik", R, g["head_R"]))
    spread = np.degrees((rel.mean().inv() * rel).magnitude())
    assert spread.max() < 0.05, spread
    for fig in ("pose", "residual", "stable_weights"):
        assert f"qa/figures/{fig}.png" in view.members()
    before = store_snapshot(Path(store.backend.root))
    again = run_stage("align", {"meshes": root / "gt" / "meshes"}, store)
    assert again.id == view.id and store_snapshot(Path(store.backend.root)) == before


def test_meshes_of_another_topology(stored):
    """Meshes with fewer vertices than the template: one line naming both counts."""
    from capture_pipeline.exchange.template import default_template
    from capture_pipeline.schemas.mesh_sequence import MeshSequence
    from stages.align.run import check_topology

    _, store, _ = stored
    tpl = default_template()
    small = dataclasses.replace(tpl, vertices=tpl.vertices[:-10])
    ms = MeshSequence(store.view(store.get_ref("subject/adhoc/import_meshes")))
    with pytest.raises(InputError, match=rf"^meshes: {tpl.n_vertices} vertices per frame, template 'ict' has "
                                         rf"{tpl.n_vertices - 10}: the meshes must be in the template's topology$"):
        check_topology(small, ms)
    flipped = dataclasses.replace(tpl, faces=tpl.faces[:, ::-1].copy())
    with pytest.raises(InputError, match=r"^meshes: faces \(34332, 3\) differ from template 'ict''s"):
        check_topology(flipped, ms)


def test_template_missing_a_file(stored, tmp_path):
    """A template folder without its mesh: one line naming the folder, member and file;
    nothing stored for align."""
    import shutil

    from capture_pipeline.exchange.template import DEFAULT_TEMPLATE

    root, _, _ = stored
    tpl = tmp_path / "tpl"
    shutil.copytree(DEFAULT_TEMPLATE, tpl)
    (tpl / "mesh.npz").unlink()
    store = Store(str(tmp_path / "store"))
    with pytest.raises(InputError, match=rf"^template {tpl}: member 'mesh': file mesh.npz not found"):
        run_stage("align", {"meshes": root / "gt" / "meshes", "template": tpl}, store)
    assert not any(k.endswith("/align") for k in store.refs())


def test_template_uvs_outside_the_layout(stored, tmp_path):
    """A template whose UVs leave [0, 1]^2 (an unpacked second UDIM tile): one line naming
    the member, the span and the fix; nothing stored for align."""
    import shutil

    from capture_pipeline.exchange.template import DEFAULT_TEMPLATE

    root, _, _ = stored
    tpl = tmp_path / "tpl"
    shutil.copytree(DEFAULT_TEMPLATE, tpl)
    with np.load(tpl / "mesh.npz") as z:
        arrays = {k: z[k] for k in z.files}
    arrays["uvs"] = arrays["uvs"] * np.float32(2.0)
    (tpl / "mesh.npz").unlink()
    np.savez_compressed(tpl / "mesh.npz", **arrays)
    store = Store(str(tmp_path / "store"))
    with pytest.raises(InputError, match=rf"^template {tpl}: member 'mesh': 'uvs' span \[0.003748, 1.993\], "
                                         r"expected one square layout in \[0, 1\]\^2 \(multi-tile UVs: pack them"):
        run_stage("align", {"meshes": root / "gt" / "meshes", "template": tpl}, store)
    assert not any(k.endswith("/align") for k in store.refs())


@pytest.mark.slow
def test_cli(stored, tmp_path):
    """`capture-pipeline align --meshes DIR --out OUT` exits 0 (a cache hit on the stored
    run), writes the aligned vertices, the pose and the report."""
    root, store, _ = stored
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-m", "capture_pipeline.cli", "align", "--meshes", str(root / "gt" / "meshes"),
                        "--out", str(out), "--store", store.url], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    assert "cache hit" in p.stdout
    assert (out / "pose" / "R.npy").exists() and (out / "vertices" / "000000.npy").exists()
    assert (out / "report" / "index.html").exists()
