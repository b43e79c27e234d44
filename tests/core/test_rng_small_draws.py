"""The Python-scalar paths of :mod:`dqjl_marl.core.rng` for a handful of draws (one env's step)
give the numbers of its numpy paths bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from dqjl_marl.core import rng


def _numpy_bits(key, stream, step, slot):
    counter = rng.mix64(
        (np.asarray(stream, dtype=np.uint64) << np.uint64(40))
        | (np.asarray(step, dtype=np.uint64) << np.uint64(6))
        | np.asarray(slot, dtype=np.uint64)
    )
    return rng.mix64(np.asarray(key, dtype=np.uint64) ^ counter)


@pytest.mark.parametrize("n", [0, 1, 2, 3, 5, 8, 9, 40])
def test_small_draws_match_numpy_paths(n: int) -> None:
    g = np.random.default_rng(n)
    key = rng.keys_from_generator(g, n)
    step = g.integers(0, 500, n).astype(np.int32)
    slot = g.integers(0, 20, n)
    h = _numpy_bits(key, rng.DECEL_NOISE, step, slot)
    assert np.array_equal(rng.bits(key, rng.DECEL_NOISE, step, slot), h)
    normal = rng.normal(key, rng.DECEL_NOISE, step, slot)
    assert normal.tobytes() == rng.to_normal(h).tobytes()
    u = ((h >> np.uint64(11)).astype(np.float64) + 1.0) * (1.0 / 9007199254740992.0)
    assert rng.uniform_open0(key, rng.DECEL_NOISE, step, slot).tobytes() == u.tobytes()
    for p in (0.087, 0.5, 0.99):
        want = np.maximum(np.ceil(np.log(u) / np.log1p(-p)), 1.0).astype(np.int32)
        got = rng.geometric(key, rng.DECEL_NOISE, step, slot, p)
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


def test_small_draws_broadcast_shapes() -> None:
    key = rng.keys_from_seeds([3, 4])[:, None]
    slot = np.arange(3)
    h = _numpy_bits(key, rng.REACTION, 7, slot)
    assert rng.normal(key, rng.REACTION, 7, slot).tobytes() == rng.to_normal(h).tobytes()
    assert rng.normal(key, rng.REACTION, 7, slot).shape == (2, 3)
