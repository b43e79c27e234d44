"""Batch vs single episodes, and determinism: all randomness derives from the episode key."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dqjl_marl import core
from dqjl_marl.core.state import FIELDS


def n_examples(k: int) -> int:
    """``k`` examples under the default profile, scaled with ``HYPOTHESIS_PROFILE``."""
    return max(1, round(k * settings.default.max_examples / 25))


def instruction_plan(seed: int, steps: int, K: int, prob: float) -> np.ndarray:
    """A per-episode random instruction sequence ``(steps, K)``."""
    return np.random.default_rng(seed).random((steps, K)) < prob


def trajectory(params, state, plans):
    """Every state of the batch run, with row ``i`` following ``plans[i]``."""
    out = [state]
    t = 0
    while not state.done.all():
        instr = np.stack([p[t] for p in plans])
        state, _ = core.step(state, instr, params)
        out.append(state)
        t += 1
    return out


def assert_states_equal(a: core.State, b: core.State, msg: str = "") -> None:
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{msg}{name}")


@settings(max_examples=n_examples(8))
@given(
    preset=st.sampled_from(["paper", "realistic", "multi_agent_dqjl_code"]),
    seed=st.integers(0, 2**31),
    prob=st.sampled_from([0.01, 0.05, 0.2]),
)
def test_batch_equals_singles(preset, seed, prob):
    params = core.make_params(preset)
    B = 5
    seeds = np.arange(seed, seed + B)
    keys = core.keys_from_seeds(seeds)
    batch = core.sample(params, keys)  # n and v_b drawn per episode from the key
    steps = int(batch.t_max.max()) + 1
    plans = [instruction_plan(int(s), steps, params.K, prob) for s in seeds]
    traj = trajectory(params, batch, plans)
    for i in range(B):
        single = core.sample(params, keys[i : i + 1])
        assert_states_equal(single, core.take(batch, [i]), f"row {i} initial ")
        straj = trajectory(params, single, [plans[i]])
        for t, st_b in enumerate(traj):
            st_s = straj[min(t, len(straj) - 1)]  # the single run stops when its episode ends
            assert_states_equal(st_s, core.take(st_b, [i]), f"row {i} step {t} ")
    # metrics, too (the EMV completion runs on the sub-batch)
    mb = core.episode_metrics(traj[-1], params)
    for i in range(B):
        ms = core.episode_metrics(core.take(traj[-1], [i]), params)
        for k in core.METRICS:
            np.testing.assert_array_equal(ms[k], mb[k][i : i + 1], err_msg=k)


def test_batch_position_does_not_matter(paper):
    """The same episode as row 0 of one batch and row 3 of another, beside other episodes."""
    keys_a = core.keys_from_seeds([42, 1, 2, 3])
    keys_b = core.keys_from_seeds([7, 8, 9, 42])
    a = core.sample(paper, keys_a, n=np.array([10, 4, 5, 6]), v_b=np.array([5.0, 2, 3, 4]))
    b = core.sample(paper, keys_b, n=np.array([20, 19, 18, 10]), v_b=np.array([9.0, 8, 7, 5]))
    assert_states_equal(core.take(a, [0]), core.take(b, [3]))
    for _ in range(40):
        a, _ = core.step(a, a.real.copy(), paper)  # everybody yields: all random draws used
        b, _ = core.step(b, b.real.copy(), paper)
        assert_states_equal(core.take(a, [0]), core.take(b, [3]))


def test_same_key_same_trajectory_different_keys_differ(paper, helpers):
    spec = helpers.scenario([100.0, 80.0, 60.0, 90.0, 70.0], [0, 0, 0, 1, 1], v_b=6.0)
    runs = []
    for seeds in ([1, 1, 2], [1, 1, 2]):
        s = core.exact(paper, [spec] * 3, keys=core.keys_from_seeds(seeds))
        states, _ = helpers.run_episode(s, paper, lambda st, t: st.real.copy())
        runs.append(states)
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(runs[0], runs[1], strict=True):
        assert_states_equal(a, b)
    final = runs[0][-1]
    # rows 0 and 1 share a key: identical; row 2 has another key: different reactions/noise
    np.testing.assert_array_equal(final.x[0], final.x[1])
    assert not np.array_equal(final.instructed_at[0], final.instructed_at[2]) or not np.array_equal(
        final.x[0], final.x[2]
    )
    assert not np.array_equal(final.x[0], final.x[2])


def test_sample_determinism(paper):
    a = core.sample(paper, core.keys_from_seeds(np.arange(50)))
    b = core.sample(paper, core.keys_from_seeds(np.arange(50)))
    assert_states_equal(a, b)
    c = core.sample(paper, core.keys_from_seeds(np.arange(50, 100)))
    assert not np.array_equal(a.x, c.x)


def test_keys(paper):
    k = core.keys_from_seeds([0, 1, 2, 0])
    assert k.dtype == np.uint64 and k[0] == k[3] and len(set(k.tolist())) == 3
    assert core.keys_from_seeds(5) == core.keys_from_seeds([5])[0]
    g1 = core.keys_from_generator(np.random.default_rng(3), 4)
    g2 = core.keys_from_generator(np.random.default_rng(3), 4)
    np.testing.assert_array_equal(g1, g2)
    assert g1.dtype == np.uint64 and g1.shape == (4,)


def test_where_take_concat(paper):
    a = core.sample(paper, core.keys_from_seeds(np.arange(4)), n=5, v_b=5.0)
    b, _ = core.step(a, core.no_instructions(a), paper)
    w = core.where(np.array([True, False, True, False]), b, a)
    assert_states_equal(core.take(w, [0, 2]), core.take(b, [0, 2]))
    assert_states_equal(core.take(w, [1, 3]), core.take(a, [1, 3]))
    c = core.concat([core.take(a, [0, 1]), core.take(a, [2, 3])])
    assert_states_equal(c, a)


@pytest.mark.parametrize("B", [1, 3])
def test_state_not_modified_in_place(paper, B):
    s = core.sample(paper, core.keys_from_seeds(np.arange(B)), n=8, v_b=5.0)
    copies = {name: getattr(s, name).copy() for name in FIELDS}
    cur = s
    for _ in range(30):
        cur, _ = core.step(cur, cur.real.copy(), paper)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(s, name), copies[name], err_msg=name)
