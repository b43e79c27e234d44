"""Loading training recipes (``configs/train/*.yaml``): the names scripts and docs import.

:func:`load_config` reads a recipe strictly as the schema of the algorithm it names (see
:mod:`dqjl_marl.train.registry`): every key is required, unknown or missing keys are errors
naming the key and the file, and ``key=value`` overrides are validated the same way.
:func:`trainer_module` gives the trainer family's module (``train``, ``resume``) of a recipe or
run config mapping. The DQN family's schema is :class:`~dqjl_marl.train.dqn_config.TrainConfig`.
"""

from __future__ import annotations

from dqjl_marl.train.dqn_config import LoggerName, TrainConfig
from dqjl_marl.train.fields import check_env_overrides
from dqjl_marl.train.registry import load_config, recipe_path, trainer_module

__all__ = ["LoggerName", "TrainConfig", "check_env_overrides", "load_config", "recipe_path",
           "trainer_module"]
