"""Counter-based random streams: identical numbers for an env alone or inside a batch.

Every episode owns a 64-bit ``key``, drawn from the env's ``numpy.random.Generator`` at reset
(so one seeded Generator still drives everything, docs/model.md §2). Each random number of the
episode is a
hash of ``(key, stream, step, slot)``: the draw for vehicle 3 at step 17 is the same whether the
env runs alone or as row 912 of a batch of 4096, and whatever the other rows do. This is what lets
the batched core avoid a Python loop over environments while matching single envs exactly.

numpy's Philox/SFC64 generators are stateful per instance and cannot be vectorised over keys;
the SplitMix64 finaliser below is the standard way to build a keyed counter-based stream.
"""

from __future__ import annotations

import functools
import math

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
CONNECTED = 9  # per-vehicle connectivity (Bernoulli(rho)); drawn only when rho < 1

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


_U64 = (1 << 64) - 1
_U64_MAX = np.iinfo(np.uint64).max  # (np.iinfo costs ~1 us a call: once per reset)
_FEW = 4  # up to this many numbers, bits() hashes in Python ints
_SMALL = 8  # up to this many draws, normal() / uniform_open0() / geometric() use Python scalars
SMALL = _SMALL  # (for callers that pick normal_one() / geometric_one() themselves)
_GOLDEN_INT, _M1_INT, _M2_INT = int(_GOLDEN), int(_M1), int(_M2)


def _mix64_int(x: int) -> int:
    """:func:`mix64` of one Python int (the same bits, ~10x cheaper than on a numpy scalar)."""
    z = (x + _GOLDEN_INT) & _U64
    z = ((z ^ (z >> 30)) * _M1_INT) & _U64
    z = ((z ^ (z >> 27)) * _M2_INT) & _U64
    return z ^ (z >> 31)


@functools.lru_cache(maxsize=1 << 16)
def _counter_int(stream: int, step: int, slot: int) -> int:
    """The key-independent half of :func:`bits` for one number (cached: the same ``(stream,
    step, slot)`` recur in every episode)."""
    return _mix64_int((stream << 40) | (step << 6) | slot)


def _few(key, step, slot) -> bool:
    """At most :data:`_FEW` numbers in each of ``key``, ``step`` and ``slot``."""
    return np.size(key) <= _FEW and np.size(step) <= _FEW and np.size(slot) <= _FEW


def _bits_ints(
    key, stream, step, slot, limit: int = _FEW**3
) -> tuple[list[int], tuple[int, ...]] | None:
    """:func:`bits` of a handful of numbers as Python ints (flat, C order) and their shape;
    ``None`` for more than ``limit`` numbers."""
    if (
        type(stream) is int
        and type(key) is type(step) is type(slot) is np.ndarray
        and key.ndim == 1
        and key.shape == step.shape == slot.shape
        and key.dtype == np.uint64
        and step.dtype.kind in "iu"
        and slot.dtype.kind in "iu"
    ):
        # the common case (one env's draws: three equal 1-d integer arrays): plain zips
        if len(key) > limit:
            return None
        cols = zip(key.tolist(), step.tolist(), slot.tolist(), strict=True)
        return [_mix64_int(k ^ _counter_int(stream, s, c)) for k, s, c in cols], key.shape
    b = np.broadcast(np.asarray(key, dtype=np.uint64), stream, step, slot)
    if b.size > limit:
        return None
    out = [_mix64_int(int(k) ^ _counter_int(int(a), int(s), int(c))) for k, a, s, c in b]
    return out, b.shape


def keys_from_seeds(seeds: np.ndarray | list[int] | int) -> np.ndarray:
    """Episode keys from integer seeds (vectorised; the same seed gives the same key)."""
    s = np.asarray(seeds, dtype=np.int64).astype(np.uint64)
    return mix64(mix64(s) ^ np.uint64(0xD1B54A32D192ED03))


def keys_from_generator(rng: np.random.Generator, size: int) -> np.ndarray:
    """``size`` fresh episode keys drawn from ``rng``."""
    return rng.integers(0, _U64_MAX, size=size, dtype=np.uint64, endpoint=True)


def bits(
    key: np.ndarray, stream: int | np.ndarray, step: np.ndarray | int, slot: np.ndarray | int
) -> np.ndarray:
    """64 random bits for each ``(key, stream, step, slot)`` (broadcast together).

    Several streams can be drawn in one call (``stream`` an array): each number depends on its
    own ``(key, stream, step, slot)`` only.
    """
    if isinstance(stream, int) and isinstance(step, int) and isinstance(slot, int):
        counter = np.uint64(_mix64_int((stream << 40) | (step << 6) | slot))
    elif _few(key, step, slot) and (small := _bits_ints(key, stream, step, slot)) is not None:
        # a handful of numbers (a step of one env): Python ints beat a dozen numpy calls
        return np.array(small[0], dtype=np.uint64).reshape(small[1])
    else:
        counter = mix64(
            (np.asarray(stream, dtype=np.uint64) << _STREAM_SHIFT)
            | (np.asarray(step, dtype=np.uint64) << _STEP_BITS)
            | np.asarray(slot, dtype=np.uint64)
        )
    return mix64(np.asarray(key, dtype=np.uint64) ^ counter)


