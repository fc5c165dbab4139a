"""Dataset-level stages: one node over every subject (``Input(per_subject=True)``)."""

from __future__ import annotations

import importlib
import json

import pytest

from capture_pipeline.engine import workspace as wsmod
from capture_pipeline.engine.runner import Runner
from capture_pipeline.errors import ConfigError
from tests.conftest import toy_workspace


@pytest.fixture
def gather(toy):
    import tests.toy_dataset as td

    importlib.reload(td)
    return td


def _ws(tmp_path, subjects=("s1", "s2", "s3"), extra=""):
    d = toy_workspace(tmp_path, extra=extra)
    text = (d / "workspace.toml").read_text()
    for k in subjects[1:]:
        (d / f"cap_{k}").mkdir()
        (d / f"cap_{k}" / "a.txt").write_text(f"subject {k}")
        text += f'\n[subjects.{k}]\ncapture = "cap_{k}"\nrig = "r1"\n'
    (d / "workspace.toml").write_text(text)
    return d


def _run(d, **kw):
    r = Runner(wsmod.load(d))
    return r, {n.ref: a for n, a in r.run(**kw).items()}


def _gathered(r, ids, ref="dataset/dataset/toy_gather"):
    return json.loads(r.store.view(ids[ref]).bytes("gathered.json"))


def test_a_dataset_stage_gathers_every_subjects_artifact(gather, tmp_path):
    """The dataset node sees each subject's toy_source artifact, by subject id in sorted
    order, its provenance names them as slots source/<subject>, and a rerun is a cache hit."""
    d = _ws(tmp_path, subjects=("s1", "s3", "s2"))
    r, ids = _run(d, until="toy_gather")
    g = _gathered(r, ids)
    assert g["subjects"] == ["s1", "s2", "s3"]
    assert g["ids"] == {s: ids[f"subject/{s}/toy_source"] for s in ("s1", "s2", "s3")}
    prov = r.store.get_manifest(ids["dataset/dataset/toy_gather"])["provenance"]["inputs"]
    assert prov == {f"source/{s}": ids[f"subject/{s}/toy_source"] for s in ("s1", "s2", "s3")}
    r2, ids2 = _run(d, until="toy_gather")
    assert ids2 == ids
    assert not [e for e in r2.events.events if e["event"] == "stage_end"]


def test_a_new_subject_changes_the_dataset_but_not_the_others(gather, tmp_path):
    """Adding a subject recomputes the dataset node (its key names every subject) and, of
    the subjects, only what the dataset needs of the new one."""
    d = _ws(tmp_path, subjects=("s1", "s2"))
    _, ids = _run(d, until="toy_gather")
    (d / "cap_s9").mkdir()
    (d / "cap_s9" / "a.txt").write_text("nine")
    (d / "workspace.toml").write_text((d / "workspace.toml").read_text()
                                      + '\n[subjects.s9]\ncapture = "cap_s9"\nrig = "r1"\n')
    r, ids2 = _run(d, until="toy_gather")
    assert ids2["dataset/dataset/toy_gather"] != ids["dataset/dataset/toy_gather"]
    assert _gathered(r, ids2)["subjects"] == ["s1", "s2", "s9"]
    computed = {e["node"] for e in r.events.events if e["event"] == "stage_end"}
    assert computed == {"subject/s9/toy_source", "dataset/dataset/toy_gather"}


def test_a_plain_run_leaves_the_dataset_unless_named(gather, tmp_path):
    """`run` builds the subjects only, `run --subject s1` s1 only; status lists the dataset
    node (missing); `--until toy_gather` with a subject still gathers every subject (a
    dataset is all of them)."""
    d = _ws(tmp_path)
    r, ids = _run(d)
    assert not any(k.startswith("dataset/") for k in ids) and "subject/s2/toy_sum" in ids
    assert [s.status for s in r.status() if s.node.level == "dataset"] == ["missing"]
    _, ids = _run(d, subjects=["s1"])
    assert not any(k.startswith("dataset/") for k in ids)
    assert not any(k.startswith("subject/s2") for k in ids)
    r, ids = _run(d, subjects=["s1"], until="toy_gather")
    assert _gathered(r, ids)["subjects"] == ["s1", "s2", "s3"]


def test_the_dataset_table_names_its_owner_and_is_checked(gather, tmp_path):
    """[dataset] name sets the node's ref; an unknown key or a missing template path is one
    line naming the file and key."""
    d = _ws(tmp_path, subjects=("s1",), extra='[dataset]\nname = "corpus_a"\n')
    _, ids = _run(d, until="toy_gather")
    assert "dataset/corpus_a/toy_gather" in ids
    for extra, msg in (('[dataset]\nnmae = "x"\n', r"\[dataset\]\.nmae: unknown key"),
                       ('[dataset]\ntemplate = "nowhere"\n', r"\[dataset\]\.template: path .*nowhere.* does not exist"),
                       ('[dataset]\nname = "a b"\n', r"\[dataset\]\.name: expected letters")):
        (tmp_path / "x").mkdir(exist_ok=True)
        d = _ws(tmp_path / "x" / str(abs(hash(extra))), subjects=("s1",), extra=extra)
        with pytest.raises(ConfigError, match=msg):
            wsmod.load(d)
