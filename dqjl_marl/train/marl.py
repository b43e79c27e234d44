"""Decentralized multi-agent learners over the PettingZoo env (TorchRL recipes): the family's
entry points.

Five learners with parameter sharing across agents, each a trainer class with its own recipe
schema (:mod:`~dqjl_marl.train.marl_config`):

- ``iql``, ``vdn``, ``qmix``: :mod:`~dqjl_marl.train.marl_value` (replay, epsilon-greedy,
  ``DQNLoss`` / ``QMixerLoss``);
- ``mappo``, ``ippo``: :mod:`~dqjl_marl.train.marl_ppo` (``ClipPPOLoss`` + GAE);
- what they share: :mod:`~dqjl_marl.train.marl_base` (env step, checkpoints, evaluation) and
  :mod:`~dqjl_marl.train.marl_common` (env, shared network, :class:`MarlPolicy`).

The run folder is every trainer's (:mod:`dqjl_marl.train.base`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dqjl_marl.config import ConfigError
from dqjl_marl.core.params import Params
from dqjl_marl.runs import read_run_config, read_run_mapping
from dqjl_marl.train.marl_base import MarlTrainer
from dqjl_marl.train.marl_common import (  # noqa: F401 (re-exported)
    GROUP,
    MarlPolicy,
    make_env,
    masked_mean,
    obs_dim,
    observation_scales,
)
from dqjl_marl.train.marl_config import MarlConfig
from dqjl_marl.train.marl_ppo import IPPOTrainer, MAPPOTrainer
from dqjl_marl.train.marl_value import IQLTrainer, QMIXTrainer, VDNTrainer
from dqjl_marl.train.resume import resume_with

TRAINERS: dict[str, type[MarlTrainer]] = {
    "iql": IQLTrainer, "vdn": VDNTrainer, "qmix": QMIXTrainer, "mappo": MAPPOTrainer,
    "ippo": IPPOTrainer,
}
"""The trainer of each learner (:data:`dqjl_marl.train.registry.ALGORITHMS` names them)."""


def trainer_class(learner: str) -> type[MarlTrainer]:
    try:
        return TRAINERS[learner]
    except KeyError:
        raise ConfigError(f"config key 'learner' = {learner!r} is invalid; valid: "
                          f"{', '.join(TRAINERS)}") from None


def build_models(cfg: MarlConfig, params: Params, action_spec, net=None) -> dict[str, Any]:
    """The learner's TensorDict modules (see :meth:`MarlTrainer.build_models`)."""
    return trainer_class(cfg.learner).build_models(cfg, params, action_spec, net)


def build_loss(cfg: MarlConfig, params: Params, models: dict[str, Any]):
    """``(loss_module, target_updater or None)`` of the learner."""
    return trainer_class(cfg.learner).build_loss(cfg, params, models)


def load_run_config(run_dir: Path) -> MarlConfig:
    """The resolved config of a multi-agent run folder (strict, as its learner's schema)."""
    learner = read_run_mapping(run_dir).get("learner")
    return read_run_config(run_dir, trainer_class(learner).CONFIG)


def load_policy(run_dir: str | Path, checkpoint: str = "best") -> MarlPolicy:
    """The greedy :class:`MarlPolicy` of a MARL run folder, named ``<learner>@<run-folder>``."""
    return trainer_class(load_run_config(run_dir).learner).load_policy(run_dir, checkpoint)


load_marl_policy = load_policy


def make_trainer(cfg: MarlConfig, run_dir: Path | None = None,
                 resume: bool = False) -> MarlTrainer:
    """The trainer of ``cfg``'s learner."""
    return trainer_class(cfg.learner)(cfg, run_dir, resume=resume)


def train(cfg: MarlConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Train from scratch; returns ``{"summary", "eval"}``."""
    return make_trainer(cfg, run_dir).run()


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue ``run_dir`` from its last checkpoint (optionally with a larger budget)."""
    learner = read_run_mapping(run_dir).get("learner")
    cls = trainer_class(learner)
    return resume_with(cls, cls.CONFIG, run_dir, overrides)
