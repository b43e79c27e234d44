"""The core's fast paths give the numbers of their plain counterparts, bit for bit.

- ``rollout_emv``'s closed-form continuation (``car_following: none``, no gap check) against
  stepping the whole dynamics on (``_rollout_by_steps``);
- ``emv_step_one`` (Python floats, a batch of one) against ``emv_step``;
- ``collisions``' per-vehicle crash mask (running extremes) against an all-pairs reading;
- ``rng.bits`` for a handful of numbers (Python ints) against its numpy path.
"""

from __future__ import annotations

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.core import dynamics, emv, rng
from dqjl_marl.core.state import sort_order, take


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
