"""float32 -> IEEE 754 binary16 ("half") conversion, compiled and parallel (numba).

:func:`to_half` gives the bits ``numpy.ndarray.astype(np.float16)`` gives (round to
nearest, ties to even; subnormal halves; overflow to infinity; NaN stays NaN) for any
float32 array, about 10x faster: numpy converts one element at a time in C without SIMD
(0.5 s for one 8192 x 8192 plane on these machines), and the texture stage's EXR has four
such planes.  The bit manipulation follows numpy's ``npy_floatbits_to_halfbits``
(numpy/_core/src/npymath/halffloat.cpp); every element is written by one iteration, so
the result does not depend on the thread count.
"""

from __future__ import annotations

import functools
import platform

import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from capture_pipeline.jit import njit, prange


@njit(cache=True, inline="always")
def _bits(f):
    sgn = np.uint16((f >> np.uint32(16)) & np.uint32(0x8000))
    e = f & np.uint32(0x7F800000)
    if e >= np.uint32(0x47800000):  # |x| >= 65536, infinity or NaN
        m = f & np.uint32(0x007FFFFF)
        if e == np.uint32(0x7F800000) and m != np.uint32(0):
            h = np.uint32(0x7C00) + (m >> np.uint32(13))
            if h == np.uint32(0x7C00):
                h += np.uint32(1)  # a NaN whose payload is below half precision
            return sgn + np.uint16(h)
        return sgn + np.uint16(0x7C00)
    if e <= np.uint32(0x38000000):  # subnormal half or zero
        if e < np.uint32(0x33000000):
            return sgn
        ex = e >> np.uint32(23)
        m = np.uint32(0x00800000) + (f & np.uint32(0x007FFFFF))
        m = m >> (np.uint32(113) - ex)
        # ties to even; the shift may have dropped up to 11 low bits of f: check them too
        if (m & np.uint32(0x3FFF)) != np.uint32(0x1000) or (f & np.uint32(0x7FF)) != np.uint32(0):
            m += np.uint32(0x1000)
        return sgn + np.uint16(m >> np.uint32(13))
    hexp = (e - np.uint32(0x38000000)) >> np.uint32(13)
    m = f & np.uint32(0x007FFFFF)
    if (m & np.uint32(0x3FFF)) != np.uint32(0x1000):
        m += np.uint32(0x1000)
    # a rounding carry into the exponent is correct, up to infinity
    return sgn + np.uint16((m >> np.uint32(13)) + hexp)


def _hardware_half() -> bool:
    """Whether LLVM turns a float32 -> half ``fptrunc`` into one instruction here (x86
    F16C, any AArch64) instead of a library call the JIT may not find."""
    if platform.machine().lower() in ("aarch64", "arm64"):
        return True
    import llvmlite.binding as llvm

    return "+f16c" in llvm.get_host_cpu_features().flatten()


HARDWARE_HALF = _hardware_half()


@intrinsic
def _fptrunc_half(typingctx, x):
    # IEEE round to nearest even, subnormals, overflow to infinity; NaN stays NaN
    # (quietened: its payload may differ from numpy's)
    def codegen(context, builder, signature, args):
        return builder.bitcast(builder.fptrunc(args[0], ir.HalfType()), ir.IntType(16))
    return types.uint16(types.float32), codegen


@intrinsic
def _float_bits(typingctx, x):
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))
    return types.uint32(types.float32), codegen


@njit(cache=True, inline="always")
def half_bits(x):
    """The half-float bits ``uint16`` of a float32 value inside compiled kernels: numpy's
    ``astype(np.float16)`` for every value but NaN (which stays a NaN); one instruction
    where the CPU has one (:data:`HARDWARE_HALF`), :func:`_bits` elsewhere."""
    if HARDWARE_HALF:
        return _fptrunc_half(x)
    return _bits(_float_bits(x))


@njit(cache=True, parallel=True)
def _to_half(src, dst):
    n = src.size
    for i in prange(n):
        dst[i] = _bits(src[i])


def to_half(x: np.ndarray) -> np.ndarray:
    """``x`` (any shape, float32 or converted to it) -> the same shape as float16."""
    a = np.ascontiguousarray(x, dtype=np.float32)
    out = np.empty(a.shape, dtype=np.float16)
    if a.size:
        _to_half(a.reshape(-1).view(np.uint32), out.reshape(-1).view(np.uint16))
    return out


@functools.cache
def float_table() -> np.ndarray:
    """float32 value of every half bit pattern (65536 entries, exact)."""
    return np.arange(65536, dtype=np.uint16).view(np.float16).astype(np.float32)


@njit(cache=True, parallel=True)
def _block_means(src, k, table, out):
    C, S = src.shape[0], out.shape[0]
    inv = np.float32(1.0) / np.float32(k * k)
    for i in prange(S * C):
        ch = i % C
        r = i // C
        acc = np.zeros(S, np.float32)
        for y in range(r * k, r * k + k):  # rows read in order, k texels per block
            for c in range(S):
                a = np.float32(0)
                for x in range(c * k, c * k + k):
                    a += table[src[ch, y, x]]
                acc[c] += a
        for c in range(S):
            out[r, c, ch] = acc[c] * inv


def block_means(planes: np.ndarray, size: int) -> np.ndarray:
    """Half-float planes ``(C, R, R)`` -> ``(size, size, C)`` float32 means of their
    ``R / size`` square blocks (``size`` must divide ``R``: OpenCV's INTER_AREA then,
    which has no half-float path)."""
    C, R = planes.shape[0], planes.shape[1]
    if planes.dtype != np.float16 or planes.shape != (C, R, R) or R % size:
        raise ValueError(f"block_means: (C, R, R) float16 planes with size dividing R, got "
                         f"{planes.shape} {planes.dtype} and size {size}")
    out = np.empty((size, size, C), np.float32)
    _block_means(np.ascontiguousarray(planes).view(np.uint16), R // size, float_table(), out)
    return out
