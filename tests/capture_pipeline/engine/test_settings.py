"""Standalone commands configure every stage they run (issue 15, item 10): ``--set
STAGE.KEY=VALUE`` for any planned stage, a plain ``KEY`` for the command's stage or the one
planned stage that has it, one line naming the setting otherwise
(:func:`capture_pipeline.engine.standalone.resolve_settings`)."""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import pytest

from capture_pipeline.engine.standalone import COMMAND_LINE, resolve_settings
from capture_pipeline.errors import ConfigError


@dataclass(frozen=True)
class _Tex:
    resolution: int = 2048
    gutter: int = 4


@dataclass(frozen=True)
class _Meshes:
    scale_to_mm: float = 1.0
    gutter: int = 2


@dataclass(frozen=True)
class _Ingest:
    audio: str = "required"


@dataclass(frozen=True)
class _Blend:
    levels: int = 5


STAGES = {n: SimpleNamespace(config=c) for n, c in
          (("texture", _Tex), ("import_meshes", _Meshes), ("ingest", _Ingest), ("blend", _Blend))}
PLANNED = ["ingest", "import_meshes", "texture"]


def _resolve(items: dict, **tables):
    return resolve_settings({COMMAND_LINE: items, **tables}, "texture", PLANNED, STAGES)


def test_stage_key_and_plain_keys_are_placed():
    """STAGE.KEY goes to that stage; a plain key of the command's stage stays there
    (gutter, which import_meshes has too); a plain key only an upstream stage has goes to it;
    an option the command set itself (resolution) wins over --set."""
    out = _resolve({"import_meshes.scale_to_mm": 1000.0, "gutter": 8, "audio": "optional",
                    "resolution": 512}, texture={"resolution": 1024})
    assert out == {"import_meshes": {"scale_to_mm": 1000.0}, "texture": {"resolution": 1024, "gutter": 8},
                   "ingest": {"audio": "optional"}}
    assert _resolve({"scale_to_mm": 10}) == {"import_meshes": {"scale_to_mm": 10}}


def test_settings_the_command_cannot_place_name_themselves():
    """An unknown stage, a stage the command does not run, a key no planned stage has, and
    a key several upstream stages share: ConfigError naming the --set item."""
    with pytest.raises(ConfigError, match=r"^--set nope\.x: unknown stage 'nope'; this command runs "
                                          r"ingest, import_meshes, texture$"):
        _resolve({"nope.x": 1})
    with pytest.raises(ConfigError, match=r"^--set blend\.levels: stage 'blend' does not run under `texture` "
                                          r"here; it runs ingest, import_meshes, texture$"):
        _resolve({"blend.levels": 3})
    with pytest.raises(ConfigError, match=r"^--set levels: 'levels' is not a key of stage texture; expected one "
                                          r"of \['gutter', 'resolution'\], or STAGE.KEY"):
        _resolve({"levels": 3})
    both = {**STAGES, "ingest": SimpleNamespace(config=_Meshes)}
    with pytest.raises(ConfigError, match=r"'scale_to_mm' is not a key of stage texture; it is a key of several "
                                          r"stages it runs \(ingest, import_meshes\): give STAGE.KEY"):
        resolve_settings({COMMAND_LINE: {"scale_to_mm": 1}}, "texture", PLANNED, both)
