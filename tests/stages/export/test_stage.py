"""The export stage end to end: three synthetic subjects (simulator meshes -> texture ->
blend -> align) exported through `capture-pipeline export`, every format rule of the
TexTalker, VOCASET and shard packages checked on the files, the motion against the
simulator's ground truth, the audio to the sample, a cache-hit rerun, the same bytes from a
fresh store, and a too-short subject refused."""

from __future__ import annotations

import json
import os
import re
import tarfile
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

pytestmark = pytest.mark.slow

#: Small takes: 1.33 s at 60 FPS (two chunks of the texture stage's 60 frames), 4 cameras
#: at 1/16 scale; textures at the texture stage's smallest, 512, exported at 128.
SYNTH = dict(frames=80, scale=0.0625, cameras=4, texture_size=256, session=False)
SEEDS = {"sa": 11, "sb": 12, "sc": 13}
EXPORT = {"min_frames": 30, "test_b": ["sc"], "texture_size": 128, "motion_size": 256,
          "window": 20, "prev": 5, "shard_texture_size": 32, "shard_bytes": 2_000_000,
          "shard_payload": ["offsets", "textures"]}
STAGES = {"texture": {"resolution": 512, "geometry_resolution": 256}, "export": EXPORT}
N30 = 40  # 80 capture frames at 30 FPS


def _captures() -> dict[str, Path]:
    from fixtures.cache import cached_synth

    return {sid: cached_synth(**SYNTH, seed=seed) for sid, seed in SEEDS.items()}


def _workspace(root: Path, caps: dict[str, Path], stages=STAGES, store: Path | None = None) -> Path:
    from capture_pipeline.engine import workspace as wsmod

    rigs = {f"rig_{sid}": {"rig_dir": str(c / "gt" / "rig.json")} for sid, c in caps.items()}
    subjects = {sid: {"capture": str(c / "capture"), "rig": f"rig_{sid}", "meshes": str(c / "gt" / "meshes")}
                for sid, c in caps.items()}
    wsmod.init(root, rigs=rigs, subjects=subjects, stages=stages)
    text = (root / "workspace.toml").read_text().replace('executor = "process"', 'executor = "serial"')
    if store is not None:  # share a store: what it holds is a cache hit
        text = text.replace('store = "store"', f'store = "{store}"')
    (root / "workspace.toml").write_text(text)
    return root


