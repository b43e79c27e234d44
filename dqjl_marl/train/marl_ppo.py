"""The PPO multi-agent learners: MAPPO and IPPO (TorchRL recipes over the multi-agent env,
:mod:`dqjl_marl.train.marl_base`).

``ClipPPOLoss`` + GAE with a shared per-agent masked categorical actor (``MultiAgentMLP`` +
``MaskedCategorical`` over the yield mask) and a critic ``MultiAgentMLP(centralized=True)``
(MAPPO: every agent's value from all observations) or ``centralized=False`` (IPPO). A batch is
``episodes_per_batch`` whole episodes (PettingZoo) or all rows until that many episodes have
finished (batched); advantages are normalised over the acting agents.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch
from torch import nn

from dqjl_marl.core.params import Params
from dqjl_marl.train.marl_base import MarlTrainer
from dqjl_marl.train.marl_common import G, _k, masked_mean, shared_mlp
from dqjl_marl.train.marl_config import PPOConfig


class PPOTrainer(MarlTrainer):
    """Clipped PPO with a shared actor and a critic (:attr:`CENTRALIZED_CRITIC`)."""

    CONFIG = PPOConfig
    ACTIVATION = nn.Tanh
    CENTRALIZED_CRITIC: bool

    @classmethod
    def build_models(cls, cfg: PPOConfig, params: Params, action_spec,
                     net: nn.Module | None = None) -> dict[str, Any]:
        from tensordict.nn import TensorDictModule
        from torchrl.modules import MaskedCategorical, ProbabilisticActor

        if net is None:
            net = shared_mlp(cfg, params, 2, False, cls.ACTIVATION)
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
            shared_mlp(cfg, params, 1, cls.CENTRALIZED_CRITIC, cls.ACTIVATION),
            in_keys=[_k("observation")], out_keys=[_k("state_value")],
        )
        return {"net": net, "policy": actor, "critic": critic, "explorer": actor}

    @classmethod
    def build_loss(cls, cfg: PPOConfig, params: Params, models: dict[str, Any]):
        from torchrl.objectives import ClipPPOLoss, ValueEstimators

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

    def _transition_keys(self) -> list:
        return [*super()._transition_keys(), _k("action_log_prob")]

    def _collect_and_update(self) -> None:
        self._ppo_batch()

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
        self._log_loss(float(np.mean(losses)), self.epsilon(), every=1)  # once per batch
        self.update_s += time.perf_counter() - t2


class MAPPOTrainer(PPOTrainer):
    """MAPPO: the critic sees every agent's observation."""

    CENTRALIZED_CRITIC = True


class IPPOTrainer(PPOTrainer):
    """IPPO: each agent's critic sees its own observation."""

    CENTRALIZED_CRITIC = False
