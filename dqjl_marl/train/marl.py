"""Decentralized multi-agent learners over the PettingZoo env (TorchRL recipes), top to bottom.

env -> models -> loss -> buffer/collector -> logger -> loop, for five learners with parameter
sharing across agents (one TorchRL ``MultiAgentMLP(share_params=True)`` for all vehicles):

- ``iql``: independent Q-learning, ``DQNLoss`` on the group keys ``("vehicle", ...)``.
- ``vdn`` / ``qmix``: ``QMixerLoss`` with ``VDNMixer`` / ``QMixer`` (the latter conditioned on
  the global ``state``, the centralized ``(K, 6)`` matrix), trained on the team reward.
- ``mappo`` / ``ippo``: ``ClipPPOLoss`` + GAE, masked categorical actor (``MaskedCategorical``),
  critic ``MultiAgentMLP(centralized=True)`` (MAPPO) or ``False`` (IPPO).

The env (``env_backend``) is :class:`dqjl_marl.envs.torchrl_marl.DQJLMultiAgentEnv` with
``num_envs`` rows (``batched``, the default: one core step for all rows, finished rows reset on
their own, episode keys from the trainer's generator) or TorchRL's ``PettingZooWrapper`` over
:class:`dqjl_marl.envs.parallel.DQJLParallelEnv` (``pettingzoo``: ``categorical_actions``,
``use_mask``, ``done_on_any=False``, ``return_state``); both have all agents in one group
``vehicle`` and the same keys. Padding slots and vehicles that departed are not acting: the
per-agent ``("vehicle", "mask")`` is False for them, and every loss leaves them out (IQL and PPO:
a masked mean of the per-agent loss; VDN/QMIX: their local Q-values are zeroed before mixing, in
the online and the target pass, as PyMARL pads absent agents). A departing vehicle's last step has
``("vehicle", "terminated")`` True (no bootstrap); a ``T_max`` truncation bootstraps (the stored
next-step mask of the value-based learners is "acting now and not terminated", as the wrapper's
own is empty once the episode is over).

Episodes are seeded from the trainer's own Generator (``reset(seed=...)``, or the batched env's
keys). On the PettingZoo path checkpoints are written only between episodes (PPO: between
batches of whole episodes), so a checkpoint needs no env internals; on the batched path they
also hold the rows' core states. Either way ``--resume`` gives the same numbers as an
uninterrupted run. The run folder is
the centralized trainer's (:mod:`dqjl_marl.train.central_dqn`): ``config.yaml``, ``metrics.csv``
(same columns; ``epsilon`` is NaN for PPO), ``checkpoints/{last,best}.pt``,
``learning_curve.png``, ``eval.json`` and ``summary.json``.
"""

from __future__ import annotations

import collections
import json
import math
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dqjl_marl import core
from dqjl_marl.config import to_dict
from dqjl_marl.core.metrics import row as metrics_row
from dqjl_marl.core.params import Params
from dqjl_marl.policies.rules import Policy
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.central_dqn import (
    CentralDQNTrainer,
    read_run_config,
    resume_with,
    scenario_params,
    state_to_dict,
    write_text_atomic,
)
from dqjl_marl.train.marl_config import MarlConfig
from dqjl_marl.train.networks import feature_scales

GROUP = "vehicle"
G = GROUP


def _k(name: str) -> tuple[str, str]:
    return (GROUP, name)


# env ------------------------------------------------------------------------------------------
def _wrapper_class():
    """TorchRL's ``PettingZooWrapper`` with direct ``agents``/``state`` lookups.

    The wrapper reads ``self.agents`` about ten times per step and ``self.state`` once; TorchRL's
    ``_EnvWrapper.__getattr__`` forwards each to the PettingZoo env after two ``dir(self)``
    calls, which cost ~0.2 ms apiece (measured: 2.5 of the 5 ms per step). These two properties
    forward them directly; nothing else changes.
    """
    from torchrl.envs import PettingZooWrapper

    class DQJLPettingZooWrapper(PettingZooWrapper):
        @property
        def agents(self) -> list[str]:
            return self._env.agents

        def state(self) -> np.ndarray:
            return self._env.state()

    return DQJLPettingZooWrapper


