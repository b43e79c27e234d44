"""Gymnasium and PettingZoo shells over :mod:`dqjl_marl.core`.

Importing this package registers ``dqjl/Central-v0`` with Gymnasium (it imports gymnasium, but
not the env module itself, pettingzoo or matplotlib)::

    import gymnasium as gym
    import dqjl_marl.envs

    env = gym.make("dqjl/Central-v0", preset="paper")

or, without the import, ``gym.make("dqjl_marl.envs:dqjl/Central-v0")``. The PettingZoo env is
the module :mod:`dqjl_marl.envs.parallel`, also reachable as ``dqjl_marl.envs.dqjl_v0``
(PettingZoo's naming): ``dqjl_v0.parallel_env()``, ``dqjl_v0.env()``, ``dqjl_v0.raw_env()``.
``gymnasium.make_vec("dqjl/Central-v0", num_envs=N, vectorization_mode="vector_entry_point")``
gives :class:`~dqjl_marl.envs.vector.CentralVectorEnv` (N envs in one core batch). The batched
multi-agent TorchRL env is ``DQJLMultiAgentEnv`` (:mod:`dqjl_marl.envs.torchrl_marl`, imports
torch). ``CentralEnv``, ``CentralVectorEnv``, ``DQJLParallelEnv`` and ``DQJLMultiAgentEnv`` are
imported on first access.
"""

from __future__ import annotations

import importlib
from typing import Any

from gymnasium.envs.registration import register, registry

CENTRAL_ID = "dqjl/Central-v0"

if CENTRAL_ID not in registry:
    register(
        id=CENTRAL_ID,
        entry_point="dqjl_marl.envs.central:CentralEnv",
        # gymnasium.make_vec(CENTRAL_ID, num_envs=N, vectorization_mode="vector_entry_point"):
        # N envs stepped as one core batch (dqjl_marl.envs.vector)
        vector_entry_point="dqjl_marl.envs.vector:CentralVectorEnv",
        max_episode_steps=None,  # the env truncates at T_max itself
    )

_LAZY = {
    "CentralEnv": ("dqjl_marl.envs.central", "CentralEnv"),
    "DQJLParallelEnv": ("dqjl_marl.envs.parallel", "DQJLParallelEnv"),
    "DQJLMultiAgentEnv": ("dqjl_marl.envs.torchrl_marl", "DQJLMultiAgentEnv"),
    "CentralVectorEnv": ("dqjl_marl.envs.vector", "CentralVectorEnv"),
    "dqjl_v0": ("dqjl_marl.envs.parallel", None),
}

__all__ = [
    "CENTRAL_ID",
    "CentralEnv",
    "CentralVectorEnv",
    "DQJLMultiAgentEnv",
    "DQJLParallelEnv",
    "dqjl_v0",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        mod = importlib.import_module(module)
        return mod if attr is None else getattr(mod, attr)
    raise AttributeError(f"module 'dqjl_marl.envs' has no attribute {name!r}")
