"""The stage contract's house rule, read from the source: no stage module (``stages/*``,
``calib/``) imports anything from ``capture_pipeline.store`` (module- or function-level,
absolute or relative), and no stage or shared-schema/maths module reaches for a view's
``store``: stages get memoised bytes through ``inputs.memo``."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import ROOT

STAGE_DIRS = ("stages", "calib")
#: Modules that stages share data through: they must not reach the store either.
SHARED_DIRS = ("capture_pipeline/schemas", "capture_pipeline/geometry")


def _modules(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts)


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, root: Path = ROOT) -> set[str]:
    """Every module an import statement anywhere in ``path`` names (``from a import b``
    gives ``a`` and ``a.b``; relative imports resolved against the module's package)."""
    tree = ast.parse(path.read_text(), str(path))
    name = _module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            out.add(base)
            out.update(f"{base}.{a.name}" for a in node.names)
    return out


def _touches_store(path: Path, root: Path = ROOT) -> list[str]:
    """``x.store`` attribute reads and ``getattr``/``hasattr(x, "store")`` calls."""
    hits = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Attribute) and node.attr == "store":
            hits.append(f"{path.relative_to(root)}:{node.lineno}: .store")
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
              and node.func.id in ("getattr", "hasattr", "setattr") and len(node.args) >= 2
              and isinstance(node.args[1], ast.Constant) and node.args[1].value == "store"):
            hits.append(f"{path.relative_to(root)}:{node.lineno}: {node.func.id}(..., 'store')")
    return hits


def test_the_walk_sees_function_level_and_relative_imports(tmp_path):
    pkg = tmp_path / "stages" / "demo"
    pkg.mkdir(parents=True)
    f = pkg / "mod.py"
    f.write_text("import numpy\n\ndef run():\n    from capture_pipeline.store import Store\n"
                 "    from ..other import x\n    from . import sibling\n")
    assert imported_modules(f, tmp_path) >= {"numpy", "capture_pipeline.store", "capture_pipeline.store.Store",
                                             "stages.other", "stages.other.x", "stages.demo",
                                             "stages.demo.sibling"}
    g = pkg / "getter.py"
    g.write_text("def f(v):\n    return getattr(v, 'store', None), v.store\n")
    assert len(_touches_store(g, tmp_path)) == 2


@pytest.mark.parametrize("path", _modules(*STAGE_DIRS), ids=lambda p: str(p.relative_to(ROOT)))
def test_stage_modules_import_nothing_from_the_store(path):
    bad = sorted(m for m in imported_modules(path)
                 if m == "capture_pipeline.store" or m.startswith("capture_pipeline.store."))
    assert not bad, f"{path.relative_to(ROOT)} imports {bad}: stages never touch the store (use inputs.memo)"


def test_stages_and_shared_modules_do_not_reach_for_a_store():
    hits = [h for p in _modules(*STAGE_DIRS, *SHARED_DIRS) for h in _touches_store(p)]
    assert not hits, "stages get memoised bytes through inputs.memo, never a view's store:\n" + "\n".join(hits)
