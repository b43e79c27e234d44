"""PQN: parallelised Q-learning (Gallici et al., ICLR 2025), the learning issue's ingredient 5.

Reads top to bottom: env -> model -> loss -> collector -> loop. What PQN is, and how it is
built here:

- **Many parallel envs, no replay buffer.** Each iteration steps the batched core ``num_envs``
  rows for ``rollout_steps`` steps with epsilon-greedy actions, then learns from exactly that
  rollout and throws it away.
- **No target network.** The bootstrap values come from the current network, evaluated once
  per iteration before the updates (``torch.no_grad``).
- **Q(lambda) returns** over the rollout (Peng's form, as PQN): going backwards,
  ``G_t = r_t + gamma (1 - term_t) [(1 - lambda) max_a Q(s'_t, a) + lambda G_{t+1}]``, cut to
  ``r_t + gamma (1 - term_t) max_a Q(s'_t, a)`` at the rollout's last step and wherever an
  episode ended (a truncation bootstraps from its true final observation ``s'_t``; the next
  row of the rollout is already a fresh episode). The max is over the valid actions.
- **LayerNorm in the network** (the relation and attention networks of
  :mod:`~dqjl_marl.train.set_networks` have it after every hidden layer; ``network: mlp`` is the
  paper's MLP, without it).
- ``epochs`` passes over the rollout in ``minibatches`` shuffled minibatches, loss
  ``0.5 (Q(s_t, a_t) - G_t)^2``, Adam, gradient clipping.

The project's ingredients on top, each a recipe key (defaults in ``configs/train/pqn.yaml``):
exploration restricted to what the rule shield passes (``explore: shield``, or ``valid``), and
DAgger labels: every state of the rollout carries ``safe_sequential``'s action, and the masked
cross-entropy of the Q-values towards it is added with a weight decaying from ``dagger_weight``
to 0 over ``dagger_steps`` env transitions (``demo_policy: none`` or ``dagger_weight: 0``: plain
PQN). Without a replay there is no fixed demonstration set: labels come on the learner's own
states only; an untrained greedy network instructs at random and crashes most early episodes,
so a guided behaviour policy (``guide_start`` -> 0 over ``guide_steps``: with that probability
a row follows the demonstrator in a step) keeps the first rollouts near the rule.

At evaluation the greedy network acts alone (``QPolicy``: masked argmax), as for every recipe.
Rewards are multiplied by ``reward_scale`` inside the learner only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from dqjl_marl import core
from dqjl_marl.core.state import State
from dqjl_marl.runs import read_run_config, scenario_params
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.base import Trainer, state_to_dict
from dqjl_marl.train.central_dqn import greedy_actions
from dqjl_marl.train.dqfd import demonstrator_actions, exploratory_actions, linear
from dqjl_marl.train.dqfd_learner import make_network
from dqjl_marl.train.fields import check_learner_fields, check_run_fields
from dqjl_marl.train.updaters import masked_values

ALGORITHM = "pqn"


@dataclass(frozen=True)
class PQNConfig:
    """The PQN recipe (see ``configs/train/pqn.yaml`` for every key)."""

    recipe: str
    algorithm: Literal["pqn"]
    scenario: str
    env_overrides: Any
    seed: int
    episodes: int
    num_envs: int
    rollout_steps: int
    network: Literal["relation", "attention", "mlp"]
    embed_dim: int
    hidden: tuple[int, ...]
    gamma: float
    lam: float
    reward_scale: float
    lr: float
    epochs: int
    minibatches: int
    grad_clip: float | None
    explore: Literal["valid", "shield"]
    eps_start: float
    eps_end: float
    eps_steps: int
    demo_policy: Literal["safe_sequential", "none"]
    dagger_weight: float
    dagger_steps: int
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

    @property
    def variant(self) -> str:
        """Name in run folders and tables."""
        return ALGORITHM

    def __post_init__(self) -> None:
        # seed, env_overrides, episodes, gamma, lr, hidden, grad_clip, eval_episodes,
        # checkpoint_every, best_window, threads, out_dir: the checks every recipe shares;
        # num_envs, embed_dim, reward_scale, eps_*, dagger_*, loss_log_every, device: those of
        # the learning recipes
        need = check_run_fields(self)
        check_learner_fields(self)
        need(self.rollout_steps >= 1, "rollout_steps", ">= 1")
        need(0.0 <= self.lam <= 1.0, "lam", "in [0, 1]")
        need(self.epochs >= 1, "epochs", ">= 1")
        need(1 <= self.minibatches <= self.num_envs * self.rollout_steps, "minibatches",
             "in [1, num_envs * rollout_steps]")
        need(0.0 <= self.guide_start <= 1.0, "guide_start", "in [0, 1]")
        need(self.guide_steps >= 1, "guide_steps", ">= 1")
        need(self.demo_policy != "none" or self.guide_start == 0.0, "guide_start",
             "0 when demo_policy is none")


# The targets ----------------------------------------------------------------------------------
def lambda_returns(reward: torch.Tensor, terminated: torch.Tensor, done: torch.Tensor,
                   q_next: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """``(T, B)`` Q(lambda) returns of a rollout (module docstring). ``reward``,
    ``terminated``, ``done`` (terminated or truncated) and ``q_next`` (max valid Q-value of the
    step's true next observation) are ``(T, B)``. Written as a loop over ``T`` because each
    return needs the next one (``T`` is the rollout length, 16 by default)."""
    T = reward.shape[0]
    cont = 1.0 - terminated.float()
    g = torch.empty_like(reward)
    nxt = q_next[T - 1]
    for t in range(T - 1, -1, -1):
        if t < T - 1:
            mix = (1.0 - lam) * q_next[t] + lam * g[t + 1]
            nxt = torch.where(done[t], q_next[t], mix)
        g[t] = reward[t] + gamma * cont[t] * nxt
    return g


# The trainer ----------------------------------------------------------------------------------
class PQNTrainer(Trainer):
    """Train the PQN recipe (see the module docstring); run folders as every trainer's."""

    CHECKPOINT_FORMAT = "dqjl-pqn/1"

    def build(self) -> None:
        cfg = self.cfg
        self.device = torch.device(cfg.device)
        # env: the batched core ----------------------------------------------------------------
        self.reset_rng = self.seeds.generator("reset")
        self.state = self._fresh_states()
        # model and loss (no target network) -----------------------------------------------
        self.model = make_network(cfg, self.params).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        self._n_updates = 0
        # collector and minibatch order -----------------------------------------------------
        self.explore_rng = self.seeds.generator("explore")
        self.batch_rng = self.seeds.generator("minibatch")

    @property
    def n_updates(self) -> int:
        return self._n_updates

    def _fresh_states(self) -> State:
        return core.sample(self.params, core.keys_from_generator(self.reset_rng,
                                                                 self.cfg.num_envs))

    def epsilon(self) -> float:
        c = self.cfg
        return linear(c.eps_start, c.eps_end, c.eps_steps, self.env_steps)

    def _q_cpu(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model(obs.to(self.device)).cpu()

    # --- one iteration: a rollout, its targets, the updates ---------------------------------
    def _rollout(self) -> dict[str, np.ndarray]:
        cfg, p, B = self.cfg, self.params, self.cfg.num_envs
        keys = ("obs", "mask", "action", "reward", "terminated", "done", "next_obs",
                "next_mask", "expert")
        out: dict[str, list] = {k: [] for k in keys}
        s = self.state
        self.model.eval()
        for _ in range(cfg.rollout_steps):
            obs, mask = core.observation.central(s), core.observation.action_mask(s)
            eps = self.epsilon()
            actions = greedy_actions(self._q_cpu, obs, mask)
            expert = demonstrator_actions(s, p) if cfg.demo_policy != "none" else actions
            explores = self.explore_rng.random(B) < eps
            if explores.any():
                rand = exploratory_actions(cfg.explore, s, p, mask, self.explore_rng,
                                           expert if cfg.demo_policy != "none" else None)
                actions = np.where(explores, rand, actions)
            guide = linear(cfg.guide_start, 0.0, cfg.guide_steps, self.env_steps)
            if guide > 0:  # a guided row follows the demonstrator this step
                actions = np.where(self.explore_rng.random(B) < guide, expert, actions)
            s2, res = core.step(s, core.central_instructions(s, actions), p)
            for k, v in (("obs", obs), ("mask", mask), ("action", actions),
                         ("reward", res.reward), ("terminated", res.terminated),
                         ("done", s2.done), ("next_obs", core.observation.central(s2)),
                         ("next_mask", core.observation.action_mask(s2)), ("expert", expert)):
                out[k].append(v)
            self.env_steps += B
            if s2.done.any():
                self._log_finished(s2, eps)
                s2 = core.where(s2.done, self._fresh_states(), s2)
            s = s2
        self.state = s
        return {k: np.stack(v) for k, v in out.items()}

    def _collect_and_update(self) -> None:
        cfg = self.cfg
        t0 = time.perf_counter()
        r = self._rollout()
        t1 = time.perf_counter()
        self.collect_s += t1 - t0
        dev, T, B = self.device, cfg.rollout_steps, cfg.num_envs
        tens = {k: torch.from_numpy(np.ascontiguousarray(v)).to(dev) for k, v in r.items()}
        with torch.no_grad():
            q_next = masked_values(self.model(tens["next_obs"].flatten(0, 1)),
                                   tens["next_mask"].flatten(0, 1)).amax(-1).view(T, B)
            g = lambda_returns(tens["reward"].float() * cfg.reward_scale, tens["terminated"],
                               tens["done"], q_next, cfg.gamma, cfg.lam)
        flat = {k: tens[k].flatten(0, 1) for k in ("obs", "mask", "action", "expert")}
        flat["target"] = g.flatten()
        w_dag = (linear(cfg.dagger_weight, 0.0, cfg.dagger_steps, self.env_steps)
                 if cfg.demo_policy != "none" else 0.0)
        self.model.train()
        n = T * B
        for _ in range(cfg.epochs):
            order = torch.from_numpy(self.batch_rng.permutation(n)).to(dev)
            for idx in order.tensor_split(cfg.minibatches):
                self._log_loss(self._update({k: v[idx] for k, v in flat.items()}, w_dag),
                               self.epsilon())
        self.update_s += time.perf_counter() - t1

    def _update(self, b: dict[str, torch.Tensor], w_dag: float) -> float:
        q = self.model(b["obs"])
        q_a = q.gather(1, b["action"][:, None]).squeeze(1)
        loss = 0.5 * (q_a - b["target"]).pow(2).mean()
        if w_dag > 0:
            ce = nn.functional.cross_entropy(masked_values(q, b["mask"]), b["expert"])
            loss = loss + w_dag * ce
        if not torch.isfinite(loss):
            self._diverged(f"a non-finite loss ({loss.item()}) at gradient step "
                           f"{self._n_updates}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self._n_updates += 1
        return float(loss.detach())

    # --- checkpoints ----------------------------------------------------------------------
    def _learner_state(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": self._n_updates,
            "env_state": ckpt.to_plain(state_to_dict(self.state)),
            "rng": {"reset": self.reset_rng.bit_generator.state,
                    "explore": self.explore_rng.bit_generator.state,
                    "minibatch": self.batch_rng.bit_generator.state,
                    "torch": torch.get_rng_state()},
        }

    def _restore_learner(self, data: dict[str, Any]) -> None:
        self.model.load_state_dict(data["model"])
        self.optimizer.load_state_dict(data["optimizer"])
        self._n_updates = int(data["n_updates"])
        self.state = State(**{k: ckpt.as_numpy(v) for k, v in data["env_state"].items()})
        self.reset_rng.bit_generator.state = data["rng"]["reset"]
        self.explore_rng.bit_generator.state = data["rng"]["explore"]
        self.batch_rng.bit_generator.state = data["rng"]["minibatch"]
        torch.set_rng_state(data["rng"]["torch"])

    def _eval_policy(self, name: str):
        from dqjl_marl.train.qpolicy import QPolicy

        self.model.cpu()
        return QPolicy(self.model, name=name)


# Entry points ---------------------------------------------------------------------------------
def load_run_config(run_dir: Path) -> PQNConfig:
    return read_run_config(run_dir, PQNConfig)


def load_model(run_dir: str | Path, checkpoint: str = "best"):
    """``(model, config, params)`` of a PQN run's checkpoint (on the CPU)."""
    cfg = load_run_config(Path(run_dir))
    params = scenario_params(cfg.scenario, cfg.env_overrides)
    path = Path(run_dir) / "checkpoints" / f"{checkpoint}.pt"
    data = ckpt.load(path, PQNTrainer.CHECKPOINT_FORMAT)
    torch.set_num_threads(cfg.threads)
    model = make_network(cfg, params)
    return ckpt.load_weights(model, data, path), cfg, params


def load_policy(run_dir: str | Path, checkpoint: str = "best"):
    """The greedy :class:`~dqjl_marl.train.qpolicy.QPolicy` of a run, named
    ``<recipe>_pqn@<run-folder>``."""
    from dqjl_marl.train.qpolicy import QPolicy

    model, cfg, _ = load_model(run_dir, checkpoint)
    return QPolicy(model, name=f"{cfg.recipe}_{cfg.variant}@{Path(run_dir).name}")


def train(cfg: PQNConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Train from scratch; returns ``{"summary", "eval"}``."""
    return PQNTrainer(cfg, run_dir).run()


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue ``run_dir`` from its last checkpoint (every trainer's resume)."""
    from dqjl_marl.train.resume import resume_with

    return resume_with(PQNTrainer, PQNConfig, run_dir, overrides)


__all__ = ["PQNConfig", "PQNTrainer", "lambda_returns", "load_model", "load_policy", "resume",
           "train"]
