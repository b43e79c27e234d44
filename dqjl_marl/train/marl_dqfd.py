"""The project's decentralized learning recipe: independent n-step Double Q-learning from
demonstrations with one shared per-agent network, on the batched multi-agent TorchRL env.

Every vehicle is an agent of :class:`dqjl_marl.envs.DQJLMultiAgentEnv` (``observation="global"``,
``reward="team"``, ``num_envs`` rows stepped as one core batch). One network, shared by all
agents (:mod:`dqjl_marl.train.agent_networks`), gives each agent its two values
``Q_i(continue), Q_i(yield)`` from its own observation; each agent acts on its own values. The
ingredients of the learning issue that carry over, each one a recipe key
(``configs/train/best_marl.yaml``) so that an ablation can remove it:

1. **Vectorised collection** (``num_envs``): the batched env.
2. **Multi-step targets** (``n_step``): per-agent n-step Double-DQN targets on the team reward
   (:class:`~dqjl_marl.train.agent_replay.AgentReplay`; an agent that departed bootstraps from
   the team's value).
3. **Safe exploration** (``explore``): an exploring agent draws uniformly among continue and,
   with ``safe``, yield only where ``safe_instructions`` would instruct it (``valid``: wherever
   its action mask allows a yield); epsilon per agent.
4. **Demonstrations** (``demo_transitions``, ``demo_ratio``, ``demo_loss``, ``margin``,
   ``margin_weight``, ``pretrain_updates``): a fixed replay of ``safe_sequential`` episodes in
   every batch, with a per-agent demonstration loss over the agent's valid actions: the
   large-margin loss (Hester et al. 2018) ``max_a [Q_i(a) + m 1(a != a_E)] - Q_i(a_E)``
   (``demo_loss: margin``) or the cross-entropy of the two values as logits (``ce``), and a
   pre-training phase on the demonstrations alone.
5. **DAgger labels** (``dagger_weight`` -> 0 over ``dagger_steps``): the same loss on the
   agent's own transitions, labelled with ``safe_instructions`` of the visited states.
6. **A network that fits the observation** (``network``): the relation network over vehicle
   rows, or a flat MLP over one agent's global observation.

Model selection (``best_by``): the ``best`` checkpoint is the one with the best mean training
return over the last ``best_window`` episodes (``train``), or the one whose greedy policy has the
best mean return on ``val_episodes`` fixed validation scenarios of the suite ``val_suite`` under
the run's scenario model, evaluated at every checkpoint (``val``; a collision's penalty is in
the return). Each validation is a row of ``validation.csv`` in the run folder.

At evaluation only the network acts (:class:`~dqjl_marl.train.agent_networks.AgentQPolicy`:
every live agent yields iff ``Q(yield) > Q(continue)``, masked by its action mask): no
demonstrator, label, shield or exploration. Rewards are multiplied by ``reward_scale`` inside
the learner only (the logged returns are the env's). The run folder, loop, logger, checkpoints,
resume and final evaluation are the trainer base's (:mod:`dqjl_marl.train.base`).
"""

from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.config import ConfigError, from_mapping, override, read_yaml, to_dict
from dqjl_marl.train import central_dqn as cdqn
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.agent_dqfd import (
    AgentDQfDUpdater,
    expert_yields,
    exploratory_yields,
    live_agents,
    make_network,
)
from dqjl_marl.train.agent_networks import AgentQPolicy, greedy_yields
from dqjl_marl.train.agent_replay import AgentReplay
from dqjl_marl.train.base import Trainer, checked_suite
from dqjl_marl.train.dqfd import check_shared_dqfd_fields, linear
from dqjl_marl.train.seeding import seed_everything

ALGORITHM = "marl_dqfd"
GROUP = "vehicle"


