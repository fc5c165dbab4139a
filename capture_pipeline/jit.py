"""The one place numba is configured: import ``njit``, ``prange`` from here.

Error model: numpy's (see :func:`njit`).  Threading layer: OpenMP first (safe when two threads of one \
process launch kernels),
then the built-in work queue; TBB last, because the TBB that other wheels bring along is
often older than numba accepts and it warns at every first launch.  Kernels write each
output element from exactly one iteration, so results do not depend on the layer or the
thread count.  Compiled code is cached on disk (``cache=True``) under the user's cache
folder, ``$XDG_CACHE_HOME/capture-pipeline/numba`` (``~/.cache/...``; numba names a
sub-folder by each module's path, so checkouts do not share entries), or under
``NUMBA_CACHE_DIR`` when that is set: never beside the modules, which in a checkout
litters the tree and in an installed copy (site-packages) is often not writable.
"""

from __future__ import annotations

import os
from pathlib import Path

import numba
from numba import prange  # noqa: F401  (re-exported)


def cache_dir() -> str:
    """Where compiled kernels are cached: ``$NUMBA_CACHE_DIR``, else the user's cache
    folder (``$XDG_CACHE_HOME`` or ``~/.cache``) ``/capture-pipeline/numba``."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return env
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "capture-pipeline" / "numba")


numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]
# the environment too: numba re-reads NUMBA_* variables before compiling, and worker
# processes inherit it
os.environ["NUMBA_CACHE_DIR"] = numba.config.CACHE_DIR = cache_dir()


def njit(*args, **kwargs):
    """``numba.njit`` with numpy's error model (a float division by zero gives inf/NaN, as
    the numpy code the kernels replace, instead of a checked branch that raises) and
    without the GIL (the texture stage's reader threads decode while kernels run)."""
    kwargs.setdefault("error_model", "numpy")
    kwargs.setdefault("nogil", True)
    return numba.njit(*args, **kwargs)
