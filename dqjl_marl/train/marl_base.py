"""The multi-agent trainer base: what IQL, VDN, QMIX, MAPPO and IPPO share (top to bottom: env
-> models -> loss -> buffer/collector -> checkpoints -> the end).

Every learner shares its parameters across agents (one TorchRL ``MultiAgentMLP(share_params=
True)`` for all vehicles). The learners are subclasses: :mod:`~dqjl_marl.train.marl_value`
(IQL, VDN, QMIX: replay, epsilon-greedy, target networks) and
:mod:`~dqjl_marl.train.marl_ppo` (MAPPO, IPPO: clipped PPO with GAE); each builds its models
and loss and makes one round of the loop (an env step or episode with its gradient steps, or a
PPO batch). The env step, the episode log, the gradient step, the checkpoint contents and the
final evaluation are here; the loop, the run folder and resume are the trainer base's
(:mod:`dqjl_marl.train.base`).

Padding slots and vehicles that departed are not acting: the per-agent ``("vehicle", "mask")``
is False for them, and every loss leaves them out (IQL and PPO: a masked mean of the per-agent
loss; VDN/QMIX: their local Q-values are zeroed before mixing, in the online and the target
pass, as PyMARL pads absent agents). A departing vehicle's last step has ``("vehicle",
"terminated")`` True (no bootstrap); a ``T_max`` truncation bootstraps (the stored next-step
mask of the value-based learners is "acting now and not terminated", as the wrapper's own is
empty once the episode is over).

Episodes are seeded from the trainer's own Generator (``reset(seed=...)``, or the batched env's
keys). On the PettingZoo path checkpoints are written only between episodes (PPO: between
batches of whole episodes), so a checkpoint needs no env internals; on the batched path they
also hold the rows' core states. Either way ``--resume`` gives the same numbers as an
uninterrupted run. ``metrics.csv`` has the centralized trainer's columns (``epsilon`` is NaN
for PPO).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dqjl_marl import core
from dqjl_marl.core.metrics import row as metrics_row
from dqjl_marl.core.params import Params
from dqjl_marl.runs import read_run_config, scenario_params
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.base import Trainer, state_to_dict
from dqjl_marl.train.marl_common import (
    NEXT_KEYS,
    OBS_KEYS,
    G,
    MarlPolicy,
    _k,
    make_env,
    shared_mlp,
)
from dqjl_marl.train.marl_config import MarlConfig


class MarlTrainer(Trainer):
    """Train one multi-agent learner on one recipe (a subclass per learner).

    Args:
        cfg: the recipe.
        run_dir: the run folder (created); ``None`` picks ``runs/<scenario>__<learner>__...``.
        resume: continue from ``run_dir/checkpoints/last.pt``.
    """

    CHECKPOINT_FORMAT = ckpt.MARL_FORMAT
    ACTIVATION: type[nn.Module] = nn.ReLU
    """Activation of the shared per-agent network (the policy a run folder loads)."""

    # --- what a learner adds ----------------------------------------------------------------
    @classmethod
    def build_models(cls, cfg: MarlConfig, params: Params, action_spec,
                     net: nn.Module | None = None) -> dict[str, Any]:
        """The learner's TensorDict modules; ``net`` is the shared per-agent network
        ``(..., K, D) -> (..., K, 2)`` (Q-values or logits) that :class:`MarlPolicy` runs (a
        new one unless given). ``explorer`` acts while training, ``policy`` greedily."""
        raise NotImplementedError

    @classmethod
    def build_loss(cls, cfg: MarlConfig, params: Params, models: dict[str, Any]):
        """``(loss_module, target_updater or None)``."""
        raise NotImplementedError

    def build_buffer(self):
        """The replay buffer (None for a learner without one)."""
        return None

    def _set_exploration(self) -> None:
        """Set the exploring policy's parameters before an env step."""

    def _transition_keys(self) -> list:
        """The keys of a stored transition at the step's root (the action and its inputs)."""
        return [*OBS_KEYS, _k("action")]

    def _finish_transition(self, trans) -> None:
        """Adjust a stored transition in place (the value-based learners' bootstrap mask)."""

    # --- env -> models -> loss -> buffer ----------------------------------------------------
    def build(self) -> None:
        from torchrl.envs.utils import ExplorationType

        cfg = self.cfg
        self.env = make_env(cfg, self.params)
        self.episode_rng = self.seeds.generator("episode")
        self.batched = cfg.env_backend == "batched"
        if self.batched:  # the env draws its episode keys from the trainer's generator
            self.env._rng = self.episode_rng
        self.td = None  # the current step's tensordict (None between episodes)
        self.expl = ExplorationType.RANDOM
        self.models = self.build_models(cfg, self.params,
                                        self.env.full_action_spec[_k("action")])
        self.loss, self.target = self.build_loss(cfg, self.params, self.models)
        self.optim = torch.optim.Adam(self.loss.parameters(), lr=cfg.lr)
        self.buffer = self.build_buffer()
        self.n_updates = 0

    @property
    def n_updates(self) -> int:
        return self._n_updates

    @n_updates.setter
    def n_updates(self, value: int) -> None:
        self._n_updates = value

    def _weights(self):
        # divergence guard: the loss module's parameters (all networks)
        return self.loss.parameters()

    # --- collector ----------------------------------------------------------------------------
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
            self._set_exploration()
            self.models["explorer"](td)
        td = self.env.step(td)
        td["next", "reward"] = self._team_reward(td)
        self.env_steps += max(int(td.numel()), 1)
        trans = td.select(*self._transition_keys(),
                          *(("next", *((k,) if isinstance(k, str) else k)) for k in NEXT_KEYS))
        self._finish_transition(trans)
        if self.batched:
            done = td["next", "done"].reshape(-1)
            nxt = step_mdp(td, exclude_action=True)
            if bool(done.any()):
                rows = np.flatnonzero(done.numpy())
                final = core.take(self.env.state, rows)  # before the reset replaces them
                ms = core.episode_metrics(final, self.params, complete_emv=False)
                for j in range(len(rows)):  # one log row per finished episode
                    self._episode_end(metrics_row(ms, j), self.epsilon())
                nxt["_reset"] = td["next", "done"]
                nxt = self.env.reset(nxt)
            self.td = nxt
        elif bool(td["next", "done"]):
            m = self.env._env.episode_metrics  # the ParallelEnv's metrics (model.md §7)
            self.td = None
            self._episode_end(m, self.epsilon())
        else:
            self.td = step_mdp(td, exclude_action=True)
        return trans

    # --- loss ---------------------------------------------------------------------------------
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

    # --- checkpoints ------------------------------------------------------------------------
    def _learner_state(self) -> dict[str, Any]:
        return {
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
        }

    def _counters(self) -> dict[str, Any]:
        return {**super()._counters(), "n_updates": self.n_updates}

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
    def _eval_policy(self, name: str) -> MarlPolicy:
        return MarlPolicy(self.models["net"], self.cfg.observation, name=name)

    def _summary_extra(self) -> dict[str, Any]:
        return {"learner": self.cfg.learner, "observation": self.cfg.observation}

    @classmethod
    def load_policy(cls, run_dir: str | Path, checkpoint: str = "best") -> MarlPolicy:
        """The greedy :class:`MarlPolicy` of a run folder of this learner, named
        ``<learner>@<run-folder>``."""
        run_dir = Path(run_dir)
        cfg = read_run_config(run_dir, cls.CONFIG)
        params = scenario_params(cfg.scenario, cfg.env_overrides)
        torch.set_num_threads(cfg.threads)
        net = shared_mlp(cfg, params, 2, False, cls.ACTIVATION)
        path = run_dir / "checkpoints" / f"{checkpoint}.pt"
        data = ckpt.load(path, ckpt.MARL_FORMAT)
        try:
            net.load_state_dict(data["policy"])
        except (KeyError, RuntimeError) as exc:
            raise ckpt.CheckpointError(
                f"{path}: model does not match the run's config ({exc})") from None
        return MarlPolicy(net, cfg.observation, name=f"{cfg.learner}@{run_dir.name}")
