"""The registry: site stages from the ``capture_pipeline.stages`` entry-point group (a
fake installed distribution), beside ``$CAPTURE_PIPELINE_STAGES``; an isolated registry."""

from __future__ import annotations

import importlib.metadata
import textwrap

import pytest

from capture_pipeline.engine import registry
from capture_pipeline.errors import ConfigError

SITE_MODULE = '''
from dataclasses import dataclass

from capture_pipeline.engine.registry import register
from capture_pipeline.engine.stage import Raw, Result, Stage


@dataclass(frozen=True)
class Config:
    """No knobs."""


def run(inputs, cfg):
    return Result(schema="{name}")


def register_more():
    register(Stage("{name}_extra", "subject", (Raw("capture"),), Config, "1", run=run, module=__name__))


register(Stage("{name}", "subject", (Raw("capture"),), Config, "1", run=run, module=__name__))
'''


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """An empty, not yet loaded registry without the built-in stages; ``site(name, *eps)``
    writes a module ``name`` that registers stage ``name`` and installs entry points."""
    monkeypatch.setattr(registry, "_STAGES", {})
    monkeypatch.setattr(registry, "_loaded", False)
    monkeypatch.setenv("CAPTURE_PIPELINE_NO_BUILTIN", "1")
    monkeypatch.delenv("CAPTURE_PIPELINE_STAGES", raising=False)
    monkeypatch.syspath_prepend(str(tmp_path))
    installed: list[importlib.metadata.EntryPoint] = []
    real = importlib.metadata.entry_points

    def entry_points(**kw):
        if kw.get("group") == registry.ENTRY_POINT_GROUP:
            return importlib.metadata.EntryPoints(installed)
        return real(**kw)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)

    def site(name: str, *values: str) -> None:
        (tmp_path / f"{name}.py").write_text(textwrap.dedent(SITE_MODULE).replace("{name}", name))
        for i, v in enumerate(values):
            installed.append(importlib.metadata.EntryPoint(f"{name}{i}", v, registry.ENTRY_POINT_GROUP))

    return site


def test_entry_point_module_registers_its_stages(fresh):
    fresh("site_stage_a", "site_stage_a")
    stages = registry.all_stages()
    assert sorted(stages) == ["site_stage_a"] and stages["site_stage_a"].module == "site_stage_a"


def test_entry_point_naming_a_callable_calls_it(fresh):
    fresh("site_stage_b", "site_stage_b:register_more")
    assert sorted(registry.all_stages()) == ["site_stage_b", "site_stage_b_extra"]


def test_entry_points_beside_the_environment_variable(fresh, monkeypatch):
    fresh("site_stage_c", "site_stage_c")
    fresh("site_stage_d")  # a module only, named in the environment
    monkeypatch.setenv("CAPTURE_PIPELINE_STAGES", "site_stage_d")
    assert sorted(registry.all_stages()) == ["site_stage_c", "site_stage_d"]
    assert registry.get("site_stage_d").name == "site_stage_d"


def test_broken_entry_point_is_a_config_error(fresh):
    fresh("site_stage_e", "no_such_site_module_xyz")
    with pytest.raises(ConfigError, match="entry point 'site_stage_e0'.*cannot be imported"):
        registry.all_stages()


def test_isolated_registry_restores_the_real_one(fresh):
    fresh("site_stage_f", "site_stage_f")
    before = registry.all_stages()
    with registry.isolated():
        assert registry.all_stages() == {}
    assert registry.all_stages() == before
