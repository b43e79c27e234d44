"""The replay buffer's single-table layout: fields, wrap-around, checkpoint round trip."""

import numpy as np
import torch

from dqjl_marl.train.buffer import ReplayBuffer

K, A = 3, 4


def _transitions(n, seed):
    rng = np.random.default_rng(seed)
    return (
        rng.normal(size=(n, K, 6)).astype(np.float32),
        rng.integers(0, A, n),
        rng.normal(size=n),
        rng.normal(size=(n, K, 6)).astype(np.float32),
        rng.random((n, A)) < 0.5,
        rng.random(n) < 0.3,
    )


def test_fields_keep_values_and_dtypes_across_wrap_around():
    buf = ReplayBuffer(5, (K, 6), A, seed=0)
    for step in range(4):  # 4 x 2 transitions into 5 slots: wraps
        buf.add(*_transitions(2, step))
    assert len(buf) == 5 and buf.pos == 3
    last = _transitions(2, 3)
    rows = buf._fields(buf.data[[1, 2]])  # slots of the last add: 6 % 5, 7 % 5
    np.testing.assert_array_equal(rows["obs"].numpy(), last[0])
    np.testing.assert_array_equal(rows["action"].numpy(), last[1])
    np.testing.assert_array_equal(rows["reward"].numpy(), last[2].astype(np.float32))
    np.testing.assert_array_equal(rows["next_obs"].numpy(), last[3])
    np.testing.assert_array_equal(rows["next_mask"].numpy(), last[4])
    np.testing.assert_array_equal(rows["terminated"].numpy(), last[5].astype(np.float32))
    b = buf.sample(7)
    assert b["action"].dtype == torch.int64 and b["next_mask"].dtype == torch.bool
    assert b["obs"].shape == (7, K, 6) and b["reward"].shape == (7,)


def test_state_dict_round_trip_gives_the_same_batches():
    buf = ReplayBuffer(50, (K, 6), A, seed=3)
    buf.add(*_transitions(20, 0))
    buf.sample(4)
    sd = buf.state_dict()
    assert sd["obs"].shape == (20, K, 6) and sd["next_mask"].dtype == torch.bool
    assert sd["action"].dtype == torch.int64 and sd["terminated"].dtype == torch.float32
    other = ReplayBuffer(50, (K, 6), A, seed=99)
    other.load_state_dict(sd)
    for _ in range(3):
        b1, b2 = buf.sample(8), other.sample(8)
        for k in b1:
            assert torch.equal(b1[k], b2[k]), k
