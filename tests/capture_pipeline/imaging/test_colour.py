"""Transfer functions, tables and colour correction (capture_pipeline.imaging.colour), against
colour-science's sRGB CCTFs (``colour.cctf_encoding`` / ``cctf_decoding``, float64) and
against the formulas the tables tabulate."""

from __future__ import annotations

import numpy as np
import pytest

from capture_pipeline.imaging import colour as C

#: float32 rounding: the encode's ``1.055 x^(1/2.4) - 0.055`` is within 2 ulps of 1 of the
#: exact curve; the decode's power amplifies the base's rounding by 2.4 (8 ulps relative).
ENC_ATOL = 2 * np.finfo(np.float32).eps
DEC_RTOL = 8 * np.finfo(np.float32).eps


def _cs():
    return C.import_colour_science()


def _values(n=200_000):
    rng = np.random.default_rng(0)
    return np.concatenate([np.linspace(0, 1, 100_001), rng.random(n), rng.random(n) ** 4,
                           [0.0031308, 0.04045, 0.0031307, 0.04046]]).astype(np.float32)


def test_encode_and_decode_equal_colour_science():
    """srgb_encode / srgb_decode (float32) equal colour-science's sRGB CCTFs within float32
    rounding over [0, 1], both sides of the toe included; float64 encoding equals it to
    the last bit of this data; out-of-range values clip (1 encodes to 1 - 2^-24 in float32)."""
    x = _values()
    ref_e = _cs().cctf_encoding(x.astype(np.float64), function="sRGB")
    ref_d = _cs().cctf_decoding(x.astype(np.float64), function="sRGB")
    e, d = C.srgb_encode(x), C.srgb_decode(x)
    assert e.dtype == d.dtype == np.float32 and e.shape == x.shape
    np.testing.assert_allclose(e, ref_e, rtol=0, atol=ENC_ATOL)
    np.testing.assert_allclose(d, ref_d, rtol=DEC_RTOL, atol=1e-12)
    np.testing.assert_allclose(C.srgb_encode(x, dtype=np.float64), ref_e, rtol=0, atol=1e-15)
    assert C.srgb_encode(np.array([-1.0, 2.0])).tolist() == C.srgb_encode(np.array([0.0, 1.0])).tolist()


def test_reference_points_and_inverse():
    # IEC 61966-2-1: 0.0031308 -> 0.04045 (the toe), 0.5 -> 0.7353569, 0.18 -> 0.4613561
    lin = np.array([0.0, 0.0031308, 0.18, 0.5, 1.0], np.float32)
    np.testing.assert_allclose(C.srgb_encode(lin), [0.0, 0.04045, 0.4613561, 0.7353569, 1.0], atol=2e-5)
    x = np.linspace(0, 1, 1001, dtype=np.float32)
    np.testing.assert_allclose(C.srgb_decode(C.srgb_encode(x)), x, atol=1e-5)


@pytest.mark.parametrize("bits", [8, 16])
def test_decode_luts(bits):
    """decode_lut is the sRGB decode of code / (2^bits - 1) (colour-science within float32
    rounding), increasing from 0 to 1; the linear table is code / (2^bits - 1) correctly
    rounded to float32, i.e. also the float64 quotient rounded to float32 (double rounding
    of a quotient of 24-bit integers is innocuous: 53 >= 2 * 24 + 2)."""
    n = 1 << bits
    lut = C.decode_lut(bits, "srgb")
    assert lut.shape == (n,) and lut.dtype == np.float32 and lut[0] == 0 and abs(lut[-1] - 1) < 1e-6
    assert np.all(np.diff(lut) > 0)
    ref = _cs().cctf_decoding(np.arange(n) / (n - 1), function="sRGB")
    np.testing.assert_allclose(lut, ref, rtol=DEC_RTOL, atol=1e-12)
    lin = C.decode_lut(bits, "linear")
    assert np.array_equal(lin, (np.arange(n, dtype=np.float64) / (n - 1)).astype(np.float32))
    assert np.array_equal(lin, np.arange(n, dtype=np.float32) / np.float32(n - 1))
    with pytest.raises(ValueError, match="transfer must be one of"):
        C.decode_lut(bits, "gamma22")


