"""The dataset's splits: which subject IDs train, validate, and test (Test-A, Test-B).

TexTalker's loader (``basicsr/data/textalkerv5_off_off_dataset.py``) takes the IDs as the
sorted folders of its data root that hold ``Records/``, uses an ID's index in that order as
its style code, and trains the last ten IDs on the first ``ceil(n / 100) // 2 * 100`` frames
only (``n`` frame folders); the rest of those ten IDs' speech is Test-A.  So: the seen IDs
(train root) are exported in sorted order, Test-A is their last ten (all of them when there
are ten or fewer, as that loader does), and validation and Test-B IDs go to roots of their
own, never read as training data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from capture_pipeline.errors import ConfigError

#: TexTalker's rule: the last ten IDs of the training root train on their first half only.
TEST_A_IDS = 10

ROOTS = {"train": "TexTalkData", "val": "TexTalkData_Val", "test_b": "TexTalkData_TestB"}


@dataclass(frozen=True)
class Splits:
    """Subject ids per split (each sorted), and Test-A's ids (a suffix of ``train``)."""

    train: tuple[str, ...]
    val: tuple[str, ...]
    test_b: tuple[str, ...]
    test_a: tuple[str, ...]

    def split_of(self, sid: str) -> str:
        for name in ("train", "val", "test_b"):
            if sid in getattr(self, name):
                return name
        raise KeyError(sid)

    def root_of(self, sid: str) -> str:
        return ROOTS[self.split_of(sid)]

    def style_code(self, sid: str) -> int | None:
        """The TexTalker style code (index in the training root) of a seen ID."""
        return self.train.index(sid) if sid in self.train else None


def test_a_train_frames(n_frames: int) -> int:
    """Frames (from ``000001``) a Test-A ID trains on in TexTalker's loader:
    ``ceil(n / 100) // 2 * 100``; the frames after them are Test-A."""
    return int(math.ceil(n_frames / 100) // 2 * 100)


def assign_splits(subjects: list[str], *, val: tuple = (), test_b: tuple = (),
                  val_fraction: float = 0.0, test_b_fraction: float = 0.0, seed: int = 0,
                  max_train_ids: int = 72) -> Splits:
    """Named ``val`` / ``test_b`` ids, else ``round(fraction * n)`` ids of each drawn with a
    Generator seeded by ``seed`` (Test-B first, from the sorted ids); the rest train."""
    subs = sorted(subjects)
    for name, ids in (("val", val), ("test_b", test_b)):
        for s in ids:
            if s not in subs:
                raise ConfigError(f"export config {name}: subject '{s}' is not in the dataset "
                                  f"(subjects: {', '.join(subs)})")
    if set(val) & set(test_b):
        raise ConfigError(f"export config: subjects {sorted(set(val) & set(test_b))} are in both val and test_b")
    rng = np.random.default_rng(seed)
    chosen = {"val": list(val), "test_b": list(test_b)}
    for name, frac in (("test_b", test_b_fraction), ("val", val_fraction)):
        if chosen[name]:
            continue
        k = int(round(frac * len(subs)))
        free = [s for s in subs if s not in chosen["val"] + chosen["test_b"]]
        if k:
            chosen[name] = sorted(free[i] for i in rng.choice(len(free), size=min(k, len(free)), replace=False))
    train = tuple(s for s in subs if s not in chosen["val"] + chosen["test_b"])
    if not train:
        raise ConfigError("export config: no subject is left to train on after val and test_b")
    if len(train) > max_train_ids:
        raise ConfigError(f"export config: {len(train)} training IDs, more than max_train_ids = "
                          f"{max_train_ids} (TexTalker's style code is the ID index); raise it or "
                          f"move IDs to test_b")
    return Splits(train=train, val=tuple(sorted(chosen["val"])), test_b=tuple(sorted(chosen["test_b"])),
                  test_a=train[-TEST_A_IDS:])
