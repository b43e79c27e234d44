"""The training recipe schema: one frozen dataclass, loaded strictly from ``configs/train/*.yaml``.

Every key is required in a recipe file (unknown or missing keys are errors naming the key and the
file); ``key=value`` overrides on the command line are validated the same way.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from dqjl_marl.config import (
    ConfigError,
    config_dir,
    field_checker,
    from_mapping,
    override,
    read_yaml,
)

LoggerName = Literal["csv", "tensorboard"]


def check_env_overrides(value: Any, key: str = "env_overrides") -> None:
    """``env_overrides`` must be a mapping of scenario parameter names to values."""
    if not isinstance(value, Mapping) or not all(isinstance(k, str) for k in value):
        raise ConfigError(
            f"config key {key!r} = {value!r} is invalid; valid: a mapping of scenario "
            "parameter overrides, e.g. {rho: 0.5} (or {})"
        )


@dataclass(frozen=True)
class TrainConfig:
    """A centralized DQN-family training recipe (see ``configs/train/paper_ddqn.yaml``)."""

    recipe: str
    """Recipe name (``paper``, ``fast``, ...): shown in tables and figures."""
    variant: Literal["dqn", "ddqn", "dueling", "d3qn"]
    scenario: str
    """Scenario preset name (``paper``, ``realistic``, ...) or a preset YAML path."""
    env_overrides: Any
    """Scenario parameter overrides (``{rho: 0.5}``; ``{}`` for none), for training and the final
    evaluation."""
    seed: int
    """Seeds the env episode keys, the exploration and torch (network init, replay sampling)."""
    episodes: int
    """Training budget: stop once this many episodes have finished."""
    num_envs: int
    """Batched environments stepped together (the paper: 1)."""
    updates_per_step: int
    """Gradient steps after each batched env step (the paper: 1 with one env)."""
    buffer_size: int
    """Replay capacity [transitions]."""
    batch_size: int
    learning_starts: int
    """Env transitions collected before the first gradient step (at least ``batch_size``)."""
    gamma: float
    lr: float
    """Adam learning rate."""
    eps_start: float
    eps_end: float
    eps_steps: int
    """Env transitions over which epsilon falls linearly from eps_start to eps_end."""
    target_update: int
    """Hard target-network update every this many gradient steps."""
    hidden: tuple[int, ...]
    """Hidden layer sizes of the MLP (the paper: [128, 256])."""
    loss: Literal["l2", "smooth_l1"]
    """TD loss (TorchRL ``DQNLoss`` loss_function)."""
    grad_clip: float | None
    """Max gradient norm, or null for none."""
    update_impl: Literal["fast", "torchrl"]
    """``fast``: the hand-written update and gradients (TorchRL's DQNLoss's numbers to float
    rounding, ~4x cheaper); ``torchrl``: DQNLoss + HardUpdate + tensordict batches."""
    eval_suite: str
    """Suite of the final evaluation (``heldout``: 500 fixed scenarios) or a suite YAML path."""
    eval_episodes: int
    """Scenarios of the suite used by the final evaluation (first ones); 0 skips it."""
    checkpoint_every: int
    """Write the ``last`` checkpoint (and maybe ``best``) every this many episodes."""
    best_window: int
    """``best`` = highest mean training return over the last this many episodes."""
    loss_log_every: int
    """Write the mean loss of every this many gradient steps to metrics.csv."""
    threads: int
    """torch.set_num_threads."""
    logger: LoggerName
    """``csv`` (metrics.csv only) or ``tensorboard`` (metrics.csv plus TensorBoard events)."""
    out_dir: str
    """Parent folder of run folders."""
    progress: bool
    """Show a tqdm bar."""

    def __post_init__(self) -> None:
        need = check_shared_fields(self)
        need(self.num_envs >= 1, "num_envs", ">= 1")
        need(self.updates_per_step >= 0, "updates_per_step", ">= 0")


def check_shared_fields(cfg: Any):
    """Check the fields both recipe schemas have (this one and
    :class:`~dqjl_marl.train.marl_config.MarlConfig`); returns the ``need`` checker for the
    schema's own fields."""
    need = field_checker(cfg)
    check_env_overrides(cfg.env_overrides)
    need(cfg.seed >= 0, "seed", "an integer >= 0")
    need(cfg.episodes >= 1, "episodes", ">= 1")
    need(cfg.buffer_size >= 1, "buffer_size", ">= 1")
    need(1 <= cfg.batch_size <= cfg.buffer_size, "batch_size", "in [1, buffer_size]")
    need(cfg.learning_starts >= cfg.batch_size, "learning_starts", ">= batch_size")
    need(0.0 <= cfg.gamma <= 1.0, "gamma", "in [0, 1]")
    need(cfg.lr > 0, "lr", "> 0")
    need(0.0 <= cfg.eps_end <= 1.0, "eps_end", "in [0, 1]")
    need(0.0 <= cfg.eps_start <= 1.0, "eps_start", "in [0, 1]")
    need(cfg.eps_steps >= 1, "eps_steps", ">= 1")
    need(cfg.target_update >= 1, "target_update", ">= 1")
    need(len(cfg.hidden) >= 1 and min(cfg.hidden) >= 1, "hidden", "non-empty, sizes >= 1")
    need(cfg.grad_clip is None or cfg.grad_clip > 0, "grad_clip", "null or > 0")
    need(cfg.eval_episodes >= 0, "eval_episodes", ">= 0")
    need(cfg.checkpoint_every >= 1, "checkpoint_every", ">= 1")
    need(cfg.best_window >= 1, "best_window", ">= 1")
    need(cfg.loss_log_every >= 1, "loss_log_every", ">= 1")
    need(cfg.threads >= 1, "threads", ">= 1")
    need(bool(cfg.out_dir), "out_dir", "a non-empty path")
    return need


