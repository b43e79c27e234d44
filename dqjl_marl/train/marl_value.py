"""The value-based multi-agent learners: IQL, VDN and QMIX (TorchRL recipes over the
multi-agent env, :mod:`dqjl_marl.train.marl_base`).

- ``iql``: independent Q-learning, ``DQNLoss`` on the group keys ``("vehicle", ...)``, the
  per-agent loss averaged over the acting agents.
- ``vdn`` / ``qmix``: ``QMixerLoss`` with ``VDNMixer`` / ``QMixer`` (the latter conditioned on
  the global ``state``, the centralized ``(K, 6)`` matrix), trained on the team reward.

All three: a shared per-agent Q-network whose absent agents' values are zeroed, the masked
argmax (``QValueModule``) with ``EGreedyModule`` exploration over the action mask, a replay
(``TensorDictReplayBuffer``) with ``updates_per_train`` gradient steps every ``train_every`` env
steps, and hard target updates (``HardUpdate``).
"""

from __future__ import annotations

import time
from typing import Any

import torch
from torch import nn

from dqjl_marl import core
from dqjl_marl.core.params import Params
from dqjl_marl.train.marl_base import MarlTrainer
from dqjl_marl.train.marl_common import G, ZeroAbsent, _k, masked_mean, shared_mlp
from dqjl_marl.train.marl_config import IQLConfig, QMIXConfig, ValueConfig, VDNConfig
from dqjl_marl.train.networks import feature_scales


class ValueTrainer(MarlTrainer):
    """What IQL, VDN and QMIX share: Q-modules, epsilon-greedy, replay, the loop's round."""

    ACTIVATION = nn.ReLU

    @classmethod
    def build_models(cls, cfg: ValueConfig, params: Params, action_spec,
                     net: nn.Module | None = None) -> dict[str, Any]:
        from tensordict.nn import TensorDictModule, TensorDictSequential
        from torchrl.modules import EGreedyModule, QValueModule

        net = shared_mlp(cfg, params, 2, False, cls.ACTIVATION) if net is None else net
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

    @classmethod
    def build_loss(cls, cfg: ValueConfig, params: Params, models: dict[str, Any]):
        from torchrl.objectives import HardUpdate

        loss = cls._loss_module(cfg, params, models)
        loss.make_value_estimator(gamma=cfg.gamma)
        return loss, HardUpdate(loss, value_network_update_interval=cfg.target_update)

    @classmethod
    def _loss_module(cls, cfg: ValueConfig, params: Params, models: dict[str, Any]):
        raise NotImplementedError

    def build_buffer(self):
        from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

        return TensorDictReplayBuffer(storage=LazyTensorStorage(self.cfg.buffer_size),
                                      batch_size=self.cfg.batch_size)

    def epsilon(self) -> float:
        """Linear decay over ``eps_steps`` env steps."""
        cfg = self.cfg
        frac = min(1.0, self.env_steps / cfg.eps_steps)
        return cfg.eps_start + (cfg.eps_end - cfg.eps_start) * frac

    def _set_exploration(self) -> None:
        self.models["egreedy"].eps.fill_(self.epsilon())

    def _finish_transition(self, trans) -> None:
        # Bootstrap mask: the agents acting now that did not terminate. The wrapper's next
        # mask is empty after a T_max truncation (no agent is left), which would zero the
        # bootstrap value that a truncation must keep.
        term = trans["next", G, "terminated"].squeeze(-1)
        trans["next", G, "mask"] = trans[G, "mask"] & ~term

    def _value_loss(self, batch) -> torch.Tensor:
        return self.loss(batch)["loss"]

    def _collect_and_update(self) -> None:
        self._value_episode()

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
                    loss = self._grad_step(self._value_loss(self.buffer.sample()))
                    self._log_loss(loss, self.epsilon())
                self.update_s += time.perf_counter() - t2
            if self.td is None or self.batched:
                return


class IQLTrainer(ValueTrainer):
    """Independent Q-learning: ``DQNLoss`` per agent (``double_dqn``), masked mean."""

    CONFIG = IQLConfig

    @classmethod
    def _loss_module(cls, cfg: IQLConfig, params: Params, models: dict[str, Any]):
        from torchrl.objectives import DQNLoss

        loss = DQNLoss(models["policy"], action_space="categorical", delay_value=True,
                       double_dqn=cfg.double_dqn, loss_function=cfg.loss, reduction="none")
        loss.set_keys(action_value=_k("action_value"), value=_k("chosen_action_value"),
                      action=_k("action"), reward=_k("reward"), done=_k("done"),
                      terminated=_k("terminated"))
        return loss

    def _value_loss(self, batch) -> torch.Tensor:
        out = self.loss(batch)["loss"]  # (B, K) per agent: the acting agents only
        return masked_mean(out, batch[G, "mask"])


class MixerTrainer(ValueTrainer):
    """``QMixerLoss`` over the agents' chosen values and a mixer (:meth:`mixer`)."""

    @classmethod
    def mixer(cls, cfg: ValueConfig, params: Params):
        raise NotImplementedError

    @classmethod
    def _loss_module(cls, cfg: ValueConfig, params: Params, models: dict[str, Any]):
        from torchrl.objectives import QMixerLoss

        loss = QMixerLoss(models["policy"], cls.mixer(cfg, params), loss_function=cfg.loss,
                          delay_value=True, action_space="categorical")
        loss.set_keys(action_value=_k("action_value"), local_value=_k("chosen_action_value"),
                      global_value="chosen_action_value", action=_k("action"))
        return loss


class VDNTrainer(MixerTrainer):
    """VDN: the team value is the sum of the agents' values (``VDNMixer``)."""

    CONFIG = VDNConfig

    @classmethod
    def mixer(cls, cfg: VDNConfig, params: Params):
        from tensordict.nn import TensorDictModule
        from torchrl.modules.models.multiagent import VDNMixer

        return TensorDictModule(VDNMixer(n_agents=params.K, device="cpu"),
                                in_keys=[_k("chosen_action_value")],
                                out_keys=["chosen_action_value"])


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


class QMIXTrainer(MixerTrainer):
    """QMIX: a monotonic mixing network conditioned on the global state."""

    CONFIG = QMIXConfig

    @classmethod
    def mixer(cls, cfg: QMIXConfig, params: Params):
        from tensordict.nn import TensorDictModule

        return TensorDictModule(ScaledQMixer(params, cfg.mixer_embed_dim),
                                in_keys=[_k("chosen_action_value"), "state"],
                                out_keys=["chosen_action_value"])
