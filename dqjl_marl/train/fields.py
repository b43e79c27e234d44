"""Field checks that several recipe schemas share (imported by every schema module, which
import nothing else of :mod:`dqjl_marl.train`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from dqjl_marl.config import ConfigError, field_checker


def check_env_overrides(value: Any, key: str = "env_overrides") -> None:
    """``env_overrides`` must be a mapping of scenario parameter names to values."""
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ConfigError(
            f"config key {key!r} = {value!r} is invalid; valid: a mapping of scenario "
            "parameter overrides, e.g. {rho: 0.5} (or {})"
        )


def check_learner_fields(cfg: Any):
    """Check the keys the learning recipes share (dqfd, marl_dqfd, pqn): batched envs, set
    network width, reward scale, epsilon schedule, DAgger labels, loss log, device; returns the
    ``need`` checker."""
    need = field_checker(cfg)
    need(cfg.num_envs >= 1, "num_envs", ">= 1")
    need(cfg.embed_dim >= 4, "embed_dim", ">= 4")
    need(0.0 < cfg.reward_scale < math.inf, "reward_scale", "> 0 and finite")
    need(0.0 <= cfg.dagger_weight < math.inf, "dagger_weight", ">= 0 and finite")
    need(cfg.demo_policy != "none" or cfg.dagger_weight == 0.0, "dagger_weight",
         "0 when demo_policy is none")
    need(cfg.dagger_steps >= 1, "dagger_steps", ">= 1")
    need(0.0 <= cfg.eps_start <= 1.0, "eps_start", "in [0, 1]")
    need(0.0 <= cfg.eps_end <= 1.0, "eps_end", "in [0, 1]")
    need(cfg.eps_steps >= 1, "eps_steps", ">= 1")
    need(cfg.loss_log_every >= 1, "loss_log_every", ">= 1")
    need(cfg.device == "cpu" or cfg.device.startswith("cuda"), "device", "cpu or cuda[:N]")
    return need


def check_run_fields(cfg: Any):
    """Check the keys of every DQN-family and multi-agent recipe (scenario, budget, network,
    optimiser, run folder); returns the ``need`` checker for the schema's own keys."""
    need = field_checker(cfg)
    check_env_overrides(cfg.env_overrides)
    need(cfg.seed >= 0, "seed", "an integer >= 0")
    need(cfg.episodes >= 1, "episodes", ">= 1")
    need(0.0 <= cfg.gamma <= 1.0, "gamma", "in [0, 1]")
    need(cfg.lr > 0, "lr", "> 0")
    need(len(cfg.hidden) >= 1 and min(cfg.hidden) >= 1, "hidden", "non-empty, sizes >= 1")
    need(cfg.grad_clip is None or cfg.grad_clip > 0, "grad_clip", "null or > 0")
    need(cfg.eval_episodes >= 0, "eval_episodes", ">= 0")
    need(cfg.checkpoint_every >= 1, "checkpoint_every", ">= 1")
    need(cfg.best_window >= 1, "best_window", ">= 1")
    need(cfg.threads >= 1, "threads", ">= 1")
    need(bool(cfg.out_dir), "out_dir", "a non-empty path")
    return need


def check_replay_fields(cfg: Any) -> None:
    """Check the keys of the replay-based learners (DQN family, IQL, VDN, QMIX): the replay,
    epsilon-greedy exploration, the target network and the loss log."""
    need = field_checker(cfg)
    need(cfg.buffer_size >= 1, "buffer_size", ">= 1")
    need(1 <= cfg.batch_size <= cfg.buffer_size, "batch_size", "in [1, buffer_size]")
    need(cfg.learning_starts >= cfg.batch_size, "learning_starts", ">= batch_size")
    need(0.0 <= cfg.eps_end <= 1.0, "eps_end", "in [0, 1]")
    need(0.0 <= cfg.eps_start <= 1.0, "eps_start", "in [0, 1]")
    need(cfg.eps_steps >= 1, "eps_steps", ">= 1")
    need(cfg.target_update >= 1, "target_update", ">= 1")
    need(cfg.loss_log_every >= 1, "loss_log_every", ">= 1")
