"""The native batched TorchRL env (and the Gymnasium env through GymWrapper)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from dqjl_marl import core
from dqjl_marl.envs.torchrl_env import DQJLTorchEnv


@pytest.mark.parametrize("preset", ["paper", "realistic"])
def test_check_env_specs_batched(preset):
    env = DQJLTorchEnv(preset, batch_size=3, seed=0)
    check_env_specs(env)


def test_shapes_and_mask():
    env = DQJLTorchEnv(batch_size=2, seed=1)
    td = env.reset()
    K = env.params.K
    assert td["observation"].shape == (2, K, 6) and td["observation"].dtype == torch.float32
    assert td["action_mask"].shape == (2, K + 1) and td["action_mask"].dtype == torch.bool
    assert td["action_mask"][:, K].all()


def test_seeded_envs_match_and_partial_reset():
    a, b = DQJLTorchEnv(batch_size=4, seed=7), DQJLTorchEnv(batch_size=4, seed=7)
    K = a.params.K
    ta, tb = a.reset(), b.reset()
    for _ in range(200):  # fixed actions: both envs must produce identical data
        ta["action"] = torch.full((4,), K)
        tb["action"] = torch.full((4,), K)
        sa, ta = a.step_and_maybe_reset(ta)
        sb, tb = b.step_and_maybe_reset(tb)
        assert torch.equal(sa["next", "observation"], sb["next", "observation"])
        assert not ta["done"].any()  # finished rows were reset
    other = DQJLTorchEnv(batch_size=4, seed=8).reset()
    assert not torch.equal(other["observation"], DQJLTorchEnv(batch_size=4, seed=7).reset()[
        "observation"])
    r = a.rollout(200, break_when_any_done=False)
    assert r["next", "done"].any()  # episodes ended and were reset inside the rollout


def test_reset_mask_only_resets_selected_rows():
    env = DQJLTorchEnv(batch_size=3, seed=2)
    td = env.reset()
    K = env.params.K
    td["action"] = torch.full((3,), K)
    td = env.step(td)["next"]
    before = env.state
    td.set("_reset", torch.tensor([[True], [False], [False]]))
    out = env.reset(td)
    assert np.array_equal(env.state.x[1:], before.x[1:])
    assert not np.array_equal(env.state.x[0], before.x[0])
    assert out["observation"].shape == (3, K, 6)


def test_masked_and_out_of_range_actions():
    env = DQJLTorchEnv(batch_size=1, seed=3)
    env.reset()
    K = env.params.K
    padding = int(np.flatnonzero(~env.state.real[0])[0]) if (~env.state.real[0]).any() else None
    if padding is not None:
        td = env.step(TensorDict({"action": torch.tensor([padding])}, [1]))
        assert not env.state.z.any()
        assert td["next", "reward"].shape == (1, 1)
    with pytest.raises(ValueError, match="out of range"):
        env.step(TensorDict({"action": torch.tensor([K + 1])}, [1]))


def test_matches_core_transition():
    env = DQJLTorchEnv(batch_size=2, seed=5)
    env.reset()
    s0 = env.state
    K = env.params.K
    td = env.step(TensorDict({"action": torch.tensor([0, K])}, [2]))
    s1, res = core.step(s0, core.central_instructions(s0, np.array([0, K])), env.params)
    assert np.allclose(td["next", "reward"].numpy()[:, 0], res.reward)
    assert np.array_equal(td["next", "observation"].numpy(), core.observation.central(s1))


def test_gym_wrapper_check_env_specs():
    import gymnasium
    from torchrl.envs import GymWrapper

    import dqjl_marl.envs  # noqa: F401 - registers dqjl/Central-v0

    env = GymWrapper(gymnasium.make("dqjl/Central-v0"))
    check_env_specs(env)
    td = env.rollout(20)
    assert td["next", "reward"].shape[-1] == 1
