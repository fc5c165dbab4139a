"""Numba's on-disk cache goes to the user's cache folder, never beside the modules
(issue 15, item 14): a checkout stays clean, an installed copy in a read-only
site-packages still caches; ``NUMBA_CACHE_DIR`` wins when set."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

KERNEL = '''
from capture_pipeline.jit import njit

@njit(cache=True)
def twice(x):
    return 2 * x
'''


def _run(tree: Path, env_extra: dict) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(PYTHONPATH=f"{ROOT}{os.pathsep}{tree}", **env_extra)
    code = "import kern, numba; assert kern.twice(21) == 42; print(numba.config.CACHE_DIR)"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          cwd=tree, timeout=300)


def test_kernel_cache_lands_in_the_user_cache_folder(tmp_path):
    """A cache=True kernel in a module of a read-only folder: compiled and cached under
    $XDG_CACHE_HOME/capture-pipeline/numba (index and data files), nothing written beside
    the module; with NUMBA_CACHE_DIR set, there instead."""
    tree = tmp_path / "tree"
    tree.mkdir()
    (tree / "kern.py").write_text(KERNEL)
    tree.chmod(0o555)  # as site-packages often is
    try:
        p = _run(tree, {"XDG_CACHE_HOME": str(tmp_path / "xdg")})
        assert p.returncode == 0, p.stderr
        cache = tmp_path / "xdg" / "capture-pipeline" / "numba"
        assert p.stdout.strip() == str(cache)
        names = [f.name for f in cache.rglob("*") if f.is_file()]
        assert any(n.startswith("kern.twice") and n.endswith(".nbi") for n in names), names
        assert any(n.endswith(".nbc") for n in names), names
        assert sorted(f.name for f in tree.rglob("*")) == ["kern.py"], "nothing beside the module"
        own = tmp_path / "own"
        p = _run(tree, {"XDG_CACHE_HOME": str(tmp_path / "xdg2"), "NUMBA_CACHE_DIR": str(own)})
        assert p.returncode == 0 and p.stdout.strip() == str(own), p.stderr
        assert any(f.suffix == ".nbi" for f in own.rglob("*")) and not (tmp_path / "xdg2").exists()
    finally:
        tree.chmod(0o755)
