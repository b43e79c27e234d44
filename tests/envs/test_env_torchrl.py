"""TorchRL wrappers over the envs: PettingZooWrapper (agents leaving) and GymWrapper."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

try:
    import torch
    from torchrl.envs import GymWrapper, PettingZooWrapper
    from torchrl.envs.utils import check_env_specs
except ImportError as exc:  # pragma: no cover - torchrl is a runtime dependency
    pytest.skip(f"torchrl cannot be imported: {exc}", allow_module_level=True)

from _envs_util import SCENARIO

from dqjl_marl.envs import dqjl_v0
from dqjl_marl.envs.central import CentralEnv


def wrap(**kw):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "PettingZoo in TorchRL is tested")
        return PettingZooWrapper(
            dqjl_v0.parallel_env(**kw),
            categorical_actions=True,
            use_mask=True,
            done_on_any=False,
            return_state=True,
        )


@pytest.mark.parametrize("observation", ["local", "global"])
def test_pettingzoo_wrapper_check_env_specs(observation):
    env = wrap(observation=observation)
    env.set_seed(0)
    check_env_specs(env, seed=0)
    td = env.reset()
    K = 20
    assert td["vehicle", "observation"].shape[0] == K
    assert td["vehicle", "action_mask"].shape == (K, 2)
    assert td["state"].shape == (K, 6)


def test_pettingzoo_wrapper_rollout_survives_departures():
    env = wrap(complete_emv=False)
    env.set_seed(1)

    def policy(td):
        # continue everywhere: the front lane-0 vehicle departs mid-episode
        td["vehicle", "action"] = torch.zeros(20, dtype=torch.int64)
        return td

    # the exact scenario puts slot 0 at the end of the segment: it departs early
    td = env.reset(options={"scenario": SCENARIO})
    assert td["vehicle", "mask"][:5].all() and not td["vehicle", "mask"][5:].any()
    masks, dones = [], []
    for _ in range(400):
        td = policy(td)
        out = env.step(td)["next"]
        masks.append(out["vehicle", "mask"].clone())
        dones.append(bool(out["done"]))
        td = out
        if dones[-1]:
            break
    masks = torch.stack(masks)
    assert dones[-1] and not any(dones[:-1])
    # vehicle_0 left (mask False) before the end while others stayed
    left = np.flatnonzero(~masks[:, 0].numpy())
    assert left.size and left[0] < len(masks) - 1
    assert masks[left[0], 1:5].any()
    # and a random rollout through the TorchRL API runs to its end
    env.rollout(500, break_when_any_done=True)


def test_gym_wrapper_rollout():
    env = GymWrapper(CentralEnv(complete_emv=False))
    env.set_seed(0)
    td = env.rollout(50)
    assert td["observation"].shape[-2:] == (20, 6)
    assert td["next", "reward"].shape[-1] == 1


def test_partial_connectivity_through_torchrl():
    """rho < 1: PettingZooWrapper sees only connected vehicles as live agents, and the native
    batched env's mask never offers an unconnected vehicle."""
    from dqjl_marl import core
    from dqjl_marl.envs.torchrl_env import DQJLTorchEnv

    env = wrap(complete_emv=False, rho=0.5)
    env.set_seed(0)
    check_env_specs(env, seed=0)
    scen = {**SCENARIO, "connected": [True, False, True, False, True]}
    td = env.reset(options={"scenario": scen})
    conn = env._env._state.connected[0]
    assert td["vehicle", "mask"].numpy().tolist() == conn.tolist()
    env.rollout(300, break_when_any_done=True)

    tenv = DQJLTorchEnv(core.make_params("paper", rho=0.5), batch_size=16, seed=0)
    td = tenv.reset()
    for _ in range(30):
        s = tenv.state
        mask = td["action_mask"].numpy()
        assert not (mask[:, :-1] & s.unconnected).any()
        # the first valid slot where there is one (else nobody)
        td["action"] = torch.from_numpy(np.argmax(mask, axis=1))
        td = tenv.step(td)["next"]
        if td["done"].any():
            break
