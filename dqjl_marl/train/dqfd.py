"""The project's centralized learning recipe: n-step Double DQN from demonstrations (DQfD).

Reads top to bottom like :mod:`dqjl_marl.train.central_dqn` (env -> model -> loss -> buffers ->
collector -> loop) and reuses its loop, logger, checkpoint writer and final evaluation. What it
adds are the ingredients of the learning issue, each one switchable in the recipe
(``configs/train/best_central.yaml``) so that an ablation can remove it:

1. **Vectorised collection** (``num_envs``): the batched numpy core, finished rows replaced.
2. **Multi-step targets** (``n_step``): :class:`~dqjl_marl.train.seq_replay.SeqReplay`
   computes the n-step Double-DQN target at sampling time (a yield pays off only after the
   reaction delay, mean 11.5 steps).
3. **Safe exploration** (``explore``): the exploratory action is drawn among
   ``valid`` (every valid action), ``shield`` (what the rule shield passes: nobody or the
   ``safe_sequential`` action) or ``candidates`` (nobody, the ``safe_sequential`` action, or the
   rearmost uninstructed lane-0 vehicle: the planner's "pipelined pull-over"); and a
   **guided behaviour policy** (``guide_start`` -> 0 over ``guide_steps``): with that
   probability a whole step follows the demonstrator.
4. **Demonstrations** (``demo_transitions``, ``demo_ratio``, ``demo_loss``, ``margin``,
   ``margin_weight``, ``pretrain_updates``, ``dagger_weight``, ``dagger_steps``): a fixed
   replay of demonstrator episodes (Hester et al. 2018) sampled into every batch, with the
   large-margin loss ``max_a [Q(s, a) + m 1(a != a_E)] - Q(s, a_E)`` (or the masked
   cross-entropy of the Q-values, ``demo_loss: ce``) on it, a pre-training phase on the
   demonstrations alone, and DAgger: the agent's own transitions carry the demonstrator's
   action for the state, and the same loss applies to them with a weight that decays from
   ``dagger_weight`` to 0 over ``dagger_steps`` env transitions. The demonstrator
   (``demo_policy``) is ``safe_sequential`` or the Monte Carlo planner (:func:`make_teacher`,
   recipe ``distill_central``); with the planner, the ``shield`` and ``candidates``
   exploration sets hold the planner's action where they name the ``safe_sequential`` one.
5. **A network that fits the observation** (``network``): a relation network or an attention
   encoder over the vehicle rows (:mod:`dqjl_marl.train.set_networks`), or the paper's MLP; and
   the rows it reads (``observation``): the paper's ``central`` ``[x, y, v, z, b*, l]``, or
   ``reported``, which adds the flag a connected vehicle reports once its driver has reacted
   (what the planner teacher's ``belief=reported`` knows; docs/model.md §6); and, with the
   planner teacher, a learned **risk head** (``risk_head``, ``risk_tau``, ``risk_verify``,
   ``risk_observation``: the rows it reads; :mod:`dqjl_marl.train.risk_head`) trained on the
   teacher's rollouts, masking risky actions.

At evaluation only the greedy network acts (``QPolicy``: masked argmax over the valid actions):
no demonstrator, shield or guide is in the loop. Rewards are multiplied by ``reward_scale``
inside the learner only (the logged returns are the env's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.config import ConfigError, from_mapping, override, read_yaml
from dqjl_marl.core.observation import learner_observation
from dqjl_marl.train import central_dqn as cdqn
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.dqfd_learner import (  # noqa: F401 (re-exported)
    DQfDUpdater,
    _valid_mask,
    demo_loss,
    make_model,
    make_network,
    margin_loss,
    risk_heads_of,
)
from dqjl_marl.train.fields import check_env_overrides, check_learner_fields
from dqjl_marl.train.risk_head import RiskLearner, RiskReplay
from dqjl_marl.train.seeding import seed_everything
from dqjl_marl.train.seq_replay import SeqReplay
from dqjl_marl.train.teachers import (  # noqa: F401 (re-exported)
    EXPLORE_SETS,
    PLANNER_TEACHER,
    PlannerTeacher,
    check_teacher,
    demonstrator_actions,
    exploratory_actions,
    make_teacher,
    next_lane0_actions,
)

ALGORITHM = "dqfd"
DEMONSTRATORS = ("safe_sequential", "none")


def check_shared_dqfd_fields(cfg: Any):
    """Check the keys both learning recipes have (this one and the per-agent
    :class:`~dqjl_marl.train.marl_dqfd.MarlDQfDConfig`); returns the ``need`` checker for the
    schema's own keys."""
    from dqjl_marl.config import field_checker

    need = field_checker(cfg)
    need(cfg.seed >= 0, "seed", "an integer >= 0")
    check_env_overrides(cfg.env_overrides)
    need(cfg.episodes >= 1, "episodes", ">= 1")
    need(len(cfg.hidden) >= 1 and min(cfg.hidden) >= 1, "hidden", "non-empty, sizes >= 1")
    need(cfg.n_step >= 1, "n_step", ">= 1")
    need(0.0 <= cfg.gamma <= 1.0, "gamma", "in [0, 1]")
    need(0.0 < cfg.lr < math.inf, "lr", "> 0 and finite")
    need(cfg.batch_size >= 2, "batch_size", ">= 2")
    need(cfg.buffer_size >= cfg.num_envs, "buffer_size", ">= num_envs")
    need(cfg.learning_starts >= 0, "learning_starts", ">= 0")
    need(cfg.updates_per_step >= 0, "updates_per_step", ">= 0")
    need(cfg.target_update >= 1, "target_update", ">= 1")
    need(cfg.grad_clip is None or 0 < cfg.grad_clip < math.inf, "grad_clip",
         "null or > 0")
    need(cfg.demo_transitions >= 0, "demo_transitions", ">= 0")
    need(0.0 <= cfg.demo_ratio < 1.0, "demo_ratio", "in [0, 1)")
    need(cfg.demo_policy != "none" or cfg.demo_transitions == 0, "demo_transitions",
         "0 when demo_policy is none")
    need(cfg.demo_transitions > 0 or cfg.demo_ratio == 0.0, "demo_ratio",
         "0 when there are no demonstrations (demo_transitions: 0)")
    need(cfg.demo_transitions > 0 or cfg.pretrain_updates == 0, "pretrain_updates",
         "0 when there are no demonstrations")
    need(0.0 <= cfg.margin < math.inf, "margin", ">= 0 and finite")
    need(0.0 <= cfg.margin_weight < math.inf, "margin_weight", ">= 0 and finite")
    need(cfg.pretrain_updates >= 0, "pretrain_updates", ">= 0")
    need(cfg.eval_episodes >= 0, "eval_episodes", ">= 0")
    need(cfg.checkpoint_every >= 1, "checkpoint_every", ">= 1")
    need(cfg.best_window >= 1, "best_window", ">= 1")
    need(cfg.threads >= 1, "threads", ">= 1")
    need(bool(cfg.out_dir), "out_dir", "a non-empty path")
    check_learner_fields(cfg)  # last: a multi-key error names the same key as before
    return need


