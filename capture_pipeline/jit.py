"""The one place numba is configured: import ``njit``, ``prange`` from here.

Error model: numpy's (see :func:`njit`).  Threading layer: OpenMP first (safe when two threads of one \
process launch kernels),
then the built-in work queue; TBB last, because the TBB that other wheels bring along is
often older than numba accepts and it warns at every first launch.  Kernels write each
output element from exactly one iteration, so results do not depend on the layer or the
thread count.  Compiled code is cached on disk (``cache=True``) next to the modules, or
under ``NUMBA_CACHE_DIR``.
"""

from __future__ import annotations

import numba
from numba import prange  # noqa: F401  (re-exported)

numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


def njit(*args, **kwargs):
    """``numba.njit`` with numpy's error model (a float division by zero gives inf/NaN, as
    the numpy code the kernels replace, instead of a checked branch that raises) and
    without the GIL (the texture stage's reader threads decode while kernels run)."""
    kwargs.setdefault("error_model", "numpy")
    kwargs.setdefault("nogil", True)
    return numba.njit(*args, **kwargs)
