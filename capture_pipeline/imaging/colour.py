"""Transfer functions, their look-up tables, and per-camera colour correction.

sRGB follows IEC 61966-2-1:1999: encode ``12.92 x`` below ``x = 0.0031308``, else
``1.055 x^(1/2.4) - 0.055``; decode ``y / 12.92`` below ``y = 0.04045``, else
``((y + 0.055) / 1.055)^2.4``.  Values are dimensionless, linear in ``[0, 1]`` (1 = white),
computed in float32 unless stated; arrays keep their shape (any shape).  8-bit codes are
``uint8``, 16-bit ``uint16``; "linear" transfer means ``code / (2^bits - 1)``.

The tables (:func:`decode_lut` code -> linear, :func:`srgb8_table` linear grid -> 8-bit
sRGB code, :func:`srgb8_of_half` half-float bits -> 8-bit sRGB code) are tabulations of
:func:`srgb_decode` and :func:`to_srgb8`, so every path gives the codes of the formula it
tabulates (exactly, or, for the linear grids, up to the grid's own quantisation).

:func:`colour_correct` applies a camera's ``3 x 4`` colour matrix (calib/colour.py) to
``(N, 3)`` linear camera RGB.
"""

from __future__ import annotations

import functools
import sys

import numpy as np

#: The transfer functions a capture may declare (``capture.json`` ``transfer``).
TRANSFERS = ("srgb", "linear")


# ---------------------------------------------------------------- sRGB (IEC 61966-2-1)

def srgb_encode(linear: np.ndarray, dtype=np.float32) -> np.ndarray:
    """Linear values -> sRGB-encoded values in [0, 1] (clipped to [0, 1] first),
    evaluated in ``dtype`` (float32, or float64 for figures drawn in double)."""
    x = np.clip(np.asarray(linear, dtype=dtype), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x,
                    1.055 * np.power(x, 1.0 / 2.4, dtype=dtype) - 0.055).astype(dtype)


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    """sRGB-encoded values (nominally [0, 1]) -> linear values, float32."""
    x = np.asarray(encoded, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92,
                    np.power((np.maximum(x, 0.04045) + 0.055) / 1.055, 2.4,
                             dtype=np.float32)).astype(np.float32)


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """Linear values -> 8-bit sRGB codes ``rint(255 srgb_encode(x))`` (ties to even)."""
    return np.rint(srgb_encode(linear) * 255.0).astype(np.uint8)


# ---------------------------------------------------------------- decoding tables

def decode_lut(bits: int, transfer: str = "srgb") -> np.ndarray:
    """Table ``(2^bits,)`` float32: code -> linear value under ``transfer`` ("srgb": the
    sRGB decode of ``code / (2^bits - 1)`` in float32; "linear": ``code / (2^bits - 1)``).
    A new array each call (callers may hand it to compiled kernels as writable)."""
    if transfer not in TRANSFERS:
        raise ValueError(f"decode_lut: transfer must be one of {TRANSFERS}, got {transfer!r}")
    n = 1 << int(bits)
    codes = np.arange(n, dtype=np.float32) / (n - 1)
    return srgb_decode(codes) if transfer == "srgb" else codes


def to_linear(img: np.ndarray, transfer: str) -> np.ndarray:
    """A decoded image -> ``(H, W, 3)`` float32 linear RGB: a grey ``(H, W)`` image is
    repeated to three channels, alpha dropped; ``uint8``/``uint16`` codes go through
    :func:`decode_lut` (``transfer`` "srgb" or "linear"), float images (EXR) are linear
    already and only converted to float32."""
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[..., :3]
    bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(img.dtype)
    if bits is None:
        return img.astype(np.float32)
    return decode_lut(bits, transfer)[img]


# ---------------------------------------------------------------- encoding tables (previews)

@functools.cache
def srgb8_table(steps: int) -> np.ndarray:
    """``(steps,)`` uint8: :func:`to_srgb8` of the ``steps`` levels ``i / (steps - 1)`` of
    linear [0, 1] (read-only; memoised).  Index it with the level nearest to a value."""
    t = to_srgb8(np.arange(int(steps), dtype=np.float64) / (int(steps) - 1))
    t.flags.writeable = False
    return t


def to_srgb8_fast(linear: np.ndarray) -> np.ndarray:
    """:func:`to_srgb8` through the table of the 65536 16-bit linear levels (4x faster, for
    previews): a value within half a 16-bit step of a code boundary may round to the
    neighbouring code (about 0.4% of uniformly random values, never more than 1 off)."""
    q = np.rint(np.clip(np.asarray(linear, np.float32), 0.0, 1.0) * np.float32(65535.0))
    return srgb8_table(65536)[q.astype(np.uint16)]


@functools.cache
def srgb8_of_half() -> np.ndarray:
    """``(65536,)`` uint8: the :func:`to_srgb8` code of every half-float bit pattern
    (exact; NaN and -inf give 0, +inf 255), so half planes ``h`` give their preview codes
    as ``srgb8_of_half()[h.view(np.uint16)]`` (read-only; memoised)."""
    from capture_pipeline.imaging.half import float_table

    t = to_srgb8(np.nan_to_num(float_table(), nan=0.0, posinf=1.0, neginf=0.0))
    t.flags.writeable = False
    return t


# ---------------------------------------------------------------- colour correction

def colour_correct(rgb: np.ndarray, M: np.ndarray, offset: bool = True) -> np.ndarray:
    """``(N, 3)`` linear camera RGB -> common linear RGB, ``M[:, :3] @ rgb + M[:, 3]``
    (float32, ``M (3, 4)``).  ``offset=False`` applies only the linear part (for
    band-pass differences)."""
    M = np.asarray(M, dtype=np.float32)
    if M.shape != (3, 4) or rgb.ndim != 2 or rgb.shape[1] != 3:
        raise ValueError(f"colour_correct: expected rgb (N, 3) and M (3, 4), got {rgb.shape} and {M.shape}")
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    out = np.empty_like(rgb, dtype=np.float32)
    for i in range(3):  # per output channel (a (N,3)@(3,3) matmul is slow in numpy)
        out[:, i] = M[i, 0] * r + M[i, 1] * g + M[i, 2] * b + (M[i, 3] if offset else 0)
    return out


# ---------------------------------------------------------------- colour-science

def import_colour_science():
    """``import colour`` (colour-science) without its optional OpenImageIO backend.

    colour-science imports OpenImageIO at import time when it is installed (for its own
    image I/O, which this project does not use); OpenImageIO is a nanobind module whose
    module-level objects can outlive it at interpreter shutdown, printing "nanobind:
    leaked N instances/types/functions" after an otherwise clean run.  Hiding it while
    colour is first imported keeps it out of the process.  Use ``colour =
    import_colour_science()`` wherever ``import colour`` would be written.
    """
    if "colour" in sys.modules:
        return sys.modules["colour"]
    hide = "OpenImageIO" not in sys.modules
    if hide:
        sys.modules["OpenImageIO"] = None  # makes `import OpenImageIO` raise ImportError
    try:
        import colour
    finally:
        if hide and sys.modules.get("OpenImageIO", 0) is None:
            del sys.modules["OpenImageIO"]
    return colour