def test_to_linear_decodes_codes_and_passes_floats():
    """to_linear: uint8/uint16 codes through the table of their bit depth, grey repeated to
    three channels, alpha dropped, float (EXR) images only converted to float32."""
    rng = np.random.default_rng(1)
    c8 = rng.integers(0, 256, (6, 5, 4), dtype=np.uint8)
    out = C.to_linear(c8, "srgb")
    assert out.shape == (6, 5, 3) and out.dtype == np.float32
    assert np.array_equal(out, C.srgb_decode(c8[..., :3].astype(np.float32) / 255.0))
    c16 = rng.integers(0, 65536, (6, 5), dtype=np.uint16)
    lin = C.to_linear(c16, "linear")
    assert lin.shape == (6, 5, 3) and np.array_equal(lin[..., 1], c16.astype(np.float32) / 65535.0)
    f = rng.random((4, 3, 3)) * 4.0
    assert np.array_equal(C.to_linear(f, "srgb"), f.astype(np.float32))


def test_to_srgb8_codes():
    """to_srgb8 rounds 255 x colour-science's encoding to the nearest code: equal wherever
    that value is not within float32 rounding of a half code."""
    x = _values()
    ref = 255.0 * _cs().cctf_encoding(x.astype(np.float64), function="sRGB")
    got = C.to_srgb8(x)
    assert got.dtype == np.uint8
    clear = np.abs(ref - np.floor(ref) - 0.5) > 1e-4
    assert np.array_equal(got[clear], np.rint(ref[clear]).astype(np.uint8))
    assert np.abs(got.astype(int) - np.rint(ref).astype(int)).max() <= 1


def test_fast_srgb8_table_is_within_one_code():
    """to_srgb8_fast (16-bit table) equals to_srgb8 on all but a few values near code
    boundaries, and is never more than one code off; 0, 1 and out-of-range values clip."""
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.random(200_000, dtype=np.float32) ** 3, [-1.0, 0.0, 1.0, 2.0]]).astype(np.float32)
    a, b = C.to_srgb8(x).astype(int), C.to_srgb8_fast(x).astype(int)
    assert np.abs(a - b).max() <= 1 and (a != b).mean() < 0.01
    assert b[-4:].tolist() == [0, 0, 255, 255]


def test_tables_are_to_srgb8_of_their_levels():
    """srgb8_table(n) is to_srgb8 of the n levels of [0, 1]; srgb8_of_half gives every
    half-float bit pattern its value's to_srgb8 code (NaN and -inf 0, +inf 255); both
    read-only (memoised)."""
    t = C.srgb8_table(4097)
    assert np.array_equal(t, C.to_srgb8(np.arange(4097) / 4096.0)) and not t.flags.writeable
    h = C.srgb8_of_half()
    bits = np.arange(65536, dtype=np.uint16)
    v = bits.view(np.float16).astype(np.float32)
    fin = np.isfinite(v)
    assert np.array_equal(h[fin], C.to_srgb8(v[fin])) and not h.flags.writeable
    assert (h[np.isnan(v)] == 0).all() and h[0x7C00] == 255 and h[0xFC00] == 0


def test_colour_correct_inverts_a_response():
    """Applying [A^-1 | -A^-1 b] to A x + b returns x; offset=False applies only A^-1;
    malformed shapes name what was expected."""
    rng = np.random.default_rng(2)
    A = np.eye(3) + rng.normal(0, 0.1, (3, 3))
    b = np.array([0.02, 0.03, 0.01])
    Ai = np.linalg.inv(A)
    M = np.hstack([Ai, (-Ai @ b)[:, None]])
    x = rng.uniform(0, 1, (100, 3)).astype(np.float32)
    y = (x @ A.T + b).astype(np.float32)
    assert np.abs(C.colour_correct(y, M) - x).max() < 1e-5
    assert np.abs(C.colour_correct(y - b.astype(np.float32), M, offset=False) - x).max() < 1e-5
    with pytest.raises(ValueError, match=r"M \(3, 4\)"):
        C.colour_correct(np.zeros((3, 3), np.float32), np.eye(3))