@dataclass(frozen=True)
class DQfDConfig:
    """The learning recipe (see ``configs/train/best_central.yaml`` for every key)."""

    recipe: str
    algorithm: Literal["dqfd"]
    scenario: str
    env_overrides: Any
    seed: int
    episodes: int
    num_envs: int
    network: Literal["relation", "attention", "mlp"]
    observation: Literal["central", "reported"]
    embed_dim: int
    hidden: tuple[int, ...]
    n_step: int
    td_weight: float
    gamma: float
    reward_scale: float
    lr: float
    batch_size: int
    buffer_size: int
    learning_starts: int
    updates_per_step: int
    target_update: int
    grad_clip: float | None
    demo_policy: Literal["safe_sequential", "planner", "none"]
    teacher: Any
    risk_head: bool
    risk_tau: float
    risk_verify: int
    risk_observation: Literal["central", "reported"]
    risk_rounds: int
    risk_round_steps: int
    risk_round_updates: int
    q_refit_steps: int
    q_refit_batch: int
    risk_ensemble: int
    demo_transitions: int
    demo_ratio: float
    demo_loss: Literal["margin", "ce"]
    margin: float
    margin_weight: float
    pretrain_updates: int
    dagger_weight: float
    dagger_steps: int
    explore: Literal["valid", "shield", "candidates"]
    eps_start: float
    eps_end: float
    eps_steps: int
    guide_start: float
    guide_steps: int
    eval_suite: str
    eval_episodes: int
    checkpoint_every: int
    best_window: int
    loss_log_every: int
    threads: int
    device: str
    logger: Literal["csv", "tensorboard"]
    out_dir: str
    progress: bool

    LEGACY_DEFAULTS: ClassVar[dict[str, Any]] = {
        "observation": "central", "teacher": {}, "risk_head": False, "risk_tau": 0.05,
        "risk_verify": 0, "risk_observation": lambda run: run.get("observation", "central"),
        "risk_rounds": 0, "risk_round_steps": 2500, "risk_round_updates": 8000,
        "q_refit_steps": 0, "q_refit_batch": 256, "risk_ensemble": 1}
    """Keys added after the first runs, with the value those runs trained with (a callable: of
    the run's mapping), so a run folder written before them loads, evaluates and resumes as
    trained."""

    @property
    def variant(self) -> str:
        """Name in run folders and tables (the DQN family's ``variant``)."""
        return ALGORITHM

    def __post_init__(self) -> None:
        need = check_shared_dqfd_fields(self)
        need(0.0 <= self.td_weight < math.inf, "td_weight", ">= 0 and finite")
        need(0.0 <= self.guide_start <= 1.0, "guide_start", "in [0, 1]")
        need(self.guide_steps >= 1, "guide_steps", ">= 1")
        need(self.demo_policy != "none" or self.guide_start == 0.0, "guide_start",
             "0 when demo_policy is none")
        check_teacher(self.teacher, self.demo_policy)
        need(not self.risk_head or self.demo_policy == "planner", "risk_head",
             "false unless demo_policy is planner (its labels are the planner's rollouts)")
        need(0.0 < self.risk_tau < 1.0, "risk_tau", "in (0, 1)")
        need(self.risk_verify == 0 or (self.risk_verify >= 1 and self.risk_head),
             "risk_verify", "0, or >= 1 rollouts with risk_head true")
        from dqjl_marl.train.risk_rounds import check_stage_fields

        check_stage_fields(self, need)