def make_env(cfg: MarlConfig, params: Params, backend: str | None = None):
    """The recipe's env (``backend`` overrides ``cfg.env_backend``): ``batched``, the native
    :class:`~dqjl_marl.envs.torchrl_marl.DQJLMultiAgentEnv` with ``num_envs`` rows;
    ``pettingzoo``, TorchRL's ``PettingZooWrapper`` over the DQJL ParallelEnv. Both have one
    group ``vehicle`` of all agents and the same keys."""
    if (backend or cfg.env_backend) == "batched":
        from dqjl_marl.envs.torchrl_marl import DQJLMultiAgentEnv

        return DQJLMultiAgentEnv(params, batch_size=cfg.num_envs, seed=cfg.seed,
                                 observation=cfg.observation, reward=cfg.reward)
    from dqjl_marl.envs.parallel import DQJLParallelEnv

    pz = DQJLParallelEnv(params, observation=cfg.observation, reward=cfg.reward,
                         complete_emv=False)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "PettingZoo in TorchRL is tested")
        return _wrapper_class()(
            pz, group_map={GROUP: list(pz.possible_agents)}, categorical_actions=True,
            use_mask=True, done_on_any=False, return_state=True,
        )


def obs_dim(observation: str, K: int) -> int:
    return core.observation.LOCAL_DIM if observation == "local" else core.observation.global_dim(K)


def observation_scales(params: Params, observation: str) -> torch.Tensor:
    """``(D,)`` fixed divisors of a per-agent observation (SI units -> roughly [0, 1])."""
    c = feature_scales(params)  # x, y, v, z, b*, l
    if observation == "global":
        return torch.cat((c.repeat(params.K), torch.ones(params.K)))
    by_kind = {"gap": c[0], "dv": c[2], "z": 1.0}
    own = dict(zip(core.observation.CENTRAL_FEATURES, c.tolist(), strict=True))
    out = []
    for name in core.observation.LOCAL_FEATURES:
        if name in own:
            out.append(float(own[name]))
        elif name == "emv_gap":
            out.append(float(c[0]))
        elif name == "emv_v":
            out.append(float(c[2]))
        else:
            out.append(float(by_kind[name.rsplit("_", 1)[1]]))
    return torch.tensor(out, dtype=torch.float32)


