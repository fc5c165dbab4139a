"""Round trips of the WAV writer (16/24-bit) and the 16 kHz mono resampler."""

import numpy as np
import pytest

from capture_pipeline.errors import InputError
from capture_pipeline.exchange import audio


@pytest.mark.parametrize("bits,tol", [(16, 1.0 / 32767), (24, 1.0 / 8388607)])
def test_wav_roundtrip(tmp_path, bits, tol):
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.9, 0.9, size=(4800, 2)).astype(np.float32)
    data = audio.write_wav(tmp_path / "a.wav", x, 48000, bits)
    assert data == (tmp_path / "a.wav").read_bytes()
    y, sr, depth = audio.read_wav(tmp_path / "a.wav")
    assert sr == 48000 and depth == bits and y.shape == x.shape
    assert np.abs(y - x).max() <= tol
    y2, _, _ = audio.read_wav(data)
    np.testing.assert_array_equal(y, y2)


def test_resample_to_16k_mono_keeps_a_tone():
    sr = 48000
    t = np.arange(sr) / sr
    tone = 0.5 * np.sin(2 * np.pi * 440 * t)
    x = np.stack([tone, tone], 1).astype(np.float32)
    y = audio.to_16k_mono(x, sr)
    assert y.shape == (16000,) and y.dtype == np.float32
    t16 = np.arange(16000) / 16000
    ref = 0.5 * np.sin(2 * np.pi * 440 * t16)
    # away from the filter's edge transients the tone is reproduced to < 1%
    assert np.abs(y[500:-500] - ref[500:-500]).max() < 0.005


def test_bad_wav_is_input_error():
    with pytest.raises(InputError, match="clip.wav"):
        audio.read_wav(b"RIFFnope", name="clip.wav")