def is_dqfd_mapping(data: Any) -> bool:
    """Whether a recipe or run config mapping belongs to this trainer."""
    return isinstance(data, dict) and data.get("algorithm") == ALGORITHM


def load_dqfd_config(path: Path, overrides: dict[str, Any] | None = None, data=None):
    data = read_yaml(path) if data is None else data
    cfg = from_mapping(DQfDConfig, data, source=str(path))
    if overrides:
        cfg = override(cfg, overrides, source="command-line overrides")
    return cfg


def linear(start: float, end: float, steps: int, t: int) -> float:
    return start + (end - start) * min(1.0, t / steps)


class DQfDTrainer(cdqn.CentralDQNTrainer):
    """Train the learning recipe (see the module docstring); run folders as the DQN family's.

    Args:
        cfg: the recipe.
        run_dir: the run folder; ``None`` picks :func:`~central_dqn.default_run_dir`.
        resume: continue from ``run_dir/checkpoints/last.pt``.
    """

    CHECKPOINT_FORMAT = "dqjl-dqfd/1"

    def __init__(self, cfg: DQfDConfig, run_dir: Path | None = None, resume: bool = False):
        import collections
        import time

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.seeds = seed_everything(cfg.seed)
        self.device = torch.device(cfg.device)

        # env: the batched core ----------------------------------------------------------------
        self.params = cdqn.scenario_params(cfg.scenario, cfg.env_overrides)
        self.reset_rng = self.seeds.generator("reset")
        self.state = self._fresh_states()

        # model and loss ----------------------------------------------------------------------
        self.model = make_model(cfg, self.params).to(self.device)
        # the rows the model reads (with risk_observation, the wider of its two parts')
        self.observe, n_features = learner_observation(self.model.observation)
        q_net = self.model.q if cfg.risk_head else self.model
        self.updater = DQfDUpdater(q_net, cfg, self.params, self.device)
        self.q_values = self._q_cpu  # the risk head's mask included (the recipe's greedy action)

        # buffers: the agent's own steps and the fixed demonstrations --------------------------
        shape = (self.params.K, n_features)
        steps = max(1, cfg.buffer_size // cfg.num_envs)
        self.buffer = SeqReplay(steps, cfg.num_envs, shape, self.params.n_actions, cfg.seed)
        self.risk = self.risk_replay = None
        if cfg.risk_head:
            self.risk = RiskLearner(self.model.risk, cfg.lr, cfg.grad_clip, self.device)
            self.risk_replay = RiskReplay(cfg.buffer_size, shape, self.params.n_actions,
                                          cfg.seed + 2)
        self.demos = None
        if cfg.demo_transitions > 0:
            d_steps = max(1, cfg.demo_transitions // cfg.num_envs)
            self.demos = SeqReplay(d_steps, cfg.num_envs, shape, self.params.n_actions,
                                   cfg.seed + 1)

        # collector ---------------------------------------------------------------------------
        self.explore_rng = self.seeds.generator("explore")
        self.teacher_rng = self.seeds.generator("teacher")
        self.teacher = make_teacher(cfg.demo_policy, self.teacher_rng, cfg.teacher,
                                    record=cfg.risk_head)
        self._obs = None

        # counters (the names the shared loop, logger and checkpoint writer use) --------------
        self.env_steps = 0
        self.episodes_done = 0
        self.pretrained = False
        self.loss_sum, self.loss_n = 0.0, 0
        self.recent = collections.deque(maxlen=cfg.best_window)
        self.best_score = -math.inf
        self.wall_s = 0.0
        self.collect_s = self.update_s = 0.0
        self._t0 = time.perf_counter()
        self._stop = False

        # run folder and logger -------------------------------------------------------------
        self._open_run_folder(run_dir, resume)

    def _q_cpu(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs.to(self.device)).cpu()

    # --- demonstrations -------------------------------------------------------------------
    def _fill_demos(self) -> None:
        """Run the demonstrator on fresh training scenarios until the demo replay is full.
        Its episodes use their own key stream, so the agent's training scenarios are the same
        with and without demonstrations."""
        rng = self.seeds.generator("demos")
        p, B = self.params, self.cfg.num_envs
        s = core.sample(p, core.keys_from_generator(rng, B))
        for _ in range(self.demos.T):
            obs = self.observe(s)
            a = self.teacher(s, p)
            self._keep_risk_labels(obs)
            s2, res = core.step(s, core.central_instructions(s, a), p)
            self.demos.add(obs, a, res.reward.astype(np.float32), res.terminated, s2.done,
                           self.observe(s2), core.observation.action_mask(s2), a)
            if s2.done.any():
                s2 = core.where(s2.done, core.sample(p, core.keys_from_generator(rng, B)), s2)
            s = s2

    def _pretrain(self) -> None:
        cfg = self.cfg
        if self.demos is not None:
            self._fill_demos()
            for _ in range(cfg.pretrain_updates):
                batch = self.demos.sample(cfg.batch_size, cfg.n_step, cfg.gamma)
                self._log_loss(self.updater.update(batch, cfg.batch_size), 0.0)
                self._update_risk()
        self.pretrained = True

    def _keep_risk_labels(self, obs: np.ndarray) -> None:
        """Store the teacher's rollout counts of the state it just decided (``risk_head``)."""
        if self.risk is not None:
            self.risk_replay.add(obs, *self.teacher.counts)

    def _update_risk(self) -> None:
        """One gradient step of the risk head, beside each of the Q-network's."""
        if self.risk is not None and len(self.risk_replay) > 0:
            self.risk.update(self.risk_replay.sample(self.cfg.batch_size))

    def _log_loss(self, loss: float, eps: float) -> None:
        self.loss_sum += loss
        self.loss_n += 1
        if self.updater.n_updates % self.cfg.loss_log_every == 0:
            self.log.loss(self.episodes_done, self.env_steps, self.updater.n_updates,
                          eps, self.loss_sum / self.loss_n, self._wall())
            self.loss_sum, self.loss_n = 0.0, 0

    # --- one iteration of the loop ----------------------------------------------------------
    def _collect_and_update(self) -> None:
        import time

        cfg, p = self.cfg, self.params
        if not self.pretrained:
            self._pretrain()
        t_collect = time.perf_counter()
        s = self.state
        if self._obs is None:
            self._obs = self.observe(s), core.observation.action_mask(s)
        obs, mask = self._obs
        eps = linear(cfg.eps_start, cfg.eps_end, cfg.eps_steps, self.env_steps)
        guide = linear(cfg.guide_start, 0.0, cfg.guide_steps, self.env_steps)
        rng = self.explore_rng
        B = cfg.num_envs
        u = rng.random(2 * B)
        actions = cdqn.greedy_actions(self.q_values, obs, mask)
        # The demonstrator's action of this state, computed once: labels, guide, exploration.
        demo = self.teacher(s, p)
        if self.risk is not None and cfg.risk_verify:  # label the student's own choices
            raw = cdqn.greedy_actions(lambda o: self.model.q(o.to(self.device)).cpu(), obs, mask)
            self.teacher.verify(s, p, np.stack([actions, raw]), cfg.risk_verify)
        self._keep_risk_labels(obs)
        explores = u[:B] < eps
        if explores.any():
            rand = exploratory_actions(cfg.explore, s, p, mask, rng, demo)
            actions = np.where(explores, rand, actions)
        if guide > 0:
            guided = u[B:] < guide
            if guided.any():
                actions = np.where(guided, demo, actions)
        expert = demo if cfg.demo_policy != "none" else actions
        s2, res = core.step(s, core.central_instructions(s, actions), p)
        obs2, mask2 = self.observe(s2), core.observation.action_mask(s2)
        self.buffer.add(obs, actions, res.reward.astype(np.float32), res.terminated, s2.done,
                        obs2, mask2, expert)
        self.env_steps += B
        done = s2.done
        if done.any():
            self._log_finished(s2, eps)
            s2 = core.where(done, self._fresh_states(), s2)
            obs2, mask2 = self.observe(s2), core.observation.action_mask(s2)
        self.state, self._obs = s2, (obs2, mask2)
        t_update = time.perf_counter()
        self.collect_s += t_update - t_collect
        if self.env_steps >= cfg.learning_starts:
            n_demo = round(cfg.batch_size * cfg.demo_ratio) if self.demos else 0
            for _ in range(cfg.updates_per_step):
                batch = self.buffer.sample(cfg.batch_size - n_demo, cfg.n_step, cfg.gamma)
                if n_demo:
                    d = self.demos.sample(n_demo, cfg.n_step, cfg.gamma)
                    batch = {k: torch.cat([batch[k], d[k]]) for k in batch}
                dag = linear(cfg.dagger_weight, 0.0, cfg.dagger_steps, self.env_steps)
                self._log_loss(self.updater.update(batch, n_demo, dag), eps)
                self._update_risk()
        self.update_s += time.perf_counter() - t_update

    # --- checkpoints ----------------------------------------------------------------------
    def _payload(self, metrics_offset: int) -> dict[str, Any]:
        out = super()._payload(metrics_offset)
        out["demos"] = None if self.demos is None else self.demos.state_dict()
        out["counters"]["pretrained"] = self.pretrained
        out["rng"]["teacher"] = self.teacher_rng.bit_generator.state
        if self.risk is not None:
            out["risk"] = {"learner": self.risk.state_dict(),
                           "replay": self.risk_replay.state_dict()}
        return out

    def _restore_learner(self, data: dict[str, Any]) -> None:
        super()._restore_learner(data)
        if self.demos is not None:
            self.demos.load_state_dict(data["demos"])
        self.pretrained = bool(data["counters"]["pretrained"])
        if "teacher" in data["rng"]:  # checkpoints written before the planner teacher: unused
            self.teacher_rng.bit_generator.state = data["rng"]["teacher"]
        if self.risk is not None:
            self.risk.load_state_dict(data["risk"]["learner"])
            self.risk_replay.load_state_dict(data["risk"]["replay"])

    def finish(self) -> dict[str, Any]:
        self.model.cpu()
        if self.cfg.risk_rounds or self.cfg.q_refit_steps:
            # the deployed model: best's (or its refit) Q-network, the last round's head
            from dqjl_marl.train.risk_rounds import run_rounds

            self.rounds, self.refit, deployed = run_rounds(self)
            self.model = make_model(self.cfg, self.params, risk_heads_of(deployed))
            self.model.load_state_dict(deployed)
        self.q_values = self.model
        return super().finish()

    def _summary_extra(self) -> dict[str, Any]:
        out = {"risk_rounds": getattr(self, "rounds", [])} if self.cfg.risk_rounds else {}
        if self.cfg.q_refit_steps:
            out["q_refit"] = getattr(self, "refit", None)
        return out


# Entry points ---------------------------------------------------------------------------------
def load_run_config(run_dir: Path) -> DQfDConfig:
    return cdqn.read_run_config(run_dir, DQfDConfig)


def load_model(run_dir: Path, checkpoint: str = "best"):
    """``(model, config, params)`` of a learning-recipe run's checkpoint (on the CPU)."""
    cfg = load_run_config(run_dir)
    params = cdqn.scenario_params(cfg.scenario, cfg.env_overrides)
    path = Path(run_dir) / "checkpoints" / f"{checkpoint}.pt"
    data = ckpt.load(path, DQfDTrainer.CHECKPOINT_FORMAT)
    torch.set_num_threads(cfg.threads)
    model = make_model(cfg, params, risk_heads_of(data.get("model", {})))
    return ckpt.load_weights(model, data, path), cfg, params


def train(cfg: DQfDConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Train from scratch; returns ``{"summary", "eval"}``."""
    return DQfDTrainer(cfg, run_dir).run()


def load_policy(run_dir: Path, checkpoint: str = "best"):
    """The greedy :class:`~dqjl_marl.train.qpolicy.QPolicy` of a run, named
    ``<recipe>_dqfd@<run-folder>``."""
    from dqjl_marl.train.qpolicy import QPolicy

    model, cfg, _ = load_model(run_dir, checkpoint)
    return QPolicy(model, name=f"{cfg.recipe}_{cfg.variant}@{Path(run_dir).name}")


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue ``run_dir`` from its last checkpoint (every trainer's resume)."""
    return cdqn.resume_with(DQfDTrainer, DQfDConfig, run_dir, overrides)


__all__ = ["ConfigError", "DQfDConfig", "DQfDTrainer", "load_model", "load_policy", "resume",
           "train"]
