"""The multi-agent recipe schema (``configs/train/marl_*.yaml``), loaded strictly.

A recipe with a ``learner`` key is a multi-agent recipe (:func:`is_marl_mapping`); every key is
required, unknown or missing keys are errors naming the key and the file, exactly as for the
centralized :class:`~dqjl_marl.train.config.TrainConfig`. Keys of the other learner family
(PPO keys in a value-based recipe and the reverse) are required too and ignored, so one schema
covers the five learners.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from dqjl_marl.config import from_mapping, override, read_yaml
from dqjl_marl.train.config import check_shared_fields

LearnerName = Literal["iql", "vdn", "qmix", "mappo", "ippo"]
VALUE_LEARNERS = ("iql", "vdn", "qmix")
PPO_LEARNERS = ("mappo", "ippo")


@dataclass(frozen=True)
class MarlConfig:
    """A decentralized multi-agent recipe (see ``configs/train/marl_qmix.yaml``)."""

    recipe: str
    """Recipe name shown in tables and figures (``marl``)."""
    learner: LearnerName
    """``iql`` | ``vdn`` | ``qmix`` (value-based) or ``mappo`` | ``ippo`` (clipped PPO)."""
    scenario: str
    """Scenario preset name or a preset YAML path."""
    env_overrides: Any
    """Scenario parameter overrides (``{rho: 0.5}``), for training and the final evaluation."""
    observation: Literal["local", "global"]
    """Per-agent observation (``local``: decentralized execution)."""
    reward: Literal["team", "individual"]
    """Per-agent reward of the PettingZoo env (VDN/QMIX train on the team reward either way)."""
    env_backend: Literal["batched", "pettingzoo"]
    """``batched``: ``num_envs`` rows of :class:`dqjl_marl.envs.DQJLMultiAgentEnv` stepped as
    one core batch (the fast path); ``pettingzoo``: one PettingZoo env through TorchRL's
    ``PettingZooWrapper`` (the reference path)."""
    num_envs: int
    """Parallel envs of the batched backend (must be 1 with ``pettingzoo``)."""
    seed: int
    episodes: int
    """Training budget [finished episodes]."""
    gamma: float
    lr: float
    hidden: tuple[int, ...]
    """Hidden layer sizes of the shared per-agent MLPs (TorchRL ``MultiAgentMLP``)."""
    grad_clip: float | None
    # value-based (iql, vdn, qmix) -------------------------------------------------------------
    buffer_size: int
    batch_size: int
    learning_starts: int
    train_every: int
    """Env steps between rounds of gradient steps."""
    updates_per_train: int
    eps_start: float
    eps_end: float
    eps_steps: int
    """Env steps of the linear epsilon decay."""
    target_update: int
    """Hard target update (TorchRL ``HardUpdate``) every this many gradient steps."""
    loss: Literal["l2", "smooth_l1"]
    double_dqn: bool
    """IQL only: ``DQNLoss(double_dqn=...)``."""
    mixer_embed_dim: int
    """QMIX only: ``QMixer(mixing_embed_dim=...)``."""
    # PPO (mappo, ippo) ------------------------------------------------------------------------
    episodes_per_batch: int
    """Whole episodes collected per PPO batch."""
    ppo_epochs: int
    minibatch_size: int
    """Transitions (env steps, all agents) per PPO minibatch."""
    clip_epsilon: float
    gae_lambda: float
    entropy_coef: float
    critic_coef: float
    actor_yield_bias: float
    """Added to the actor's initial yield logit (``-3``: P(yield) about 5% per step at the start
    instead of 50%; a uniform policy over 20 agents yields everybody into a collision)."""
    # run --------------------------------------------------------------------------------------
    eval_suite: str
    eval_episodes: int
    checkpoint_every: int
    best_window: int
    loss_log_every: int
    """Value-based: log the mean loss every this many gradient steps (PPO: every batch)."""
    threads: int
    logger: Literal["csv", "tensorboard"]
    out_dir: str
    progress: bool

    def __post_init__(self) -> None:
        need = check_shared_fields(self)
        need(self.num_envs >= 1, "num_envs", ">= 1")
        need(self.env_backend == "batched" or self.num_envs == 1, "num_envs",
             "1 with env_backend: pettingzoo (one PettingZoo env)")
        need(self.train_every >= 1, "train_every", ">= 1")
        need(self.updates_per_train >= 0, "updates_per_train", ">= 0")
        need(self.mixer_embed_dim >= 1, "mixer_embed_dim", ">= 1")
        need(self.episodes_per_batch >= 1, "episodes_per_batch", ">= 1")
        need(self.ppo_epochs >= 1, "ppo_epochs", ">= 1")
        need(self.minibatch_size >= 1, "minibatch_size", ">= 1")
        need(0.0 < self.clip_epsilon < 1.0, "clip_epsilon", "in (0, 1)")
        need(0.0 <= self.gae_lambda <= 1.0, "gae_lambda", "in [0, 1]")
        need(self.entropy_coef >= 0, "entropy_coef", ">= 0")
        need(self.critic_coef >= 0, "critic_coef", ">= 0")

    @property
    def variant(self) -> str:
        """The learner (run folders are named ``<scenario>__<variant>__s<seed>__<utc>``)."""
        return self.learner

    @property
    def value_based(self) -> bool:
        return self.learner in VALUE_LEARNERS


def is_marl_mapping(data: Mapping[str, Any]) -> bool:
    """A recipe or run config with a ``learner`` key is a multi-agent one."""
    return "learner" in data


def load_marl_config(
    path: str | Path, overrides: Mapping[str, Any] | None = None, data: Mapping | None = None
) -> MarlConfig:
    """Load a multi-agent recipe strictly and apply ``key=value`` overrides."""
    data = read_yaml(path) if data is None else data
    cfg = from_mapping(MarlConfig, data, source=str(path))
    if overrides:
        cfg = override(cfg, dict(overrides), source="command-line overrides")
    return cfg