def to_uniform(h: np.ndarray) -> np.ndarray:
    """Uniform floats in [0, 1) with 53 random bits from :func:`bits`."""
    return (h >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)


def to_normal(h: np.ndarray) -> np.ndarray:
    """Standard normal draws from :func:`bits` (Box-Muller on the two 32-bit halves)."""
    u1 = ((h >> _S32).astype(np.float64) + 1.0) * (1.0 / 4294967296.0)
    u2 = (h & _MASK32).astype(np.float64) * (1.0 / 4294967296.0)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)


def uniform(key, stream, step, slot) -> np.ndarray:
    """Uniform floats in [0, 1) with 53 random bits."""
    return to_uniform(bits(key, stream, step, slot))


def uniform_open0(key, stream, step, slot) -> np.ndarray:
    """Uniform floats in (0, 1] (safe for ``log``)."""
    small = _bits_ints(key, stream, step, slot, _SMALL)
    if small is not None:
        h, shape = small
        # the same IEEE operations as below, in Python floats (exact int -> float: 53 bits)
        u = [(float(x >> 11) + 1.0) * (1.0 / 9007199254740992.0) for x in h]
        return np.array(u).reshape(shape)
    h = bits(key, stream, step, slot) >> _S11
    return (h.astype(np.float64) + 1.0) * (1.0 / 9007199254740992.0)


def normal(key, stream, step, slot) -> np.ndarray:
    """Standard normal draws (Box-Muller on the two 32-bit halves of one hash)."""
    small = _bits_ints(key, stream, step, slot, _SMALL)
    if small is not None:
        h, shape = small
        return np.array(_normals(h)).reshape(shape)
    return to_normal(bits(key, stream, step, slot))


def _normals(h: list[int]) -> list[float]:
    """:func:`to_normal` of a few hashes, its exact IEEE steps in Python floats; only log and
    cos stay numpy ufuncs (their SIMD loops may round unlike libm's)."""
    u1 = np.array([(float(x >> 32) + 1.0) * (1.0 / 4294967296.0) for x in h])
    angle = np.array([2.0 * np.pi * (float(x & 0xFFFFFFFF) * (1.0 / 4294967296.0)) for x in h])
    logs, coss = np.log(u1).tolist(), np.cos(angle).tolist()
    return [math.sqrt(-2.0 * lg) * c for lg, c in zip(logs, coss, strict=True)]


def _hashes_one(key: int, stream: int, step: int, slots: list[int]) -> list[int]:
    """:func:`bits` of one episode's draws at one step, from Python ints (no array checks)."""
    return [_mix64_int(key ^ _counter_int(stream, step, c)) for c in slots]


def normal_one(key: int, stream: int, step: int, slots: list[int]) -> np.ndarray:
    """``normal`` of one episode (``key``) at one ``step`` for a few ``slots``, all Python ints:
    the same numbers as :func:`normal` with ``(n,)`` arrays, without its array handling (a
    single env's step)."""
    return np.array(_normals(_hashes_one(key, stream, step, slots)))


def geometric(key, stream, step, slot, p: float) -> np.ndarray:
    """Geometric(p) draws on {1, 2, ...} by inversion: ``ceil(log U / log(1 - p))``."""
    if p >= 1.0:
        return np.ones(np.broadcast(key, step, slot).shape, dtype=np.int32)
    small = _bits_ints(key, stream, step, slot, _SMALL)
    if small is not None:
        return _geometrics(small[0], p).reshape(small[1])
    r = np.ceil(np.log(uniform_open0(key, stream, step, slot)) / np.log1p(-p))
    return np.maximum(r, 1.0).astype(np.int32)


def _geometrics(h: list[int], p: float) -> np.ndarray:
    """``(n,)`` int32 :func:`geometric` draws from a few hashes (``p < 1``): the steps of
    :func:`uniform_open0` and of the inversion in Python floats (np.ceil and np.maximum are
    exact either way, the division is IEEE); only the log stays a numpy ufunc."""
    u = [(float(x >> 11) + 1.0) * (1.0 / 9007199254740992.0) for x in h]
    c = _log1m(p)
    r = [float(max(math.ceil(lg / c), 1)) for lg in np.log(np.array(u)).tolist()]
    return np.array(r).astype(np.int32)


def geometric_one(key: int, stream: int, step: int, slots: list[int], p: float) -> np.ndarray:
    """:func:`geometric` of one episode at one step for a few ``slots`` (as :func:`normal_one`)."""
    if p >= 1.0:
        return np.ones(len(slots), dtype=np.int32)
    return _geometrics(_hashes_one(key, stream, step, slots), p)


@functools.lru_cache(maxsize=16)
def _log1m(p: float) -> float:
    """``np.log1p(-p)`` (cached: it is the same for every draw of a scenario family)."""
    return float(np.log1p(-p))
