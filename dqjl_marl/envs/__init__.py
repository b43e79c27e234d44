"""Gymnasium and PettingZoo shells over :mod:`dqjl_marl.core`.

Importing this package registers ``dqjl/Central-v0`` with Gymnasium (it imports gymnasium, but
not the env module itself, pettingzoo or matplotlib)::

    import gymnasium as gym
    import dqjl_marl.envs

    env = gym.make("dqjl/Central-v0", preset="paper")

or, without the import, ``gym.make("dqjl_marl.envs:dqjl/Central-v0")``. The PettingZoo env is
the module :mod:`dqjl_marl.envs.parallel`, also reachable as ``dqjl_marl.envs.dqjl_v0``
(PettingZoo's naming): ``dqjl_v0.parallel_env()``, ``dqjl_v0.env()``, ``dqjl_v0.raw_env()``.
``CentralEnv`` and ``DQJLParallelEnv`` are imported on first access.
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
        max_episode_steps=None,  # the env truncates at T_max itself
    )

_LAZY = {
    "CentralEnv": ("dqjl_marl.envs.central", "CentralEnv"),
    "DQJLParallelEnv": ("dqjl_marl.envs.parallel", "DQJLParallelEnv"),
    "dqjl_v0": ("dqjl_marl.envs.parallel", None),
}

__all__ = ["CENTRAL_ID", "CentralEnv", "DQJLParallelEnv", "dqjl_v0"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        mod = importlib.import_module(module)
        return mod if attr is None else getattr(mod, attr)
    raise AttributeError(f"module 'dqjl_marl.envs' has no attribute {name!r}")