def _cli(*args):
    """`capture-pipeline ARGS` in a subprocess (the CLI's one error handler included)."""
    import subprocess
    import sys

    from tests.conftest import ROOT

    p = subprocess.run([sys.executable, "-m", "capture_pipeline.cli", *map(str, args)], capture_output=True,
                       text=True, cwd=ROOT, timeout=3600, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    return p.returncode, p.stdout + p.stderr


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    caps = _captures()
    ws = _workspace(tmp_path_factory.mktemp("export") / "ws", caps)
    code, out = _cli("export", "--workspace", str(ws))
    assert code == 0, out
    return caps, ws, ws / "export", out


def _frames(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.is_dir() and p.name.startswith("0"))


def _obj_vertices(path: Path) -> np.ndarray:
    return np.array([[float(x) for x in ln.split()[1:4]] for ln in path.read_text().splitlines()
                     if ln.startswith("v ")])


def test_textalker_layout_follows_every_rule(exported):
    """Seen IDs in TexTalkData, Test-B in its own root; 16 kHz mono 16-bit audio as long as
    the frames (to a sample) from 000001's instant; frames 000001.. with no gaps, the same
    list in Models and Textures_512; diff.npy float32 (S, S, 3) in [0, 1] for frames 2..N
    only; 8-bit RGB PNG textures."""
    from capture_pipeline.exchange.shards import audio_bounds

    _, _, out, printed = exported
    assert str(out / "textalker") in printed
    root = out / "textalker"
    assert sorted(p.name for p in (root / "TexTalkData").iterdir()) == ["sa", "sb"]
    assert sorted(p.name for p in (root / "TexTalkData_TestB").iterdir()) == ["sc"]
    for r, sid in (("TexTalkData", "sa"), ("TexTalkData", "sb"), ("TexTalkData_TestB", "sc")):
        d = root / r / sid
        info = sf.info(str(d / "Records" / "enhanced_vocal.wav"))
        assert (info.samplerate, info.channels, info.subtype) == (16000, 1, "PCM_16")
        s0, s1 = audio_bounds(0, 2 * N30, 60, 16000)
        assert info.frames == s1 - s0
        frames = _frames(d / "Models")
        assert frames == [f"{k:06d}" for k in range(1, N30 + 1)] == _frames(d / "Textures_512")
        assert not (d / "Models" / "000001" / "diff.npy").exists()
        for f in frames[1:]:
            assert (d / "Models" / f / "diff.npy").exists() and (d / "Models" / f / "face_aligned.obj").exists()
        m = np.load(d / "Models" / frames[N30 // 2] / "diff.npy")
        assert m.dtype == np.float32 and m.shape == (256, 256, 3)
        assert 0 <= m.min() and m.max() <= 1 and (m > 0).any()
        from capture_pipeline.exchange.images import read_image

        tex = read_image(d / "Textures_512" / "000001" / "face.png")
        assert tex.dtype == np.uint8 and tex.shape == (128, 128, 3)


def test_motion_is_the_simulators_and_normalised_dataset_wide(exported):
    """Each frame's OBJ offset from 000001 is the simulator's (head frame, every second
    capture frame) within 0.3 mm RMS (align's error); gmin/gmax in stat_seq_diff_global are
    the min/max of those offsets over frames 2..N of every ID; diff.npy of a frame is the
    motion map of its OBJ offsets under them, bit for bit."""
    from capture_pipeline.exchange import textalker
    from capture_pipeline.exchange.template import default_template

    caps, _, out, _ = exported
    root = out / "textalker"
    d = np.load(root / "assets" / "stat_seq_diff_global.npy", allow_pickle=True).item()
    stat = {"gmin": [d[f"gmin_{k}"] for k in range(3)], "gmax": [d[f"gmax_{k}"] for k in range(3)]}
    surface = textalker.export_surface(default_template())
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for r, sid in (("TexTalkData", "sa"), ("TexTalkData", "sb"), ("TexTalkData_TestB", "sc")):
        d = root / r / sid / "Models"
        gt = np.load(caps[sid] / "gt" / "tracking.npz")
        local = np.einsum("fji,fvj->fvi", gt["head_R"], gt["vertices"] - gt["head_t"][:, None])[:, surface.vertex_index]
        v1 = _obj_vertices(d / "000001" / "face_aligned.obj")
        errs = []
        for k in range(2, N30 + 1):
            v = _obj_vertices(d / f"{k:06d}" / "face_aligned.obj")
            off = v - v1
            lo, hi = np.minimum(lo, off.min(0)), np.maximum(hi, off.max(0))
            true = local[2 * (k - 1)] - local[0]
            errs.append(np.sqrt(np.mean(np.sum((off - true) ** 2, axis=1))))
        assert np.median(errs) < 0.3, (sid, np.median(errs))
        k = N30 // 2
        v = _obj_vertices(d / f"{k:06d}" / "face_aligned.obj")
        expect = textalker.motion_map(v - v1, np.asarray(stat["gmin"]),
                                      np.asarray(stat["gmax"]), surface, size=256)
        got = np.load(d / f"{k:06d}" / "diff.npy")
        assert np.array_equal(got, expect)  # the OBJ's numbers read back exactly
    np.testing.assert_allclose(stat["gmin"], lo, atol=1e-4)
    np.testing.assert_allclose(stat["gmax"], hi, atol=1e-4)


def test_splits_and_assets(exported):
    """splits.json: train sa, sb (style codes 0, 1), both Test-A (ten or fewer IDs: their
    loader's rule), test_b sc; template.obj's UVs in [0, 1]^2."""
    _, _, out, _ = exported
    s = json.loads((out / "textalker" / "splits.json").read_text())
    assert s["train"] == ["sa", "sb"] and s["test_b"] == ["sc"] and s["val"] == []
    assert s["style_codes"] == {"sa": 0, "sb": 1}
    assert sorted(s["test_a"]) == ["sa", "sb"]
    vt = np.array([[float(x) for x in ln.split()[1:3]] for ln in
                   (out / "textalker" / "assets" / "template.obj").read_text().splitlines() if ln.startswith("vt ")])
    assert vt.min() >= 0 and vt.max() <= 1


def test_vocaset_package_reads_as_faceformer_reads_it(exported):
    """wav 16 kHz mono; vertices_npy (T, 3V) float32 at 60 FPS (T = the wav's seconds x 60,
    to a frame: a 30 FPS file would be half); names <subject>_sentenceNN with the subject
    before the last '_'; templates.pkl protocol <= 4 with every subject; regions in range."""
    import pickle

    _, _, out, _ = exported
    v = out / "vocaset"
    wavs = sorted((v / "wav").glob("*.wav"))
    assert wavs
    templates = pickle.load(open(v / "templates.pkl", "rb"), encoding="latin1")
    assert (v / "templates.pkl").read_bytes()[1] <= 4
    assert sorted(templates) == ["sa", "sb", "sc"]
    V = next(iter(templates.values())).shape[0]
    for w in wavs:
        assert re.fullmatch(r"s[abc]_sentence\d\d\.wav", w.name)
        subject = "_".join(w.name.replace("wav", "npy").split("_")[:-1])
        assert subject in templates and 1 <= int(w.stem[-2:]) <= 40
        info = sf.info(str(w))
        assert (info.samplerate, info.channels) == (16000, 1)
        arr = np.load(v / "vertices_npy" / w.name.replace("wav", "npy"))
        assert arr.dtype == np.float32 and arr.shape[1] == 3 * V
        assert abs(arr.shape[0] - info.frames / 16000 * 60) <= 1
        assert np.abs(arr).max() < 1.0  # metres: a head is ~0.2 m
    for name in ("lve", "fdd"):
        idx = [int(s) for s in (v / "regions" / f"{name}.txt").read_text().strip().split(", ")]
        assert idx and 0 <= min(idx) and max(idx) < V


def test_shards_read_back_through_the_dataset_and_a_loader_from_the_rules(exported):
    """Every window through capture_pipeline.dataset.WindowDataset: its audio is the slice of
    the subject's enhanced_vocal.wav for its frames, to the sample; its offsets are its OBJ
    files' offsets from 000001; the tar members have mtime 0."""
    from capture_pipeline.dataset import WindowDataset
    from capture_pipeline.exchange.audio import read_wav
    from capture_pipeline.exchange.shards import audio_bounds

    _, _, out, _ = exported
    shards = out / "shards"
    for tar in shards.rglob("*.tar"):
        with tarfile.open(tar) as tf:
            assert all(m.mtime == 0 for m in tf.getmembers())
    roots = {"sa": "TexTalkData", "sb": "TexTalkData", "sc": "TexTalkData_TestB"}
    seen = 0
    for split in sorted(p.name for p in shards.iterdir() if p.is_dir()):
        for w in WindowDataset(str(shards / split), seed=0):
            meta = w["meta"]
            sid, fps = meta["subject"], Fraction(*meta["fps"])
            d = out / "textalker" / roots[sid] / sid
            vocal, sr, _ = read_wav(d / "Records" / "enhanced_vocal.wav")
            j0, j1 = meta["frames"]
            a0, a1 = audio_bounds(j0, j1, fps, 16000)
            audio = np.asarray(w["audio"]).reshape(-1)
            assert len(audio) == a1 - a0
            np.testing.assert_allclose(audio, vocal[a0:a1, 0], atol=1 / 32767 + 1e-6)
            v1 = _obj_vertices(d / "Models" / "000001" / "face_aligned.obj")
            vk = _obj_vertices(d / "Models" / f"{j0 + 1:06d}" / "face_aligned.obj")
            np.testing.assert_allclose(np.asarray(w["offsets"])[0], vk - v1, atol=1e-4)
            seen += 1
    assert seen > 0


def test_rerun_is_a_cache_hit_and_a_recompute_gives_the_same_bytes(exported, tmp_path):
    """The second export computes nothing; the export recomputed (--force export, its chunks
    and finalize run again) gives the same artifact id, so the same bytes (tar members,
    PNG, WAV and npy encoders all fixed; the upstream stages' determinism is
    tests/stages/test_determinism.py's)."""
    from capture_pipeline.engine import workspace as wsmod
    from capture_pipeline.engine.runner import Runner

    _, ws, _, _ = exported
    r = Runner(wsmod.load(ws))
    done = {n.ref: a for n, a in r.run(until="export").items()}
    assert not [e for e in r.events.events if e["event"] == "stage_end"]
    r2 = Runner(wsmod.load(ws))
    done2 = {n.ref: a for n, a in r2.run(until="export", force=("export",)).items()}
    assert [e["node"] for e in r2.events.events if e["event"] == "stage_end"] == ["dataset/dataset/export"]
    assert done2["dataset/dataset/export"] == done["dataset/dataset/export"]


def test_a_too_short_subject_is_refused_naming_it(exported, tmp_path):
    """min_frames above the takes' 40 frames: one line naming the subject and the rule, exit
    code non-zero, no export artifact."""
    caps, ws0, _, _ = exported
    ws = _workspace(tmp_path / "short", caps, stages={**STAGES, "export": {**EXPORT, "min_frames": 301}},
                    store=ws0 / "store")
    from capture_pipeline.store import Store

    before = Store(str(ws0 / "store")).get_ref("dataset/dataset/export")
    code, out = _cli("export", "--workspace", str(ws))
    assert code != 0
    assert re.search(r"subject 'sa': 40 frames at 30 FPS \(1\.33 s\).*fewer than min_frames = 301", out), out
    assert not (ws / "export").exists()
    assert before and Store(str(ws0 / "store")).get_ref("dataset/dataset/export") == before
    assert out.count("error:") == 1
