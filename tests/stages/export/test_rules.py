"""The export's pure rules: the splits (TexTalker's sorted-ID and Test-A rules) and the
VOCASET names, sentences and files, each against values worked out by hand."""

from __future__ import annotations

import io
import pickle

import numpy as np
import pytest

from capture_pipeline.errors import ConfigError
from stages.export.splits import assign_splits
from stages.export.splits import test_a_train_frames as first_half
from stages.export.vocaset import (
    check_subject_name,
    parse_name,
    region_txt,
    sentence_name,
    sentences,
    templates_pkl,
    vertices_npy,
)


def test_test_a_is_the_last_ten_sorted_training_ids_and_their_second_half():
    """12 seen IDs given unsorted: train is sorted (style code = index), Test-A is the last
    ten of them; Test-A trains on ceil(n/100)//2*100 frames (301 -> 200, 250 -> 100, 1800 -> 900)."""
    ids = [f"ID{k:03d}" for k in (7, 1, 12, 3, 5, 2, 9, 4, 6, 8, 11, 10, 99)]
    s = assign_splits(ids, test_b=("ID099",))
    assert s.train == tuple(sorted(i for i in ids if i != "ID099"))
    assert s.test_a == s.train[2:]
    assert s.style_code("ID001") == 0 and s.style_code("ID012") == 11 and s.style_code("ID099") is None
    assert s.root_of("ID099") == "TexTalkData_TestB" and s.root_of("ID001") == "TexTalkData"
    assert [first_half(n) for n in (301, 250, 1800, 100)] == [200, 100, 900, 0]


def test_splits_drawn_by_seed_are_reproducible_and_disjoint():
    """Fractions draw val / test_b with the seed: the same seed the same ids, splits disjoint
    and covering every subject."""
    ids = [f"s{k:02d}" for k in range(20)]
    a = assign_splits(ids, val_fraction=0.1, test_b_fraction=0.2, seed=3)
    b = assign_splits(list(reversed(ids)), val_fraction=0.1, test_b_fraction=0.2, seed=3)
    assert a == b and len(a.test_b) == 4 and len(a.val) == 2
    assert sorted(a.train + a.val + a.test_b) == ids
    assert not set(a.train) & set(a.val + a.test_b)
    c = assign_splits(ids, val_fraction=0.1, test_b_fraction=0.2, seed=4)
    assert c.test_b != a.test_b


def test_bad_split_configs_say_what_is_wrong():
    with pytest.raises(ConfigError, match="test_b: subject 'nobody' is not in the dataset"):
        assign_splits(["a", "b"], test_b=("nobody",))
    with pytest.raises(ConfigError, match="73 training IDs, more than max_train_ids = 72"):
        assign_splits([f"s{k:03d}" for k in range(73)])
    with pytest.raises(ConfigError, match="in both val and test_b"):
        assign_splits(["a", "b", "c"], val=("a",), test_b=("a",))


def test_sentence_names_read_back_as_faceformer_reads_them():
    """subject = everything before the last '_', number = the last two characters; a
    subject with '_' inside survives, one with 'wav' in it is refused (FaceFormer finds the
    vertices by replacing 'wav' with 'npy' in the name)."""
    for subj in ("subj01", "subj01_tracked", "FaceTalk_170725_00137_TA"):
        for k in (1, 9, 40):
            assert parse_name(sentence_name(subj, k) + ".wav") == (subj, k)
    assert sentence_name("a", 3) == "a_sentence03"
    with pytest.raises(ConfigError, match="contains 'wav'"):
        check_subject_name("swavy")
    with pytest.raises(ValueError):
        sentence_name("a", 100)


def _bursts(spans, sr=16000, total_s=None, seed=0):
    rng = np.random.default_rng(seed)
    n = int((total_s or spans[-1][1] + 0.5) * sr)
    x = rng.normal(0, 1e-4, n).astype(np.float32)
    for a, b in spans:
        i, j = int(a * sr), int(b * sr)
        x[i:j] += (0.3 * np.sin(2 * np.pi * 220 * np.arange(j - i) / sr)).astype(np.float32)
    return x


def test_sentences_cut_in_the_middle_of_silences():
    """Speech 0.5-2.5 s, 3.0-5.0 s, 5.3-5.5 s, 5.8-17.8 s: cuts in the silences' middles
    (2.75, 5.15, 5.65 s), the take's ends 0.125 s (half the shortest silence) beyond its
    speech; the 0.5 s piece 5.15-5.65 is too short and joins the sentence before it;
    5.65-17.925 s is too long and is cut again; every sentence within [1, 10] s, each
    starting where the one before stops; frames at 60 FPS."""
    x = _bursts([(0.5, 2.5), (3.0, 5.0), (5.3, 5.5), (5.8, 17.8)], total_s=18.3)
    segs = sentences(x, 16000, int(18.3 * 60))
    assert segs[0] == (22, 165)
    assert segs[1] == (165, 339)
    assert len(segs) == 4 and segs[-1][1] == 1075
    for a, b in segs:
        assert 60 <= b - a <= 600, (a, b)
    assert all(segs[i][1] == segs[i + 1][0] for i in range(len(segs) - 1))


def test_sentences_of_silence_and_of_a_short_blip_are_none():
    assert sentences(np.zeros(16000 * 3, np.float32) + 1e-5, 16000, 180) == []
    assert sentences(_bursts([(1.0, 1.4)], total_s=3.0), 16000, 180) == []


def test_vocaset_files_read_back_as_their_loaders_read_them():
    """templates.pkl loads with pickle.load(encoding='latin1') as {subject: (V, 3)}, protocol
    <= 4; vertices_npy is (T, 3V) float32 in metres (x 0.001) with x, y, z of a vertex
    adjacent; regions are ', '-separated 0-based indices."""
    t = {"b": np.arange(6.0).reshape(2, 3), "a": np.ones((2, 3))}
    data = templates_pkl(t)
    assert data[1] <= 4  # pickle protocol byte after PROTO
    back = pickle.load(io.BytesIO(data), encoding="latin1")
    assert list(back) == ["a", "b"] and np.array_equal(back["b"], t["b"])
    v = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3) * 1000
    arr = np.load(io.BytesIO(vertices_npy(v, 0.001)))
    assert arr.dtype == np.float32 and arr.shape == (2, 6)
    np.testing.assert_allclose(arr[1], [6, 7, 8, 9, 10, 11])
    assert region_txt(np.array([3, 1, 20])) == b"3, 1, 20\n"
    assert [int(s) for s in region_txt(np.array([0, 5])).decode().split(", ")] == [0, 5]
