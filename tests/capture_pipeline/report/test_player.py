"""The player's compact data and the three.js wrapper, without a browser: quantisation
error within half a step, an exact pack/unpack round trip (int16 wrap-around included),
the seam split of unwelded vertices counted by hand, the module-to-classic transform on a
small module, timecodes, and the sizes (and their one-minute projection) of a player's files."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.report.html import timecode
from capture_pipeline.report.player import (
    STEP_MM,
    Player,
    classic_three,
    dequantise,
    esm_to_classic,
    pack_frames,
    player_files,
    quantise,
    three_version,
    unpack_frames,
    unweld,
)


def test_quantise_error_is_within_half_a_step():
    """Random offsets of +-30 mm come back within step / 2 (+ float32 rounding) per axis."""
    rng = np.random.default_rng(3)
    base = rng.normal(0, 80, (50, 3)).astype(np.float32)
    v = base[None] + rng.uniform(-30, 30, (7, 50, 3)).astype(np.float32)
    back = dequantise(quantise(v, base), base)
    assert np.abs(back - v).max() <= STEP_MM / 2 + 1e-4


def test_quantise_rejects_offsets_beyond_int16():
    """An offset of 3000 mm at 1/16 mm steps needs 48000 steps: InputError naming the limit."""
    base = np.zeros((2, 3), np.float32)
    v = np.zeros((1, 2, 3), np.float32)
    v[0, 1, 2] = 3000.0
    with pytest.raises(InputError, match=r"offset of 3000.0 mm from the base is beyond int16"):
        quantise(v, base)


def test_pack_round_trip_is_exact_with_wraparound():
    """Frames jumping from -32768 to 32767 (a difference that wraps in int16) unpack
    to the same integers; the packed bytes shrink for a slowly moving sequence."""
    q = np.zeros((4, 3, 3), np.int16)
    q[1, 0, 0], q[2, 0, 0], q[3, 0, 0] = -32768, 32767, -5
    q[:, 2, 1] = [100, 101, 99, 98]
    assert np.array_equal(unpack_frames(pack_frames(q), 4, 3), q)
    slow = np.cumsum(np.random.default_rng(1).integers(-1, 2, (60, 1000, 3)), axis=0).astype(np.int16)
    data = pack_frames(slow)
    assert np.array_equal(unpack_frames(data, 60, 1000), slow)
    assert len(data) < slow.nbytes / 4          # 2 bits of entropy in 16


def test_unweld_splits_seam_vertices():
    """Two triangles sharing edge (1, 2), that edge a UV seam for vertex 2 only: vertex 2
    gets two render vertices, 0, 1, 3 one each (5 in all)."""
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    face_uvs = np.array([[0, 1, 2], [1, 3, 4]])
    uvs = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [0.5, 0.5]], np.float32)
    vmap, uv, index = unweld(faces, face_uvs, uvs)
    assert sorted(vmap.tolist()) == [0, 1, 2, 2, 3]
    assert np.array_equal(vmap[index], faces) and np.array_equal(uv[index], uvs[face_uvs])


def test_esm_to_classic_rewrites_imports_and_exports():
    """Imports become reads of window.THREE (aliases kept), export lists assignments onto
    it, re-exports vanish; any other module syntax is refused with its line."""
    src = "import { A, B as C } from './x.js';\nconst D = A + C;\nexport { D, A as E };\nexport { F } from './y.js';\n"
    out = esm_to_classic(src, "m.js")
    assert "const { A: A, B: C } = THREE;" in out
    assert "Object.assign(THREE, { D: D, E: A });" in out
    assert "./y.js" not in out and out.count("'use strict'") == 1
    with pytest.raises(ValueError, match=r"m.js: line 2: module syntax"):
        esm_to_classic("const a = 1;\nexport default a;\n", "m.js")


def test_vendored_three_wraps():
    """The vendored r187 wraps without leftover module syntax and keeps its licence header."""
    js = classic_three()
    assert three_version() == "0.187.0"
    assert "Copyright 2010-2026 Three.js Authors" in js and "class OrbitControls" in js
    assert "Object.assign(THREE, { OrbitControls: OrbitControls });" in js


def test_timecode():
    """Frame k starts at k / fps: 30 FPS frame 61 = 2 s + 1 frame; 29.97 FPS frame 30
    starts at 1.001 s: second 1, frame 0; an hour at 60 FPS."""
    assert timecode(61, 30) == "00:00:02:01"
    assert timecode(30, 29.97) == "00:00:01:00"
    assert timecode(29, 29.97) == "00:00:00:29"
    assert timecode(3600 * 60 + 59, 60) == "01:00:00:59"


def test_player_files_sizes():
    """The sizes add up to the files' bytes, and the minute projection is topology + 3600
    x the measured bytes per frame + 60 s of audio."""
    rng = np.random.default_rng(0)
    V, F = 30, 12
    faces = np.array([[i, i + 1, i + 2] for i in range(V - 2)])
    ref = rng.normal(0, 50, (V, 3)).astype(np.float32)
    verts = ref[None] + rng.normal(0, 1, (F, V, 3)).astype(np.float32)
    pose = np.tile(np.eye(4, dtype=np.float32), (F, 1, 1))
    pl = Player(owner="s", fps=6.0, first_frame=10, faces=faces, uvs=rng.random((V, 2)).astype(np.float32),
                face_uvs=faces, reference=ref, vertices=verts, pose=pose, audio=b"RIFF" + bytes(96))
    files, sizes = player_files(pl)
    assert sorted(files) == ["audio.wav", "chunk_0000.js", "chunk_0001.js", "meta.js"]   # 6 frames a chunk
    assert sizes["total"] == sum(len(b) for b in files.values())
    per_frame = (len(files["chunk_0000.js"]) + len(files["chunk_0001.js"])) / F
    assert sizes["per_frame"] == pytest.approx(per_frame)
    assert sizes["projected_minute_60fps"] == pytest.approx(len(files["meta.js"]) + 3600 * per_frame
                                                            + 60 * 100 / (F / 6.0))
    with pytest.raises(InputError, match=r"player s: 1 textures for 12 frames"):
        player_files(Player(**{**pl.__dict__, "textures": [b"\xff\xd8\xff"]}))