def recipe_path(name_or_path: str | Path) -> Path:
    """``paper_ddqn`` -> the shipped recipe file; a path is returned as is."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")) or "/" in text:
        return Path(text)
    path = config_dir() / "train" / f"{text}.yaml"
    if not path.is_file():
        avail = sorted(p.stem for p in (config_dir() / "train").glob("*.yaml"))
        raise ConfigError(f"unknown training recipe {text!r}; available: {', '.join(avail)}")
    return path


def load_config(name_or_path: str | Path, overrides: dict[str, Any] | None = None):
    """Load a recipe strictly and apply ``key=value`` overrides (validated the same way).

    A recipe with a ``learner`` key is a multi-agent one and gives a
    :class:`~dqjl_marl.train.marl_config.MarlConfig`; one with ``algorithm: dqfd`` the
    learning recipe's :class:`~dqjl_marl.train.dqfd.DQfDConfig`; otherwise a
    :class:`TrainConfig`.
    """
    from dqjl_marl.train.marl_config import is_marl_mapping, load_marl_config

    path = recipe_path(name_or_path)
    data = read_yaml(path)
    if is_marl_mapping(data):
        return load_marl_config(path, overrides, data=data)
    if data.get("algorithm") == "dqfd":
        from dqjl_marl.train.dqfd import load_dqfd_config

        return load_dqfd_config(path, overrides, data=data)
    if data.get("algorithm") == "marl_dqfd":
        from dqjl_marl.train.marl_dqfd import load_marl_dqfd_config

        return load_marl_dqfd_config(path, overrides, data=data)
    cfg = from_mapping(TrainConfig, data, source=str(path))
    if overrides:
        cfg = override(cfg, overrides, source="command-line overrides")
    return cfg


def trainer_module(data: Mapping[str, Any]):
    """The trainer module (``train``/``resume``) of a recipe or run config mapping: the
    multi-agent one (``learner`` key), the learning recipe's (``algorithm: dqfd``) or the DQN
    family's."""
    from dqjl_marl.train.marl_config import is_marl_mapping

    if is_marl_mapping(data):
        from dqjl_marl.train import marl

        return marl
    if isinstance(data, Mapping) and data.get("algorithm") == "dqfd":
        from dqjl_marl.train import dqfd

        return dqfd
    if isinstance(data, Mapping) and data.get("algorithm") == "marl_dqfd":
        from dqjl_marl.train import marl_dqfd

        return marl_dqfd
    from dqjl_marl.train import central_dqn

    return central_dqn