# models ---------------------------------------------------------------------------------------
class Scaled(nn.Module):
    """``net(x / scale)``: the model carries its own input normalisation (as train/networks)."""

    def __init__(self, net: nn.Module, scale: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("scale", scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x / self.scale)


class ZeroAbsent(nn.Module):
    """Zero the action values of agents that are not acting (``mask`` False)."""

    def forward(self, action_value: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return action_value * mask.unsqueeze(-1).to(action_value.dtype)


def _mlp(cfg: MarlConfig, params: Params, n_out: int, centralized: bool, act) -> nn.Module:
    from torchrl.modules import MultiAgentMLP

    D = obs_dim(cfg.observation, params.K)
    net = MultiAgentMLP(
        n_agent_inputs=D, n_agent_outputs=n_out, n_agents=params.K, centralized=centralized,
        share_params=True, depth=len(cfg.hidden), num_cells=list(cfg.hidden),
        activation_class=act,
    )
    return Scaled(net, observation_scales(params, cfg.observation))


def build_models(
    cfg: MarlConfig, params: Params, action_spec, net: nn.Module | None = None
) -> dict[str, Any]:
    """The learner's TensorDict modules; ``net`` is the shared per-agent network
    ``(..., K, D) -> (..., K, 2)`` (Q-values or logits) that :class:`MarlPolicy` runs (a new
    one unless given)."""
    from tensordict.nn import TensorDictModule, TensorDictSequential

    if cfg.value_based:
        from torchrl.modules import EGreedyModule, QValueModule

        net = _mlp(cfg, params, 2, False, nn.ReLU) if net is None else net
        policy = TensorDictSequential(
            TensorDictModule(net, in_keys=[_k("observation")], out_keys=[_k("action_value")]),
            TensorDictModule(ZeroAbsent(), in_keys=[_k("action_value"), _k("mask")],
                             out_keys=[_k("action_value")]),
            QValueModule(
                action_space="categorical", action_value_key=_k("action_value"),
                action_mask_key=_k("action_mask"),
                out_keys=[_k("action"), _k("action_value"), _k("chosen_action_value")],
            ),
        )
        egreedy = EGreedyModule(
            spec=action_spec.clone(), eps_init=cfg.eps_start, eps_end=cfg.eps_end,
            annealing_num_steps=cfg.eps_steps, action_key=_k("action"),
            action_mask_key=_k("action_mask"),
        )
        return {"net": net, "policy": policy, "egreedy": egreedy,
                "explorer": TensorDictSequential(policy, egreedy)}
    from torchrl.modules import MaskedCategorical, ProbabilisticActor

    if net is None:
        net = _mlp(cfg, params, 2, False, nn.Tanh)
        with torch.no_grad():  # the output layer's bias: the last bias parameter
            bias = [p for n, p in net.named_parameters() if n.endswith("bias")][-1]
            bias[..., 1] += cfg.actor_yield_bias
    actor = ProbabilisticActor(
        TensorDictModule(net, in_keys=[_k("observation")], out_keys=[_k("logits")]),
        in_keys={"logits": _k("logits"), "mask": _k("action_mask")},
        out_keys=[_k("action")], distribution_class=MaskedCategorical,
        return_log_prob=True, log_prob_key=_k("action_log_prob"),
    )
    critic = TensorDictModule(
        _mlp(cfg, params, 1, cfg.learner == "mappo", nn.Tanh),
        in_keys=[_k("observation")], out_keys=[_k("state_value")],
    )
    return {"net": net, "policy": actor, "critic": critic, "explorer": actor}


class ScaledQMixer(nn.Module):
    """TorchRL's ``QMixer`` on the normalised global state (the ``(K, 6)`` matrix / scales)."""

    def __init__(self, params: Params, embed_dim: int) -> None:
        super().__init__()
        from torchrl.modules.models.multiagent import QMixer

        self.register_buffer("scale", feature_scales(params))
        self.mixer = QMixer(state_shape=(params.K, core.observation.CENTRAL_DIM),
                            mixing_embed_dim=embed_dim, n_agents=params.K, device="cpu")

    def forward(self, chosen_action_value: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.mixer(chosen_action_value, state / self.scale)


def build_loss(cfg: MarlConfig, params: Params, models: dict[str, Any]):
    """``(loss_module, target_updater or None)``."""
    from tensordict.nn import TensorDictModule
    from torchrl.objectives import ClipPPOLoss, DQNLoss, HardUpdate, QMixerLoss, ValueEstimators

    if cfg.learner == "iql":
        loss = DQNLoss(models["policy"], action_space="categorical", delay_value=True,
                       double_dqn=cfg.double_dqn, loss_function=cfg.loss, reduction="none")
        loss.set_keys(action_value=_k("action_value"), value=_k("chosen_action_value"),
                      action=_k("action"), reward=_k("reward"), done=_k("done"),
                      terminated=_k("terminated"))
    elif cfg.learner in ("vdn", "qmix"):
        from torchrl.modules.models.multiagent import VDNMixer

        if cfg.learner == "vdn":
            mixer = TensorDictModule(VDNMixer(n_agents=params.K, device="cpu"),
                                     in_keys=[_k("chosen_action_value")],
                                     out_keys=["chosen_action_value"])
        else:
            mixer = TensorDictModule(ScaledQMixer(params, cfg.mixer_embed_dim),
                                     in_keys=[_k("chosen_action_value"), "state"],
                                     out_keys=["chosen_action_value"])
        loss = QMixerLoss(models["policy"], mixer, loss_function=cfg.loss, delay_value=True,
                          action_space="categorical")
        loss.set_keys(action_value=_k("action_value"), local_value=_k("chosen_action_value"),
                      global_value="chosen_action_value", action=_k("action"))
    else:
        loss = ClipPPOLoss(models["policy"], models["critic"], clip_epsilon=cfg.clip_epsilon,
                           entropy_coeff=cfg.entropy_coef, critic_coeff=cfg.critic_coef,
                           loss_critic_type="smooth_l1", normalize_advantage=False,
                           reduction="none")
        loss.set_keys(reward=_k("reward"), action=_k("action"),
                      sample_log_prob=_k("action_log_prob"), value=_k("state_value"),
                      done=_k("done"), terminated=_k("terminated"),
                      advantage=_k("advantage"), value_target=_k("value_target"))
        loss.make_value_estimator(ValueEstimators.GAE, gamma=cfg.gamma, lmbda=cfg.gae_lambda)
        return loss, None
    loss.make_value_estimator(gamma=cfg.gamma)
    return loss, HardUpdate(loss, value_network_update_interval=cfg.target_update)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` ``(..., K)`` over the acting agents (``mask`` ``(..., K)``)."""
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


# Keys of a stored transition (the info dict and logits are left out).
_OBS_KEYS = (_k("observation"), _k("action_mask"), _k("mask"), "state")
_NEXT_KEYS = (*_OBS_KEYS, _k("reward"), _k("done"), _k("terminated"), "reward", "done",
              "terminated")


# The trainer ----------------------------------------------------------------------------------
class MarlTrainer:
    """Train one multi-agent learner on one recipe.

    Args:
        cfg: the recipe.
        run_dir: the run folder (created); ``None`` picks ``runs/<scenario>__<learner>__...``.
        resume: continue from ``run_dir/checkpoints/last.pt``.
    """

    def __init__(self, cfg: MarlConfig, run_dir: Path | None = None, resume: bool = False):
        from torchrl.envs.utils import ExplorationType

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.params = scenario_params(cfg.scenario, cfg.env_overrides)

        # env -------------------------------------------------------------------------------
        self.env = make_env(cfg, self.params)
        self.episode_rng = np.random.default_rng([cfg.seed, 2])
        self.batched = cfg.env_backend == "batched"
        if self.batched:  # the env draws its episode keys from the trainer's generator
            self.env._rng = self.episode_rng
        self.td = None  # the current step's tensordict (None between episodes)
        self.expl = ExplorationType.RANDOM

        # models and loss -------------------------------------------------------------------
        self.models = build_models(cfg, self.params, self.env.full_action_spec[_k("action")])
        self.loss, self.target = build_loss(cfg, self.params, self.models)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)

        # buffer (value-based) / batch (PPO) ------------------------------------------------
        self.buffer = None
        if cfg.value_based:
            from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

            self.buffer = TensorDictReplayBuffer(
                storage=LazyTensorStorage(cfg.buffer_size), batch_size=cfg.batch_size
            )
        self.batch: list[Any] = []

        # counters --------------------------------------------------------------------------
        self.env_steps = self.episodes_done = self.n_updates = 0
        self.loss_sum, self.loss_n = 0.0, 0
        self.recent: collections.deque[float] = collections.deque(maxlen=cfg.best_window)
        self.best_score = -math.inf
        self.wall_s = 0.0
        self._t0 = time.perf_counter()
        self._stop = False
        self.collect_s = self.update_s = 0.0

        # run folder and logger (input checks, lock, restore: the centralized trainer's) -----
        self._open_run_folder(run_dir, resume)

    # the centralized trainer's wall clock and Ctrl-C handling ------------------------------
    _tick = CentralDQNTrainer._tick
    _wall = CentralDQNTrainer._wall
    request_stop = CentralDQNTrainer.request_stop
    _install_sigint = CentralDQNTrainer._install_sigint
    _restore_sigint = staticmethod(CentralDQNTrainer._restore_sigint)
    _open_run_folder = CentralDQNTrainer._open_run_folder
    # divergence guard: the same checks on the loss module's parameters (all networks)
    _check_weights = CentralDQNTrainer._check_weights
    _diverged = CentralDQNTrainer._diverged

    def _weights(self):
        return self.loss.parameters()

    # --- helpers --------------------------------------------------------------------------
    def epsilon(self) -> float:
        """Linear decay over ``eps_steps`` env steps (NaN for PPO, which has none)."""
        cfg = self.cfg
        if not cfg.value_based:
            return float("nan")
        frac = min(1.0, self.env_steps / cfg.eps_steps)
        return cfg.eps_start + (cfg.eps_end - cfg.eps_start) * frac

    def _reset(self) -> None:
        if self.batched:
            self.td = self.env.reset()
        else:
            self.td = self.env.reset(seed=int(self.episode_rng.integers(2**31 - 1)))

    def _team_reward(self, td) -> torch.Tensor:
        """Root ``(..., 1)`` team reward of a step (VDN/QMIX): the team reward every acting agent
        got (``reward=team``) or the sum of the individual rewards (``reward=individual``)."""
        r = td["next", G, "reward"].squeeze(-1)
        m = td[G, "mask"].to(r.dtype)
        tot = (r * m).sum(-1, keepdim=True)
        if self.cfg.reward == "team":
            tot = tot / m.sum(-1, keepdim=True).clamp_min(1.0)
        return tot

    def _env_step(self):
        """One env step of the exploring policy; returns the transition tensordict."""
        from torchrl.envs.utils import set_exploration_type, step_mdp

        if self.td is None:
            self._reset()
        td = self.td
        with torch.no_grad(), set_exploration_type(self.expl):
            if self.cfg.value_based:
                self.models["egreedy"].eps.fill_(self.epsilon())
            self.models["explorer"](td)
        td = self.env.step(td)
        td["next", "reward"] = self._team_reward(td)
        self.env_steps += max(int(td.numel()), 1)
        keep = [*_OBS_KEYS, _k("action")]
        if not self.cfg.value_based:
            keep.append(_k("action_log_prob"))
        trans = td.select(*keep, *(("next", *((k,) if isinstance(k, str) else k))
                                   for k in _NEXT_KEYS))
        if self.cfg.value_based:
            # Bootstrap mask: the agents acting now that did not terminate. The wrapper's next
            # mask is empty after a T_max truncation (no agent is left), which would zero the
            # bootstrap value that a truncation must keep.
            term = trans["next", G, "terminated"].squeeze(-1)
            trans["next", G, "mask"] = trans[G, "mask"] & ~term
        if self.batched:
            done = td["next", "done"].reshape(-1)
            nxt = step_mdp(td, exclude_action=True)
            if bool(done.any()):
                rows = np.flatnonzero(done.numpy())
                final = core.take(self.env.state, rows)  # before the reset replaces them
                ms = core.episode_metrics(final, self.params, complete_emv=False)
                for j in range(len(rows)):  # one log row per finished episode
                    self._episode_end(metrics_row(ms, j))
                nxt["_reset"] = td["next", "done"]
                nxt = self.env.reset(nxt)
            self.td = nxt
        elif bool(td["next", "done"]):
            m = self.env._env.episode_metrics  # the ParallelEnv's metrics (model.md §7)
            self.td = None
            self._episode_end(m)
        else:
            self.td = step_mdp(td, exclude_action=True)
        return trans

    def _episode_end(self, m: dict[str, Any]) -> None:
        self.episodes_done += 1
        self.recent.append(float(m["return"]))
        row = {"return": float(m["return"]), "length": int(m["length"]),
               "clear_time": float(m["clear_time"]), "collided": bool(m["collided"])}
        self.log.episode(self.episodes_done, self.env_steps, self.n_updates, row,
                         self.epsilon(), self._wall())

    def _grad_step(self, loss: torch.Tensor) -> float:
        self.optim.zero_grad()
        loss.backward()
        if self.cfg.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.loss.parameters(), self.cfg.grad_clip)
        self.optim.step()
        if self.target is not None:
            self.target.step()
        self.n_updates += 1
        return float(loss.detach())

    def _value_loss(self, batch) -> torch.Tensor:
        out = self.loss(batch)["loss"]
        if self.cfg.learner == "iql":  # (B, K) per agent: the acting agents only
            return masked_mean(out, batch[G, "mask"])
        return out

    def _log_loss(self, loss: float) -> None:
        self.loss_sum += loss
        self.loss_n += 1
        if self.cfg.value_based and self.n_updates % self.cfg.loss_log_every:
            return
        self.log.loss(self.episodes_done, self.env_steps, self.n_updates, self.epsilon(),
                      self.loss_sum / self.loss_n, self._wall())
        self.loss_sum, self.loss_n = 0.0, 0

    # --- one round: an episode (value-based) or a batch of episodes (PPO) ---------------------
    def _value_episode(self) -> None:
        """PettingZoo: one episode; batched: one step of all ``num_envs`` rows. Gradient rounds
        come every ``train_every`` env steps either way (a batched step of ``B`` rows may
        cross several multiples of it, and then runs that many rounds)."""
        cfg = self.cfg
        while True:
            t = time.perf_counter()
            before = self.env_steps
            trans = self._env_step()
            if self.batched:
                self.buffer.extend(trans)
            else:
                self.buffer.add(trans)
            t2 = time.perf_counter()
            self.collect_s += t2 - t
            rounds = self.env_steps // cfg.train_every - before // cfg.train_every
            if rounds and len(self.buffer) >= cfg.learning_starts:
                for _ in range(rounds * cfg.updates_per_train):
                    self._log_loss(self._grad_step(self._value_loss(self.buffer.sample())))
                self.update_s += time.perf_counter() - t2
            if self.td is None or self.batched:
                return

    def _ppo_batch(self) -> None:
        cfg = self.cfg
        t = time.perf_counter()
        steps = []
        if self.batched:  # all rows, until episodes_per_batch episodes have finished
            start = self.episodes_done
            while (self.episodes_done - start < cfg.episodes_per_batch
                   and self.episodes_done < cfg.episodes):
                steps.append(self._env_step())
            batch = torch.stack(steps, dim=1)  # (B, T): GAE runs along T
        else:
            for _ in range(cfg.episodes_per_batch):
                while True:
                    steps.append(self._env_step())
                    if self.td is None:
                        break
                if self.episodes_done >= cfg.episodes:
                    break
            batch = torch.stack(steps)
        t2 = time.perf_counter()
        self.collect_s += t2 - t
        loss = self.loss
        with torch.no_grad():
            loss.value_estimator(batch, params=loss.critic_network_params,
                                 target_params=loss.target_critic_network_params)
            adv = batch[G, "advantage"]
            m = batch[G, "mask"].unsqueeze(-1)
            mean = masked_mean(adv.squeeze(-1), batch[G, "mask"])
            var = masked_mean((adv - mean).pow(2).squeeze(-1), batch[G, "mask"])
            batch[G, "advantage"] = torch.where(m, (adv - mean) / (var.sqrt() + 1e-8), 0.0)
        batch = batch.reshape(-1)
        n = batch.shape[0]
        losses = []
        for _ in range(cfg.ppo_epochs):
            perm = torch.randperm(n)
            for i in range(0, n, cfg.minibatch_size):
                sub = batch[perm[i:i + cfg.minibatch_size]]
                out = loss(sub)
                mask = sub[G, "mask"]
                total = sum(masked_mean(out[k], mask)
                            for k in ("loss_objective", "loss_critic", "loss_entropy"))
                losses.append(self._grad_step(total))
        self._log_loss(float(np.mean(losses)))
        self.update_s += time.perf_counter() - t2

    # --- loop -------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Train until ``cfg.episodes`` episodes have finished; then evaluate and plot."""
        step = self._value_episode if self.cfg.value_based else self._ppo_batch
        return self._train_loop(step, f"{self.cfg.recipe}_{self.cfg.learner}",
                                lambda: {"ret100": f"{np.mean(self.recent):.0f}"})

    # the same loop and checkpoint writer as the centralized trainer (same counters)
    _train_loop = CentralDQNTrainer._train_loop
    save_checkpoint = CentralDQNTrainer.save_checkpoint
    CHECKPOINT_FORMAT = ckpt.MARL_FORMAT

    # --- checkpoints ------------------------------------------------------------------------
    def _payload(self, metrics_offset: int) -> dict[str, Any]:
        return {
            "config": to_dict(self.cfg),
            "policy": self.models["net"].state_dict(),
            "loss": self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "target_counter": getattr(self.target, "counter", None),
            "buffer": self.buffer.state_dict() if self.buffer is not None else None,
            # batched backend: the rows' core states (checkpoints fall between steps, with
            # episodes in progress); the PettingZoo path checkpoints between episodes
            "env_state": ckpt.to_plain(state_to_dict(self.env.state)) if self.batched else None,
            "rng": {"episode": self.episode_rng.bit_generator.state,
                    "torch": torch.get_rng_state()},
            "counters": {
                "env_steps": self.env_steps, "episodes_done": self.episodes_done,
                "n_updates": self.n_updates, "loss_sum": self.loss_sum, "loss_n": self.loss_n,
                "recent": list(self.recent), "best_score": self.best_score,
                "wall_s": self.wall_s,
            },
            "metrics_offset": metrics_offset,
        }

    _restore = CentralDQNTrainer._restore

    def _restore_learner(self, data: dict[str, Any]) -> None:
        """Networks, loss (target nets), optimiser, replay and random generators."""
        self.loss.load_state_dict(data["loss"])
        self.models["net"].load_state_dict(data["policy"])
        self.optim.load_state_dict(data["optim"])
        if self.target is not None:
            self.target.counter = int(data["target_counter"])
        if self.buffer is not None:
            self.buffer.load_state_dict(data["buffer"])
        self.episode_rng.bit_generator.state = data["rng"]["episode"]
        if self.batched:
            self.td = self.env.set_core_state(
                core.State(**{k: ckpt.as_numpy(v) for k, v in data["env_state"].items()}))
        torch.set_rng_state(data["rng"]["torch"])
        self.n_updates = int(data["counters"]["n_updates"])

    # --- the end ----------------------------------------------------------------------------
    def finish(self) -> dict[str, Any]:
        """Learning curve, final evaluation (``eval.json``) and ``summary.json``."""
        from dqjl_marl.policies import make_policy
        from dqjl_marl.train.evaluate import evaluate_policies, format_table
        from dqjl_marl.train.plots import learning_curve

        cfg = self.cfg
        self.log.close()
        label = f"{cfg.recipe}_{cfg.learner} ({self.params.name}, seed {cfg.seed})"
        learning_curve(self.run_dir / "metrics.csv", self.run_dir / "learning_curve.png", label)
        result = None
        if cfg.eval_episodes > 0:
            name = f"{cfg.learner}@{self.run_dir.name}"
            pol = MarlPolicy(self.models["net"], cfg.observation, name=name)
            result = evaluate_policies(self.params, [pol, make_policy("siren"),
                                                     make_policy("none")],
                                       cfg.eval_suite, cfg.eval_episodes)
            result["model"] = name
            write_text_atomic(self.run_dir / "eval.json", json.dumps(result, indent=2))
            result["table"] = format_table(result)
        summary = {
            "complete": True,
            "run_dir": str(self.run_dir),
            "recipe": cfg.recipe,
            "variant": cfg.learner,
            "learner": cfg.learner,
            "observation": cfg.observation,
            "scenario": self.params.name,
            "seed": cfg.seed,
            "episodes": self.episodes_done,
            "env_steps": self.env_steps,
            "updates": self.n_updates,
            "wall_s": self.wall_s,
            "collect_s": self.collect_s,
            "update_s": self.update_s,
            "train_score_last100": float(np.mean(list(self.recent)[-100:]))
            if self.recent else None,
        }
        write_text_atomic(self.run_dir / "summary.json", json.dumps(summary, indent=2))
        return {"summary": summary, "eval": result}


# A trained MARL run as a core-state policy ---------------------------------------------------
class MarlPolicy(Policy):
    """Greedy decentralized policy of a shared per-agent network over the core State.

    ``policy(state, params)`` builds every slot's observation with
    :mod:`dqjl_marl.core.observation` (``local`` or ``global``, what the PettingZoo env gives each
    agent), runs the shared network ``(B, K, D) -> (B, K, 2)`` (Q-values or actor logits), takes
    the argmax over the yield mask and returns ``(B, K)`` bool instructions (yield = 1).
    """

    def __init__(self, net: nn.Module, observation: str, name: str = "marl") -> None:
        self.net = net.eval()
        self.observation = observation
        self.name = name

    def actions(self, state: core.State, params: Params) -> np.ndarray:
        """``(B, K)`` int64 per-agent actions (0 continue, 1 yield)."""
        if self.observation == "local":
            obs = core.observation.local(state, params)
        else:
            obs = core.observation.global_(state)
        ym = torch.from_numpy(core.observation.yield_mask(state))
        with torch.no_grad():
            out = self.net(torch.from_numpy(np.ascontiguousarray(obs)))
            out = torch.where(ym, out, torch.finfo(out.dtype).min)
            return out.argmax(-1).numpy()

    def reset(self, state: core.State, params: Params, seed: int | None = None) -> None:
        """Stateless."""

    def __call__(self, state: core.State, params: Params) -> np.ndarray:
        can = core.observation.yield_mask(state)[..., 1]
        return (self.actions(state, params) == 1) & can


# Entry points ---------------------------------------------------------------------------------
def load_run_config(run_dir: Path) -> MarlConfig:
    """The resolved config of a multi-agent run folder (strict)."""
    return read_run_config(run_dir, MarlConfig)


def load_marl_policy(run_dir: str | Path, checkpoint: str = "best"):
    """The greedy :class:`MarlPolicy` of a MARL run folder, named ``<learner>@<run-folder>``."""
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    params = scenario_params(cfg.scenario, cfg.env_overrides)
    torch.set_num_threads(cfg.threads)
    net = _mlp(cfg, params, 2, False, nn.ReLU if cfg.value_based else nn.Tanh)
    path = run_dir / "checkpoints" / f"{checkpoint}.pt"
    data = ckpt.load(path, ckpt.MARL_FORMAT)
    try:
        net.load_state_dict(data["policy"])
    except (KeyError, RuntimeError) as exc:
        raise ckpt.CheckpointError(f"{path}: model does not match the run's config ({exc})") \
            from None
    return MarlPolicy(net, cfg.observation, name=f"{cfg.learner}@{run_dir.name}")


def train(cfg: MarlConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Train from scratch; returns ``{"summary", "eval"}``."""
    return MarlTrainer(cfg, run_dir).run()


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue ``run_dir`` from its last checkpoint (optionally with a larger budget)."""
    return resume_with(MarlTrainer, MarlConfig, run_dir, overrides)
