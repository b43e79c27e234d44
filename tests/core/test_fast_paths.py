"""The core's fast paths give the numbers of their plain counterparts, bit for bit.

- ``rollout_emv``'s closed-form continuation (``car_following: none``, no gap check) against
  stepping the whole dynamics on (``_rollout_by_steps``);
- ``emv_step_one`` (Python floats, a batch of one) against ``emv_step``;
- ``collisions``' per-vehicle crash mask (running extremes) against an all-pairs reading;
- ``rng.bits`` for a handful of numbers (Python ints) against its numpy path;
- ``rng.normal_one`` / ``rng.geometric_one`` (one env's draws from Python ints) against the
  batched draws;
- ``core.step`` and ``observation.local`` at B = 1 (their single-env paths) against rows of a
  batch.
"""

from __future__ import annotations

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.core import dynamics, emv, rng
from dqjl_marl.core.state import FIELDS, sort_order, take


def _ended_batch(params: core.Params, seed: int, B: int = 96) -> core.State:
    """Episodes run to their end under random valid actions (most collide)."""
    r = np.random.default_rng(seed)
    s = core.sample(params, core.keys_from_seeds(np.arange(B) + 1000 * seed))
    while not s.done.all():
        u = r.random((B, params.K + 1))
        u[~core.observation.action_mask(s)] = -1.0
        s, _ = core.step(s, core.central_instructions(s, u.argmax(axis=1)), params)
    return s


@pytest.mark.parametrize("overrides", [{}, {"rho": 0.5}, {"max_steps": 8}, {"decel_std": 2.0}])
def test_rollout_fast_path_matches_stepping(overrides):
    params = core.make_params("paper", **overrides)
    assert params.car_following == "none" and not params.pullover_requires_gap
    s = _ended_batch(params, seed=len(overrides))
    assert np.isnan(s.emv_pass_time).any()
    fast = core.rollout_emv(s, params).emv_pass_time
    for max_steps in (None, 17):
        limit = max_steps or 10 * max(int(s.t_max.max()), 1000) + 100
        slow = dynamics._rollout_by_steps(s, params, limit)
        fast = core.rollout_emv(s, params, max_steps=max_steps).emv_pass_time
        pending = np.isnan(s.emv_pass_time)
        np.testing.assert_array_equal(fast[pending], slow[pending])
        np.testing.assert_array_equal(fast[~pending], s.emv_pass_time[~pending])
    # a batch of one (the envs' case) takes the Python-float EMV loop
    for i in np.nonzero(np.isnan(s.emv_pass_time))[0][:12]:
        one = core.rollout_emv(take(s, [i]), params).emv_pass_time
        np.testing.assert_array_equal(one, core.rollout_emv(s, params).emv_pass_time[[i]])


def test_emv_step_one_matches_emv_step(paper):
    r = np.random.default_rng(3)
    n = 4000
    x = r.random(n) * 160.0
    v = np.where(r.random(n) < 0.1, paper.emv_max_speed, r.random(n) * paper.emv_max_speed)
    lead_rear = np.where(r.random(n) < 0.3, np.inf, x + r.random(n) * 30.0 - 1.0)
    lead_v = np.where(np.isinf(lead_rear), 0.0, r.random(n) * 12.0)
    new_rear = np.where(np.isinf(lead_rear), np.inf, lead_rear + r.random(n) * 2.0)
    new_v = np.where(np.isinf(new_rear), 0.0, r.random(n) * 12.0)
    ex, ev = emv.emv_step(paper, x, v, lead_rear, lead_v, new_rear, new_v)
    for i in range(n):
        one = emv.emv_step_one(
            paper, *(float(a[i]) for a in (x, v, lead_rear, lead_v, new_rear, new_v))
        )
        assert one == (ex[i], ev[i]), i


def _all_pairs(x, length, lane, active, d):
    same = (lane[:, :, None] == lane[:, None, :]) & active[:, :, None] & active[:, None, :]
    same &= ~np.eye(x.shape[1], dtype=bool)[None]
    pairs = same & (x[:, :, None] <= x[:, None, :]) & (x[:, :, None] + d > (x - length)[:, None])
    return pairs.any(axis=2) | pairs.any(axis=1)


