"""WAV audio: reading/writing 16/24-bit PCM and resampling to 16 kHz mono.

Samples are float32 ``(N, C)`` in [-1, 1] (N samples, C channels) with a sample rate in
Hz.  Resampling uses polyphase filtering (``scipy.signal.resample_poly``), the usual
front end for speech models that expect 16 kHz mono.
"""

from __future__ import annotations

import io
import os
import re
from math import gcd
from pathlib import Path

import numpy as np

from capture_pipeline.errors import InputError

_SUBTYPES = {16: "PCM_16", 24: "PCM_24"}
_OBJECT_REPR = re.compile(r"<[^<>]* at 0x[0-9a-fA-F]+>")


def read_wav(src: str | os.PathLike | bytes, name: str | None = None
             ) -> tuple[np.ndarray, int, int]:
    """Read a WAV file or bytes -> ``(samples (N, C) float32, sample_rate, bit_depth)``.

    ``bit_depth`` is 16 or 24 for PCM files, 32 for float files, 0 if unknown.
    """
    import soundfile as sf

    label = name or (str(src) if not isinstance(src, bytes) else "<wav>")
    f = io.BytesIO(src) if isinstance(src, bytes) else os.fspath(src)
    try:
        with sf.SoundFile(f) as snd:
            sr = snd.samplerate
            subtype = snd.subtype
            data = snd.read(dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError) as e:
        # libsndfile's own words (str(e) names the opened object: '<_io.BytesIO object at 0x..>')
        why = getattr(e, "error_string", "") or _OBJECT_REPR.sub("the data", str(e))
        raise InputError(f"{label}: not a readable WAV file ({why.strip().rstrip('.')})") from None
    depth = {"PCM_16": 16, "PCM_24": 24, "PCM_32": 32, "FLOAT": 32}.get(subtype, 0)
    return data, int(sr), depth


def write_wav(path: str | os.PathLike | None, samples: np.ndarray, sample_rate: int,
              bit_depth: int = 16) -> bytes:
    """Write float samples ``(N,)`` or ``(N, C)`` as 16- or 24-bit PCM WAV; returns the bytes."""
    import soundfile as sf

    if bit_depth not in _SUBTYPES:
        raise ValueError(f"write_wav: bit_depth must be 16 or 24, got {bit_depth}")
    x = np.asarray(samples, dtype=np.float32)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2:
        raise ValueError(f"write_wav: samples must be (N,) or (N, C), got {x.shape}")
    buf = io.BytesIO()
    sf.write(buf, np.clip(x, -1.0, 1.0), int(sample_rate), subtype=_SUBTYPES[bit_depth],
             format="WAV")
    data = buf.getvalue()
    if path is not None:
        Path(path).write_bytes(data)
    return data


def to_mono(samples: np.ndarray) -> np.ndarray:
    """``(N, C)`` -> ``(N,)`` channel mean (float32)."""
    x = np.asarray(samples, dtype=np.float32)
    return x if x.ndim == 1 else x.mean(axis=1, dtype=np.float32)


def resample(samples: np.ndarray, sr_in: int, sr_out: int) -> np.ndarray:
    """Polyphase resampling along axis 0 (``scipy.signal.resample_poly``)."""
    from scipy.signal import resample_poly

    if sr_in <= 0 or sr_out <= 0:
        raise ValueError(f"resample: sample rates must be positive, got {sr_in} -> {sr_out}")
    x = np.asarray(samples, dtype=np.float32)
    if sr_in == sr_out:
        return x.copy()
    g = gcd(int(sr_in), int(sr_out))
    return resample_poly(x, int(sr_out) // g, int(sr_in) // g, axis=0).astype(np.float32)


def to_16k_mono(samples: np.ndarray, sample_rate: int) -> np.ndarray:
    """Any WAV content -> float32 ``(N',)`` mono at 16 kHz."""
    return resample(to_mono(samples), sample_rate, 16000)
