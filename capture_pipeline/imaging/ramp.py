"""The smooth unit ramp (smoothstep), for array code and for compiled kernels.

``smoothstep(x) = t^2 (3 - 2 t)`` with ``t = clip(x, 0, 1)``: the cubic Hermite ramp
from 0 at ``x <= 0`` to 1 at ``x >= 1`` with zero slope at both ends (dimensionless, any
shape).  Callers with edges ``e0, e1`` pass ``(x - e0) / (e1 - e0)``.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.jit import njit


def smoothstep(x: np.ndarray) -> np.ndarray:
    """The ramp of an array (or scalar), evaluated in its own float dtype."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@njit(cache=True, inline="always")
def smoothstep1(x):
    """The ramp of one float32 value inside compiled kernels, in float32 (the bits
    :func:`smoothstep` gives for float32 arrays)."""
    x = min(max(x, np.float32(0)), np.float32(1))
    return x * x * (np.float32(3) - np.float32(2) * x)
