"""The DQN family's recipe schema (``configs/train/paper_*.yaml``, ``fast_*.yaml``), loaded
strictly by :func:`dqjl_marl.train.registry.load_config`.

Every key is required in a recipe file (unknown or missing keys are errors naming the key and the
file); ``key=value`` overrides on the command line are validated the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from dqjl_marl.train.fields import check_replay_fields, check_run_fields

LoggerName = Literal["csv", "tensorboard"]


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
        need = check_run_fields(self)
        check_replay_fields(self)
        need(self.num_envs >= 1, "num_envs", ">= 1")
        need(self.updates_per_step >= 0, "updates_per_step", ">= 0")
