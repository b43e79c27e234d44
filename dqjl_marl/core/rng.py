"""Counter-based random streams: identical numbers for an env alone or inside a batch.

Every episode owns a 64-bit ``key``, drawn from the env's ``numpy.random.Generator`` at reset
(so one seeded Generator still drives everything, SPEC 2). Each random number of the episode is a
hash of ``(key, stream, step, slot)``: the draw for vehicle 3 at step 17 is the same whether the
env runs alone or as row 912 of a batch of 4096, and whatever the other rows do. This is what lets
the batched core avoid a Python loop over environments while matching single envs exactly.

numpy's Philox/SFC64 generators are stateful per instance and cannot be vectorised over keys;
the SplitMix64 finaliser below is the standard way to build a keyed counter-based stream.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)
_S11, _S32 = np.uint64(11), np.uint64(32)
_MASK32 = np.uint64(0xFFFFFFFF)

# Stream ids: one per kind of draw, so that no two kinds ever share numbers.
N_LANE0 = 1  # which of floor/ceil(n/2) goes to lane 0
LENGTH = 2
DECEL = 3  # b* candidates (step = attempt index)
POSITION = 4
REACTION = 5
DECEL_NOISE = 6
N_VEHICLES = 7
SPEED = 8

_STEP_BITS = np.uint64(6)  # slot < 64
_STREAM_SHIFT = np.uint64(40)


def mix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on a uint64 array (wrapping arithmetic).

    Array arithmetic on uint64 wraps silently; only 0-d inputs could warn, so they are promoted to
    1-d and back (``np.errstate`` would cost ~3 us per call in the hot path).
    """
    x = np.asarray(x, dtype=np.uint64)
    scalar = x.ndim == 0
    if scalar:
        x = x.reshape(1)
    z = x + _GOLDEN
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    z = z ^ (z >> _S31)
    return z.reshape(()) if scalar else z


def keys_from_seeds(seeds: np.ndarray | list[int] | int) -> np.ndarray:
    """Episode keys from integer seeds (vectorised; the same seed gives the same key)."""
    s = np.asarray(seeds, dtype=np.int64).astype(np.uint64)
    return mix64(mix64(s) ^ np.uint64(0xD1B54A32D192ED03))


def keys_from_generator(rng: np.random.Generator, size: int) -> np.ndarray:
    """``size`` fresh episode keys drawn from ``rng``."""
    return rng.integers(0, np.iinfo(np.uint64).max, size=size, dtype=np.uint64, endpoint=True)


def bits(
    key: np.ndarray, stream: int, step: np.ndarray | int, slot: np.ndarray | int
) -> np.ndarray:
    """64 random bits for each ``(key, stream, step, slot)`` (broadcast together)."""
    counter = (
        (np.uint64(stream) << _STREAM_SHIFT)
        | (np.asarray(step, dtype=np.uint64) << _STEP_BITS)
        | np.asarray(slot, dtype=np.uint64)
    )
    return mix64(np.asarray(key, dtype=np.uint64) ^ mix64(counter))


def uniform(key, stream, step, slot) -> np.ndarray:
    """Uniform floats in [0, 1) with 53 random bits."""
    return (bits(key, stream, step, slot) >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)


def uniform_open0(key, stream, step, slot) -> np.ndarray:
    """Uniform floats in (0, 1] (safe for ``log``)."""
    h = bits(key, stream, step, slot) >> _S11
    return (h.astype(np.float64) + 1.0) * (1.0 / 9007199254740992.0)


def normal(key, stream, step, slot) -> np.ndarray:
    """Standard normal draws (Box-Muller on the two 32-bit halves of one hash)."""
    h = bits(key, stream, step, slot)
    u1 = ((h >> _S32).astype(np.float64) + 1.0) * (1.0 / 4294967296.0)
    u2 = (h & _MASK32).astype(np.float64) * (1.0 / 4294967296.0)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def geometric(key, stream, step, slot, p: float) -> np.ndarray:
    """Geometric(p) draws on {1, 2, ...} by inversion: ``ceil(log U / log(1 - p))``."""
    if p >= 1.0:
        return np.ones(np.broadcast(key, step, slot).shape, dtype=np.int32)
    u = uniform_open0(key, stream, step, slot)
    r = np.ceil(np.log(u) / np.log1p(-p))
    return np.maximum(r, 1.0).astype(np.int32)
