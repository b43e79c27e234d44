"""The PettingZoo env's per-step shortcuts give what their plain counterparts give."""

from __future__ import annotations

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.envs import dqjl_v0
from dqjl_marl.envs.parallel import _yield_masks


def test_yield_masks_match_observation_yield_mask():
    params = core.make_params("paper", rho=0.5)
    r = np.random.default_rng(0)
    for seed in range(30):
        s = core.sample(params, core.keys_from_seeds([seed]))
        for _ in range(int(r.integers(0, 12))):
            instr = r.random((1, params.K)) < 0.2
            s, _ = core.step(s, instr, params)
        can, masks = _yield_masks(s, params.K)
        ymask = core.observation.yield_mask(s)[0]
        assert can.dtype == bool and np.array_equal(can, ymask[:, 1])
        assert masks.dtype == np.int8 and masks.tobytes() == ymask.astype(np.int8).tobytes()


def test_step_action_types_as_check_action():
    env = dqjl_v0.parallel_env()
    env.reset(seed=1)
    a, b = env.agents[:2]
    env.step({a: np.int64(1), b: np.array(0)})  # numpy integers go through check_action
    for bad in (True, 2, 1.0, "1"):
        with pytest.raises(ValueError, match="action of"):
            env.step({a: bad})