@pytest.mark.parametrize("seed", range(6))
def test_collisions_crash_mask_matches_all_pairs(seed):
    r = np.random.default_rng(seed)
    B, K = 200, int(r.integers(2, 21))
    x = r.random((B, K)) * [20.0, 150.0, 600.0][seed % 3]
    x = np.where(r.random((B, K)) < 0.3, np.round(x), x)  # ties
    length = r.choice([0.5, 4.0, 12.0, 30.0], (B, K)) * r.random((B, K)) + 0.1
    lane = r.integers(0, 2, (B, K)).astype(np.int8)
    active = r.random((B, K)) < 0.8
    d = [0.0, 1.0, 2.5][seed % 3]
    hit, crashed = dynamics.collisions(sort_order(x, lane, active, 150.0), x, length, lane,
                                       active, d)
    expected = _all_pairs(x, length, lane, active, d)
    np.testing.assert_array_equal(hit, expected.any(axis=1))
    assert crashed is not None
    np.testing.assert_array_equal(crashed, expected)


def test_bits_few_matches_numpy_path():
    r = np.random.default_rng(0)
    keys = r.integers(0, 2**64 - 1, size=64, dtype=np.uint64, endpoint=True)
    many = rng.bits(keys[:, None], rng.DECEL_NOISE, np.arange(64)[:, None], np.arange(20)[None])
    for n in range(1, 6):
        rows = r.integers(0, 64, n)
        cols = r.integers(0, 20, n)
        got = rng.bits(keys[rows], rng.DECEL_NOISE, rows.astype(np.int32), cols)
        np.testing.assert_array_equal(got, many[rows, cols])
    assert rng.bits(keys[5], rng.DECEL_NOISE, 5, 7) == many[5, 7]
    assert rng.bits(keys[5], rng.DECEL_NOISE, 5, 7).shape == ()


@pytest.mark.parametrize("n", [0, 1, 2, 5, 8])
def test_one_env_draws_match_batched_draws(n):
    """``rng.normal_one`` / ``geometric_one`` (Python ints, one env's step) against the numpy
    paths of ``rng.normal`` / ``rng.geometric`` on the same (key, step, slots)."""
    r = np.random.default_rng(n)
    for _ in range(50):
        key, step = rng.keys_from_generator(r, 1), int(r.integers(0, 400))
        slots = np.sort(r.choice(20, n, replace=False))
        keys, steps = np.repeat(key, n), np.full(n, step, dtype=np.int32)
        want = rng.to_normal(rng.bits(keys, rng.DECEL_NOISE, steps, slots))  # numpy Box-Muller
        got = rng.normal_one(int(key[0]), rng.DECEL_NOISE, step, slots.tolist())
        assert got.shape == (n,) and got.tobytes() == want.tobytes()
        assert got.tobytes() == rng.normal(keys, rng.DECEL_NOISE, steps, slots).tobytes()
        u = rng.uniform_open0(keys, rng.REACTION, steps, slots)
        for p in (0.087, 0.5, 1.0):
            want_g = (
                np.maximum(np.ceil(np.log(u) / np.log1p(-p)), 1.0).astype(np.int32)
                if p < 1.0
                else np.ones(n, dtype=np.int32)
            )
            got_g = rng.geometric_one(int(key[0]), rng.REACTION, step, slots.tolist(), p)
            assert got_g.dtype == want_g.dtype and got_g.tobytes() == want_g.tobytes()


@pytest.mark.parametrize("overrides", [{}, {"rho": 0.5}, {"car_following": "idm"}])
def test_one_env_step_matches_batched_step(overrides):
    """``core.step`` at B = 1 (scalar draws, the count-based collision flag) gives row ``i`` of
    the same episodes stepped as one batch, and ``observation.local`` at B = 1 (no row
    offsets) row ``i`` of the batched one."""
    params = core.make_params("paper", **overrides)
    B = 24
    r = np.random.default_rng(7)
    batch = core.sample(params, core.keys_from_seeds(np.arange(B) + 50))
    ones = [take(batch, [i]) for i in range(B)]
    for _ in range(40):
        u = r.random((B, params.K + 1))
        u[~core.observation.action_mask(batch)] = -1.0
        instr = core.central_instructions(batch, u.argmax(axis=1))
        batch, res = core.step(batch, instr, params)
        local = core.observation.local(batch, params)
        for i in range(B):
            ones[i], res1 = core.step(ones[i], instr[[i]], params)
            assert ones[i].__dict__.keys() == set(FIELDS)
            for name in FIELDS:
                a, b = getattr(ones[i], name), getattr(batch, name)[[i]]
                assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
            for name in ("reward", "collision", "instructed", "terminated", "truncated"):
                a, b = getattr(res1, name), getattr(res, name)[[i]]
                assert a.tobytes() == b.tobytes(), name
            assert core.observation.local(ones[i], params).tobytes() == local[[i]].tobytes()
