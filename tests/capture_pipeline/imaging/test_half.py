"""float32 -> float16 conversion (capture_pipeline.imaging.half) against numpy's astype: the same
bits on every special case and on millions of random bit patterns."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.imaging.half import to_half


def _same(x: np.ndarray) -> None:
    a = x.astype(np.float16).view(np.uint16)
    b = to_half(x).view(np.uint16)
    finite = np.isfinite(x)
    np.testing.assert_array_equal(b[finite], a[finite])
    nan = np.isnan(x)
    assert np.isnan(to_half(x)[nan]).all()
    inf = np.isinf(x)
    np.testing.assert_array_equal(b[inf], a[inf])


def test_special_values_and_rounding_boundaries():
    """Zeros, the largest half and the rounding to infinity above it, the smallest
    subnormal and the underflow to zero below half of it, ties to even in the normal and
    subnormal ranges, infinities and NaN."""
    h = np.arange(0, 0x7C01, dtype=np.uint16).view(np.float16).astype(np.float32)  # every finite half, +inf
    mid = (h[:-1].astype(np.float64) + h[1:]) / 2  # exact ties between neighbouring halves
    vals = np.concatenate([h, -h, mid.astype(np.float32), np.nextafter(mid.astype(np.float32), 0),
                           np.nextafter(mid.astype(np.float32), np.float32(np.inf)),
                           np.array([65504, 65519.99, 65520, 65536, 1e30, 2.0 ** -24, 2.0 ** -25,
                                     2.0 ** -25 * 1.0001, 2.0 ** -26, 1e-30, -0.0, np.inf, -np.inf,
                                     np.nan], np.float32)]).astype(np.float32)
    with np.errstate(over="ignore", under="ignore"):
        _same(vals)


def test_random_bit_patterns_and_shapes():
    """4 M random float32 bit patterns (every exponent), and a 2-D plane keeps its shape."""
    rng = np.random.default_rng(0)
    x = rng.integers(0, 2 ** 32, 1 << 22, dtype=np.uint64).astype(np.uint32).view(np.float32)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        _same(x)
    p = rng.random((37, 53), dtype=np.float32)
    assert to_half(p).shape == (37, 53) and to_half(p).dtype == np.float16
    assert to_half(np.zeros((0, 4), np.float32)).shape == (0, 4)


def test_block_means_equal_opencvs_area_average():
    """block_means (half planes -> float32 block means) equals OpenCV's INTER_AREA on
    the same values as float32, to float32 rounding, and refuses sizes not dividing R."""
    import cv2

    from capture_pipeline.imaging.half import block_means

    rng = np.random.default_rng(5)
    planes = rng.random((3, 64, 64), dtype=np.float32).astype(np.float16)
    got = block_means(planes, 8)
    ref = np.stack([cv2.resize(p.astype(np.float32), (8, 8), interpolation=cv2.INTER_AREA)
                    for p in planes], axis=2)
    assert got.shape == (8, 8, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="size dividing R"):
        block_means(planes, 7)


def test_half_bits_in_kernels_is_numpys_rounding():
    """half_bits (the kernels' float32 -> half, one instruction where the CPU has it)
    and its software path give numpy's bits for finite values across the half range,
    subnormals, ties and overflow, and a NaN for NaN."""
    import numba

    from capture_pipeline.imaging.half import _bits, _float_bits, half_bits

    @numba.njit
    def both(a, hw, sw):
        for i in range(a.size):
            hw[i] = half_bits(a[i])
            sw[i] = _bits(_float_bits(a[i]))

    rng = np.random.default_rng(6)
    a = np.concatenate([rng.standard_normal(1 << 18).astype(np.float32) * s
                        for s in (1e-7, 1e-5, 1e-2, 1.0, 1e3, 6e4, 1e5)]
                       + [np.arange(65536, dtype=np.uint16).view(np.float16).astype(np.float32),
                          np.array([np.inf, -np.inf, 0.0, -0.0, 65504, 65519.99, 65520], np.float32)])
    hw, sw = np.empty(a.size, np.uint16), np.empty(a.size, np.uint16)
    both(a, hw, sw)
    with np.errstate(over="ignore"):
        ref = a.astype(np.float16).view(np.uint16)
    fin = ~np.isnan(a)
    assert np.array_equal(hw[fin], ref[fin]) and np.array_equal(sw[fin], ref[fin])
    assert np.isnan(hw[~fin].view(np.float16)).all() and (~fin).any()