@dataclass(frozen=True)
class MarlDQfDConfig:
    """The decentralized learning recipe (see ``configs/train/best_marl.yaml``)."""

    recipe: str
    algorithm: Literal["marl_dqfd"]
    scenario: str
    env_overrides: Any
    seed: int
    episodes: int
    num_envs: int
    network: Literal["relation", "mlp"]
    embed_dim: int
    hidden: tuple[int, ...]
    n_step: int
    gamma: float
    reward_scale: float
    lr: float
    batch_size: int
    buffer_size: int
    learning_starts: int
    updates_per_step: int
    target_update: int
    grad_clip: float | None
    demo_policy: Literal["safe_sequential", "none"]
    demo_transitions: int
    demo_ratio: float
    demo_loss: Literal["margin", "ce"]
    margin: float
    margin_weight: float
    pretrain_updates: int
    dagger_weight: float
    dagger_steps: int
    explore: Literal["safe", "valid"]
    eps_start: float
    eps_end: float
    eps_steps: int
    eval_suite: str
    eval_episodes: int
    checkpoint_every: int
    best_by: Literal["train", "val"]
    best_window: int
    val_suite: str
    val_episodes: int
    loss_log_every: int
    threads: int
    device: str
    logger: Literal["csv", "tensorboard"]
    out_dir: str
    progress: bool

    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {
        "demo_loss": "margin", "best_by": "train", "val_suite": "train_dist", "val_episodes": 200}
    """The keys added after the first best_marl runs, with the values that give those runs'
    behaviour: a run folder written before them loads as that (:func:`load_run_config`)."""

    @property
    def variant(self) -> str:
        """Name in run folders and tables."""
        return ALGORITHM

    def __post_init__(self) -> None:
        need = check_shared_dqfd_fields(self)
        need(self.demo_policy != "none" or self.explore != "safe", "explore",
             "valid when demo_policy is none (safe exploration asks safe_sequential)")
        need(self.val_episodes >= 1 or self.best_by != "val", "val_episodes",
             ">= 1 when best_by is val")
        need(self.val_episodes >= 0, "val_episodes", ">= 0")


def is_marl_dqfd_mapping(data: Any) -> bool:
    """Whether a recipe or run config mapping belongs to this trainer."""
    return isinstance(data, dict) and data.get("algorithm") == ALGORITHM


def load_marl_dqfd_config(path: Path, overrides: dict[str, Any] | None = None, data=None):
    data = read_yaml(path) if data is None else data
    cfg = from_mapping(MarlDQfDConfig, data, source=str(path))
    if overrides:
        cfg = override(cfg, overrides, source="command-line overrides")
    return cfg



