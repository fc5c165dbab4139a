"""The smooth unit ramp (capture_pipeline.imaging.ramp): known values, and the compiled
per-element variant gives the array function's bits on float32 values."""

from __future__ import annotations

import numpy as np

from capture_pipeline.imaging.ramp import smoothstep, smoothstep1
from capture_pipeline.jit import njit


@njit(cache=False)
def _each(x, out):
    for i in range(x.shape[0]):
        out[i] = smoothstep1(x[i])


def test_known_values_and_compiled_bits():
    """0 below 0, 1 above 1, 1/2 at 1/2, 3 t^2 - 2 t^3 between; smoothstep1 of float32
    values equals smoothstep of the float32 array bit for bit."""
    assert smoothstep(np.array([-1.0, 0.0, 0.5, 1.0, 2.0])).tolist() == [0, 0, 0.5, 1, 1]
    t = np.linspace(0, 1, 101)
    np.testing.assert_allclose(smoothstep(t), 3 * t ** 2 - 2 * t ** 3, atol=1e-15)
    x = np.random.default_rng(0).uniform(-0.5, 1.5, 100_000).astype(np.float32)
    out = np.empty_like(x)
    _each(x, out)
    ref = smoothstep(x)
    assert ref.dtype == np.float32 and np.array_equal(out, ref)
