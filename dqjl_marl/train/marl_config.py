"""The multi-agent recipe schemas (``configs/train/marl_*.yaml``), one per learner, loaded
strictly by :func:`dqjl_marl.train.registry.load_config`.

:class:`MarlConfig` holds the keys of all five learners; :class:`IQLConfig`, :class:`VDNConfig`
and :class:`QMIXConfig` add the replay and epsilon-greedy keys of the value-based learners (and
their own: ``double_dqn``, ``mixer_embed_dim``), :class:`PPOConfig` the keys of MAPPO and IPPO.
Every key of a schema is required and unknown keys are errors naming the key and the file, as
for the centralized :class:`~dqjl_marl.train.dqn_config.TrainConfig`.

Until the schemas were split one schema covered the five learners, and every recipe and run
folder carried the keys of both families. Such a file still loads: each schema ignores the keys
of the other learners (``IGNORED_KEYS``, see :func:`dqjl_marl.config.ignored_keys`), which had
no effect on it then either.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, ClassVar, Literal

from dqjl_marl.config import field_checker
from dqjl_marl.train.fields import check_replay_fields, check_run_fields

LearnerName = Literal["iql", "vdn", "qmix", "mappo", "ippo"]
VALUE_LEARNERS = ("iql", "vdn", "qmix")
PPO_LEARNERS = ("mappo", "ippo")


@dataclass(frozen=True)
class MarlConfig:
    """The keys of every decentralized multi-agent recipe (see ``configs/train/marl_qmix.yaml``);
    a recipe is one of the subclasses."""

    IGNORED_KEYS: ClassVar[frozenset[str]] = frozenset()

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
    # run --------------------------------------------------------------------------------------
    eval_suite: str
    eval_episodes: int
    checkpoint_every: int
    best_window: int
    threads: int
    logger: Literal["csv", "tensorboard"]
    out_dir: str
    progress: bool

    def __post_init__(self) -> None:
        need = check_run_fields(self)
        need(self.num_envs >= 1, "num_envs", ">= 1")
        need(self.env_backend == "batched" or self.num_envs == 1, "num_envs",
             "1 with env_backend: pettingzoo (one PettingZoo env)")

    @property
    def variant(self) -> str:
        """The learner (run folders are named ``<scenario>__<variant>__s<seed>__<utc>``)."""
        return self.learner

    @property
    def value_based(self) -> bool:
        return self.learner in VALUE_LEARNERS


@dataclass(frozen=True)
class ValueConfig(MarlConfig):
    """The keys of the value-based learners (replay, epsilon-greedy, target network)."""

    learner: Literal["iql", "vdn", "qmix"]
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
    loss_log_every: int
    """Log the mean loss every this many gradient steps."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_replay_fields(self)
        need = field_checker(self)
        need(self.train_every >= 1, "train_every", ">= 1")
        need(self.updates_per_train >= 0, "updates_per_train", ">= 0")


@dataclass(frozen=True)
class IQLConfig(ValueConfig):
    """Independent Q-learning (``configs/train/marl_iql.yaml``)."""

    learner: Literal["iql"]
    double_dqn: bool
    """``DQNLoss(double_dqn=...)``."""


@dataclass(frozen=True)
class VDNConfig(ValueConfig):
    """VDN (``configs/train/marl_vdn.yaml``): the value-based keys only."""

    learner: Literal["vdn"]


@dataclass(frozen=True)
class QMIXConfig(ValueConfig):
    """QMIX (``configs/train/marl_qmix.yaml``)."""

    learner: Literal["qmix"]
    mixer_embed_dim: int
    """``QMixer(mixing_embed_dim=...)``."""

    def __post_init__(self) -> None:
        super().__post_init__()
        need = field_checker(self)
        need(self.mixer_embed_dim >= 1, "mixer_embed_dim", ">= 1")


@dataclass(frozen=True)
class PPOConfig(MarlConfig):
    """MAPPO and IPPO (``configs/train/marl_mappo.yaml``, ``marl_ippo.yaml``): clipped PPO."""

    learner: Literal["mappo", "ippo"]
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

    def __post_init__(self) -> None:
        super().__post_init__()
        need = field_checker(self)
        need(self.episodes_per_batch >= 1, "episodes_per_batch", ">= 1")
        need(self.ppo_epochs >= 1, "ppo_epochs", ">= 1")
        need(self.minibatch_size >= 1, "minibatch_size", ">= 1")
        need(0.0 < self.clip_epsilon < 1.0, "clip_epsilon", "in (0, 1)")
        need(0.0 <= self.gae_lambda <= 1.0, "gae_lambda", "in [0, 1]")
        need(self.entropy_coef >= 0, "entropy_coef", ">= 0")
        need(self.critic_coef >= 0, "critic_coef", ">= 0")


SCHEMAS: dict[str, type[MarlConfig]] = {
    "iql": IQLConfig, "vdn": VDNConfig, "qmix": QMIXConfig, "mappo": PPOConfig,
    "ippo": PPOConfig,
}
"""The schema of each learner."""


def _keys(cls: type) -> frozenset[str]:
    return frozenset(f.name for f in fields(cls))


ALL_KEYS = frozenset().union(*(_keys(c) for c in SCHEMAS.values()))
"""The keys of all five learners: the one schema before the split had exactly these."""
for _cls in (IQLConfig, VDNConfig, QMIXConfig, PPOConfig):
    _cls.IGNORED_KEYS = ALL_KEYS - _keys(_cls)