# The trainer ----------------------------------------------------------------------------------
class MarlDQfDTrainer(Trainer):
    """Train the decentralized learning recipe (see the module docstring); the run folder,
    loop, logger, checkpoint writer and final evaluation are the trainer base's.

    Args:
        cfg: the recipe.
        run_dir: the run folder; ``None`` picks :func:`~central_dqn.default_run_dir`.
        resume: continue from ``run_dir/checkpoints/last.pt``.
    """

    CHECKPOINT_FORMAT = "dqjl-marl-dqfd/1"
    EVAL_BASELINES = ("siren", "none", "safe_sequential")

    def __init__(self, cfg: MarlDQfDConfig, run_dir: Path | None = None, resume: bool = False):
        from dqjl_marl.envs.torchrl_marl import DQJLMultiAgentEnv

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.seeds = seed_everything(cfg.seed)
        self.device = torch.device(cfg.device)

        # env: the batched multi-agent TorchRL env, episode keys from the trainer's generator
        self.params = cdqn.scenario_params(cfg.scenario, cfg.env_overrides)
        self.env = DQJLMultiAgentEnv(self.params, batch_size=cfg.num_envs, seed=cfg.seed,
                                     observation="global", reward="team")
        self.reset_rng = self.seeds.generator("reset")
        self.env._rng = self.reset_rng
        self.td = None  # the env's current tensordict

        # model and loss --------------------------------------------------------------------
        self.model = make_network(cfg, self.params).to(self.device)
        self.updater = AgentDQfDUpdater(self.model, cfg, self.params, self.device)

        # buffers: the agents' own steps and the fixed demonstrations -------------------------
        K, B = self.params.K, cfg.num_envs
        self.buffer = AgentReplay(max(1, cfg.buffer_size // B), B, K, cfg.seed)
        self.demos = None
        if cfg.demo_transitions > 0:
            self.demos = AgentReplay(max(1, cfg.demo_transitions // B), B, K, cfg.seed + 1)

        # collector and counters --------------------------------------------------------------
        self.explore_rng = self.seeds.generator("explore")
        self.env_steps = 0
        self.episodes_done = 0
        self.pretrained = False
        self.val_offset = 0  # validation.csv's size when the last checkpoint was written
        self.loss_sum, self.loss_n = 0.0, 0
        self.recent = collections.deque(maxlen=cfg.best_window)
        self.best_score = -math.inf
        self.wall_s = 0.0
        self.collect_s = self.update_s = 0.0
        self._t0 = time.perf_counter()
        self._stop = False
        self.val_scenarios = self._validation_scenarios() if cfg.best_by == "val" else None
        self._open_run_folder(run_dir, resume)

    @property
    def state(self) -> core.State:
        """The env rows' core state (what the base class's helpers read)."""
        return self.env.state

    # --- demonstrations -------------------------------------------------------------------
    def _fill_demos(self) -> None:
        """Run ``safe_sequential`` on fresh training scenarios (their own key stream) until the
        demonstration replay is full; every agent's action is its label."""
        rng = self.seeds.generator("agent_demos")
        p, B = self.params, self.cfg.num_envs
        s = core.sample(p, core.keys_from_generator(rng, B))
        for _ in range(self.demos.T):
            e = expert_yields(s, p)
            s2, res = core.step(s, e, p)
            self.demos.add(**self._step_fields(s, e, e, res.reward, res.terminated, s2))
            if s2.done.any():
                s2 = core.where(s2.done, core.sample(p, core.keys_from_generator(rng, B)), s2)
            s = s2

    @staticmethod
    def _step_fields(s, action, expert, reward, terminated, s2) -> dict[str, np.ndarray]:
        obs = core.observation
        return {
            "obs": obs.central(s), "action": action, "live": live_agents(s),
            "can": obs.instructable(s), "expert": expert,
            "reward": np.asarray(reward, dtype=np.float32),
            "terminated": np.asarray(terminated, dtype=bool), "ended": s2.done.copy(),
            "next_obs": obs.central(s2), "next_live": live_agents(s2),
            "next_can": obs.instructable(s2),
        }

    def _pretrain(self) -> None:
        cfg = self.cfg
        if self.demos is not None:
            self._fill_demos()
            for _ in range(cfg.pretrain_updates):
                batch = self.demos.sample(cfg.batch_size, cfg.n_step, cfg.gamma)
                self._log_loss(self.updater.update(batch, cfg.batch_size), cfg.eps_start)
        self.pretrained = True

    def _log_loss(self, loss: float, eps: float) -> None:
        self.loss_sum += loss
        self.loss_n += 1
        if self.updater.n_updates % self.cfg.loss_log_every == 0:
            self.log.loss(self.episodes_done, self.env_steps, self.updater.n_updates,
                          eps, self.loss_sum / self.loss_n, self._wall())
            self.loss_sum, self.loss_n = 0.0, 0

    # --- one iteration: a batched env step of every agent, then the updates ------------------
    def _actions(self, s: core.State, eps: float) -> tuple[np.ndarray, np.ndarray]:
        """``(B, K)`` behaviour actions (per-agent epsilon-greedy, exploration as ``explore``)
        and the demonstrator's labels of ``s``."""
        cfg = self.cfg
        can = core.observation.instructable(s)
        if cfg.demo_policy != "none":
            expert = expert_yields(s, self.params)
        else:
            expert = np.zeros_like(can)
        with torch.no_grad():
            q = self.model(torch.from_numpy(core.observation.central(s)).to(self.device)).cpu()
        act = greedy_yields(q, torch.from_numpy(can)).numpy()
        explores = self.explore_rng.random(can.shape) < eps
        rand = exploratory_yields(cfg.explore, can, expert, self.explore_rng)
        return np.where(explores, rand, act), expert

    def _collect_and_update(self) -> None:
        from torchrl.envs.utils import step_mdp

        cfg = self.cfg
        if not self.pretrained:
            self._pretrain()
        t_collect = time.perf_counter()
        if self.td is None:
            self.td = self.env.reset()
        s = self.env.state
        eps = linear(cfg.eps_start, cfg.eps_end, cfg.eps_steps, self.env_steps)
        act, expert = self._actions(s, eps)
        td = self.td
        td.set((GROUP, "action"), torch.from_numpy(act.astype(np.int64)))
        td = self.env.step(td)
        s2 = self.env.state  # finished rows hold their final state until the reset
        r = td["next", GROUP, "reward"].squeeze(-1)
        m = td[GROUP, "mask"].to(r.dtype)
        team = ((r * m).sum(-1) / m.sum(-1).clamp(min=1.0)).numpy()
        term = td["next", "terminated"].reshape(-1).numpy()
        self.buffer.add(**self._step_fields(s, act, expert, team, term, s2))
        self.env_steps += cfg.num_envs
        done = s2.done
        nxt = step_mdp(td, exclude_action=True)
        if done.any():
            self._log_finished(s2, eps)
            nxt["_reset"] = td["next", "done"]
            nxt = self.env.reset(nxt)
        self.td = nxt
        t_update = time.perf_counter()
        self.collect_s += t_update - t_collect
        if self.env_steps >= cfg.learning_starts:
            n_demo = round(cfg.batch_size * cfg.demo_ratio) if self.demos else 0
            dag = linear(cfg.dagger_weight, 0.0, cfg.dagger_steps, self.env_steps)
            for _ in range(cfg.updates_per_step):
                batch = self.buffer.sample(cfg.batch_size - n_demo, cfg.n_step, cfg.gamma)
                if n_demo:
                    d = self.demos.sample(n_demo, cfg.n_step, cfg.gamma)
                    batch = {k: torch.cat([batch[k], d[k]]) for k in batch}
                self._log_loss(self.updater.update(batch, n_demo, dag), eps)
        self.update_s += time.perf_counter() - t_update

    # --- model selection on validation scenarios -------------------------------------------
    def _validation_scenarios(self) -> core.State:
        """The first ``val_episodes`` scenarios of ``val_suite`` under the run's model."""
        suite = checked_suite(self.cfg, "val_suite", "val_episodes", 1)
        return suite.build(np.arange(self.cfg.val_episodes), params=self.params)

    def validate(self) -> dict[str, float]:
        """The greedy policy's mean return, collision rate and EMV passing time on the
        validation scenarios (no exploration, label or shield)."""
        import copy

        from dqjl_marl.policies import rollout

        policy = AgentQPolicy(copy.deepcopy(self.model).cpu())
        _, m, _ = rollout(self.params, policy, self.val_scenarios)
        return {"val_return": float(m["return"].mean()),
                "val_collisions": float(m["collided"].mean()),
                "val_emv_passing_time": float(np.nanmean(m["emv_passing_time"]))
                if np.isfinite(m["emv_passing_time"]).any() else math.nan}

    def save_checkpoint(self) -> None:
        """As the base's, but with ``best_by: val`` the score is the validation return of the
        current network (one row of ``validation.csv`` per checkpoint)."""
        if self.cfg.best_by != "val":
            super().save_checkpoint()
            return
        val = self.validate()
        score = val["val_return"]
        improved = score > self.best_score
        path = self.run_dir / "validation.csv"
        row = {"episodes": self.episodes_done, "env_steps": self.env_steps,
               "updates": self.updater.n_updates, **val, "best": improved}
        with path.open("a") as fh:
            if fh.tell() == 0:
                fh.write(",".join(row) + "\n")
            fh.write(",".join(str(v) for v in row.values()) + "\n")
            self.val_offset = fh.tell()
        self._save_scored(score)

    # --- checkpoints ----------------------------------------------------------------------
    def _payload(self, metrics_offset: int) -> dict[str, Any]:
        state = None if self.env.state is None else cdqn.state_to_dict(self.env.state)
        return {
            "config": to_dict(self.cfg),
            "model": self.model.state_dict(),
            "updater": self.updater.state_dict(),
            "buffer": self.buffer.state_dict(),
            "demos": None if self.demos is None else self.demos.state_dict(),
            "env_state": None if state is None else ckpt.to_plain(state),
            "rng": {"reset": self.reset_rng.bit_generator.state,
                    "explore": self.explore_rng.bit_generator.state,
                    "torch": torch.get_rng_state()},
            "counters": {
                "env_steps": self.env_steps, "episodes_done": self.episodes_done,
                "loss_sum": self.loss_sum, "loss_n": self.loss_n,
                "recent": list(self.recent), "best_score": self.best_score,
                "wall_s": self.wall_s, "pretrained": self.pretrained,
                "val_offset": self.val_offset,
            },
            "metrics_offset": metrics_offset,
        }

    def _restore_learner(self, data: dict[str, Any]) -> None:
        self.model.load_state_dict(data["model"])
        self.updater.load_state_dict(data["updater"])
        self.buffer.load_state_dict(data["buffer"])
        if self.demos is not None:
            self.demos.load_state_dict(data["demos"])
        self.reset_rng.bit_generator.state = data["rng"]["reset"]
        self.explore_rng.bit_generator.state = data["rng"]["explore"]
        if data["env_state"] is not None:
            state = core.State(**{k: ckpt.as_numpy(v) for k, v in data["env_state"].items()})
            self.td = self.env.set_core_state(state)
        torch.set_rng_state(data["rng"]["torch"])
        self.pretrained = bool(data["counters"]["pretrained"])
        # A kill between a validation row and its checkpoint leaves a row the resumed run
        # writes again: cut validation.csv back to what the checkpoint saw (older checkpoints
        # did not record it).
        offset = data["counters"].get("val_offset")
        path = self.run_dir / "validation.csv"
        if offset is not None and path.is_file() and path.stat().st_size > offset:
            with path.open("r+") as fh:
                fh.truncate(offset)
        self.val_offset = 0 if offset is None else int(offset)

    # --- the end: the final evaluation also runs the demonstrator ---------------------------
    def _eval_name(self) -> str:
        return f"{self.cfg.recipe}_{self.cfg.variant}@{self.run_dir.name}"

    def _eval_policy(self, name: str) -> AgentQPolicy:
        self.model.cpu()
        return AgentQPolicy(self.model, name=name)


# Entry points ---------------------------------------------------------------------------------
LEGACY_DEFAULTS = MarlDQfDConfig.LEGACY_DEFAULTS


def load_run_config(run_dir: Path) -> MarlDQfDConfig:
    """A run folder's config; one written before :data:`LEGACY_DEFAULTS`'s keys existed gets
    them (its checkpoints load and evaluate as trained)."""
    from dqjl_marl.runs import read_run_config

    return read_run_config(run_dir, MarlDQfDConfig)


def load_model(run_dir: str | Path, checkpoint: str = "best"):
    """``(network, config, params)`` of a run's checkpoint (on the CPU)."""
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    params = cdqn.scenario_params(cfg.scenario, cfg.env_overrides)
    path = run_dir / "checkpoints" / f"{checkpoint}.pt"
    data = ckpt.load(path, MarlDQfDTrainer.CHECKPOINT_FORMAT)
    torch.set_num_threads(cfg.threads)
    model = make_network(cfg, params)
    return ckpt.load_weights(model, data, path), cfg, params


def load_policy(run_dir: str | Path, checkpoint: str = "best") -> AgentQPolicy:
    """The greedy decentralized policy of a run, named ``<recipe>_marl_dqfd@<run-folder>``."""
    model, cfg, _ = load_model(run_dir, checkpoint)
    return AgentQPolicy(model, name=f"{cfg.recipe}_{cfg.variant}@{Path(run_dir).name}")


def train(cfg: MarlDQfDConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Train from scratch; returns ``{"summary", "eval"}``."""
    return MarlDQfDTrainer(cfg, run_dir).run()


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue ``run_dir`` from its last checkpoint."""
    return cdqn.resume_with(MarlDQfDTrainer, MarlDQfDConfig, run_dir, overrides)


__all__ = ["ConfigError", "MarlDQfDConfig", "MarlDQfDTrainer", "load_model", "load_policy",
           "resume", "train"]
