"""A counter-based normal generator, the same bits in Python, NumPy and C.

The native sensor and odometry FMUs cannot draw NumPy's streams (PCG64 with NumPy's
ziggurat), so their noise is a pure function of ``(seed, run, stream, sample)``: sample
``k`` of a stream is :func:`normal` of its counter, which needs no state but ``k``
(restoring an FMU state restores ``k``), and which ``cosim/native/ikf_noise.h`` computes
with the same operations. Only integer arithmetic modulo 2^64, IEEE-754 ``+ - * /``,
``sqrt`` (correctly rounded) and ``frexp`` (exact) are used, so the numbers are the same
on every platform; the logarithm is a fixed series (:func:`log_unit`), not the math
library's.

Definition (``M = 2^64``, ``G = 0x9E3779B97F4A7C15``):

- ``mix(z)``: splitmix64's finaliser, ``z ^= z >> 30; z *= 0xBF58476D1CE4E5B9; z ^= z >> 27;
  z *= 0x94D049BB133111EB; z ^= z >> 31`` (mod M);
- ``key = mix(mix(mix(seed + G) ^ (run + G)) ^ (stream + 2 G))``;
- ``word(n) = mix(key + (n + 1) G)``: splitmix64's n-th output from ``key``;
- ``uniform(w) = ((w >> 12) + 0.5) 2^-51 - 1`` in (-1, 1);
- sample ``k``: Marsaglia's polar method on the pairs ``word(64 k + 2 j), word(64 k + 2 j + 1)``,
  ``j = 0 .. 31``: the first with ``0 < s = u^2 + v^2 < 1`` gives ``u sqrt(-2 log(s) / s)``
  (all 32 rejected, probability 0.2146^32: 0).

Streams: 0 odometry, 1 IR sensor (as :func:`ikf.core.readings.noise_generators`).
"""

from __future__ import annotations

import math

import numpy as np

from ikf.core.errors import InputValueError

MASK = (1 << 64) - 1
GOLDEN = 0x9E3779B97F4A7C15
MIX1, MIX2 = 0xBF58476D1CE4E5B9, 0x94D049BB133111EB
#: Attempts of the polar method per sample (each uses two words).
ATTEMPTS = 32
LN2 = 0.6931471805599453
SQRT_HALF = 0.7071067811865476
#: Terms of the series of :func:`log_unit`: ``|t| <= 0.1716``, so ``t^24 < 1e-18``.
LOG_TERMS = 12
#: ``1 / (2 n + 1)`` for the series, as doubles (C writes the same literals).
LOG_COEFFICIENTS = tuple(1.0 / (2 * n + 1) for n in range(LOG_TERMS))
ODOMETRY, IR = 0, 1


def mix(z: int) -> int:
    """splitmix64's finaliser (mod 2^64)."""
    z = ((z ^ (z >> 30)) * MIX1) & MASK
    z = ((z ^ (z >> 27)) * MIX2) & MASK
    return z ^ (z >> 31)


def stream_key(seed: int, run: int, stream: int) -> int:
    """The key of stream ``stream`` of run ``run`` of seed ``seed`` (whole numbers >= 0)."""
    for name, value in (("seed", seed), ("run", run), ("stream", stream)):
        if int(value) != value or value < 0 or value > MASK:
            raise InputValueError(f"{name} must be a whole number from 0 to 2^64 - 1, got {value!r}")
    k = mix((int(seed) + GOLDEN) & MASK)
    k = mix(k ^ ((int(run) + GOLDEN) & MASK))
    return mix(k ^ ((int(stream) + 2 * GOLDEN) & MASK))


def log_unit(s: float) -> float:
    """``ln(s)`` for ``0 < s <= 1`` from ``frexp`` and a fixed series (the same bits everywhere).

    ``s = m 2^e`` with ``m`` in ``[sqrt(1/2), sqrt(2))``; ``ln m = 2 t (1 + t^2/3 + t^4/5 + ...)``,
    ``t = (m - 1) / (m + 1)``, by Horner's rule over :data:`LOG_COEFFICIENTS`.
    """
    m, e = math.frexp(s)
    if m < SQRT_HALF:
        m, e = m * 2.0, e - 1
    t = (m - 1.0) / (m + 1.0)
    t2 = t * t
    p = LOG_COEFFICIENTS[-1]
    for c in LOG_COEFFICIENTS[-2::-1]:
        p = p * t2 + c
    return float(e) * LN2 + 2.0 * t * p


def _uniform(word: int) -> float:
    return ((word >> 12) + 0.5) * 2.0 ** -51 - 1.0


def normal(key: int, k: int) -> float:
    """The standard normal of sample ``k`` (>= 0) of the stream with key ``key``."""
    base = (64 * int(k)) & MASK
    for j in range(ATTEMPTS):
        n = (base + 2 * j) & MASK
        u = _uniform(mix((key + (n + 1) * GOLDEN) & MASK))
        v = _uniform(mix((key + (n + 2) * GOLDEN) & MASK))
        s = u * u + v * v
        if 0.0 < s < 1.0:
            return u * math.sqrt(-2.0 * log_unit(s) / s)
    return 0.0


def normals(seed: int, run: int, stream: int, n: int, start: int = 0) -> np.ndarray:
    """Samples ``start .. start + n - 1`` of a stream, shape (n,) (NumPy, the same bits as :func:`normal`)."""
    key = np.uint64(stream_key(seed, run, stream))
    k = np.arange(start, start + n, dtype=np.uint64)
    out = np.zeros(n)
    pending = np.ones(n, dtype=bool)
    golden = np.uint64(GOLDEN)
    with np.errstate(over="ignore"):
        for j in range(ATTEMPTS):
            if not pending.any():
                break
            idx = np.flatnonzero(pending)
            word_index = k[idx] * np.uint64(64) + np.uint64(2 * j)
            u = _uniform_array(_mix_array(key + (word_index + np.uint64(1)) * golden))
            v = _uniform_array(_mix_array(key + (word_index + np.uint64(2)) * golden))
            s = u * u + v * v
            ok = (s > 0.0) & (s < 1.0)
            out[idx[ok]] = u[ok] * np.sqrt(-2.0 * _log_unit_array(s[ok]) / s[ok])
            pending[idx[ok]] = False
    return out


def _mix_array(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * np.uint64(MIX1)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(MIX2)
    return z ^ (z >> np.uint64(31))


def _uniform_array(w: np.ndarray) -> np.ndarray:
    return ((w >> np.uint64(12)).astype(float) + 0.5) * 2.0 ** -51 - 1.0


def _log_unit_array(s: np.ndarray) -> np.ndarray:
    m, e = np.frexp(s)
    low = m < SQRT_HALF
    m = np.where(low, m * 2.0, m)
    e = np.where(low, e - 1, e)
    t = (m - 1.0) / (m + 1.0)
    t2 = t * t
    p = np.full(s.shape, LOG_COEFFICIENTS[-1])
    for c in LOG_COEFFICIENTS[-2::-1]:
        p = p * t2 + c
    return e.astype(float) * LN2 + 2.0 * t * p
