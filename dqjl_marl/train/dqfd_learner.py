"""The learner of the centralized learning recipe (:mod:`dqjl_marl.train.dqfd`): its network,
the demonstration losses and :class:`DQfDUpdater` (n-step Double-DQN TD loss + the
demonstrations' margin or cross-entropy loss). The per-agent learner
(:mod:`dqjl_marl.train.agent_dqfd`) subclasses the updater."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from dqjl_marl.core.observation import learner_observation
from dqjl_marl.core.params import Params
from dqjl_marl.train.networks import QNetwork
from dqjl_marl.train.set_networks import make_set_network
from dqjl_marl.train.updaters import gradient_step, masked_values


def make_network(cfg: Any, params: Params, observation: str | None = None) -> nn.Module:
    """The recipe's Q-network: ``(..., K, F) -> (..., K + 1)`` (``F`` features of the recipe's
    ``observation``, or of ``observation`` if given; recipes without the key read the paper's
    ``central`` rows)."""
    observation = observation or getattr(cfg, "observation", "central")
    if cfg.network == "mlp":
        return QNetwork(params, cfg.hidden, observation)
    return make_set_network(params, cfg.network, cfg.embed_dim, observation)


def model_observation(cfg: Any) -> str:
    """The rows the recipe's model reads: its ``observation``, or with a risk head reading
    other rows (``risk_observation``) the wider of the two."""
    names = [getattr(cfg, "observation", "central")]
    if getattr(cfg, "risk_head", False):
        names.append(getattr(cfg, "risk_observation", names[0]))
    return max(names, key=lambda name: learner_observation(name)[1])


def _reading(net: nn.Module, name: str, wide: str) -> nn.Module:
    """``net`` (of the rows ``name``) reading the model's rows ``wide``: their leading
    columns (:class:`~dqjl_marl.train.risk_head.Columns`) where they are wider."""
    if name == wide:
        return net
    from dqjl_marl.train.risk_head import Columns

    return Columns(net, learner_observation(name)[1], wide)


def make_q_network(cfg: Any, params: Params) -> nn.Module:
    """The recipe's Q-network, reading the model's rows (:func:`model_observation`)."""
    return _reading(make_network(cfg, params), getattr(cfg, "observation", "central"),
                    model_observation(cfg))


def make_model(cfg: Any, params: Params, risk_heads: int = 1) -> nn.Module:
    """The recipe's model: its Q-network, or with ``risk_head`` a
    :class:`~dqjl_marl.train.risk_head.RiskMaskedQ` of two networks of that shape (the
    Q-values and the predicted collision logits), the risk head reading the rows of
    ``risk_observation``; where the two differ, the model reads the wider rows and each
    network its own leading columns. ``risk_heads > 1``: the risk part is the
    :class:`~dqjl_marl.train.risk_head.MeanRisk` of that many heads (a deployed
    ``risk_ensemble``; :func:`risk_heads_of` reads the number back from a state dict)."""
    if not getattr(cfg, "risk_head", False):
        return make_network(cfg, params)
    from dqjl_marl.train.risk_head import MeanRisk, RiskMaskedQ

    risk_obs = getattr(cfg, "risk_observation", cfg.observation)
    heads = [_reading(make_network(cfg, params, risk_obs), risk_obs, model_observation(cfg))
             for _ in range(risk_heads)]
    risk = heads[0] if risk_heads == 1 else MeanRisk(heads)
    return RiskMaskedQ(make_q_network(cfg, params), risk, cfg.risk_tau)


def risk_heads_of(state_dict: dict[str, Any]) -> int:
    """The number of risk heads of a :func:`make_model` state dict (1 without an ensemble)."""
    return len({k.split(".")[2] for k in state_dict if k.startswith("risk.heads.")}) or 1


def demo_loss(kind: str, q: torch.Tensor, mask: torch.Tensor, expert: torch.Tensor,
              margin: float) -> torch.Tensor:
    """Per-sample demonstration loss: DQfD's large-margin loss (``margin``) or the masked
    cross-entropy of the Q-values as logits (``ce``: the expert's action should win by far,
    not by ``margin``)."""
    if kind == "margin":
        return margin_loss(q, mask, expert, margin)
    if kind == "ce":
        return nn.functional.cross_entropy(masked_values(q, mask), expert, reduction="none")
    raise ValueError(f"demo_loss {kind!r} is invalid; valid: margin, ce")


def margin_loss(q: torch.Tensor, mask: torch.Tensor, expert: torch.Tensor, margin: float):
    """DQfD's large-margin loss ``max_a [Q(s, a) + m 1(a != a_E)] - Q(s, a_E)`` over the valid
    actions, per sample (0 when the expert's action leads every other by at least ``m``)."""
    bonus = torch.full_like(q, margin)
    bonus.scatter_(1, expert[:, None], 0.0)
    best = masked_values(q + bonus, mask).amax(dim=1)
    return best - q.gather(1, expert[:, None]).squeeze(1)


class DQfDUpdater:
    """n-step Double-DQN TD loss (Huber) + the demonstrations' margin loss; Adam; hard target
    updates every ``target_update`` gradient steps."""

    def __init__(
        self, model: nn.Module, cfg: Any, params: Params, device: torch.device
    ) -> None:
        self.cfg = cfg
        self.device = device
        self.model = model
        self.target = self.make_target(cfg, params).to(device)
        self.target.load_state_dict(model.state_dict())
        self.target.requires_grad_(False)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.n_updates = 0
        self.last = {"td": 0.0, "margin": 0.0}

    @staticmethod
    def make_target(cfg: Any, params: Params) -> nn.Module:
        """A fresh network of the online one's shape (the target network)."""
        return make_q_network(cfg, params)

    def update(
        self, batch: dict[str, torch.Tensor], n_demo: int, agent_weight: float = 0.0
    ) -> float:
        """One gradient step on ``batch`` whose last ``n_demo`` rows are demonstrations; the
        demonstration loss weighs ``margin_weight`` on those and ``agent_weight`` on the
        agent's own rows (labelled with the demonstrator's action: DAgger). Subclasses (the
        per-agent learner) replace :meth:`losses` only."""
        cfg = self.cfg
        loss, td, m = self.losses(batch, n_demo, agent_weight)
        gradient_step(loss, self.optimizer, self.model, cfg.grad_clip,
                      f"training loss {loss.item()} at update {self.n_updates}; lower lr "
                      f"(= {cfg.lr}) or set grad_clip")
        self.n_updates += 1
        if self.n_updates % cfg.target_update == 0:
            self.target.load_state_dict(self.model.state_dict())
        self.last = {"td": float(td.detach()), "margin": float(m.detach())}
        return float(loss.detach())

    def losses(self, batch: dict[str, torch.Tensor], n_demo: int, agent_weight: float):
        """``(total, td, demonstration)`` losses of ``batch`` (see :meth:`update`)."""
        cfg, dev = self.cfg, self.device
        b = {k: v.to(dev, non_blocking=True) for k, v in batch.items()}
        n = b["obs"].shape[0]
        q = self.model(b["obs"])
        with torch.no_grad():
            q_next_online = self.model(b["next_obs"])
            a_star = masked_values(q_next_online, b["next_mask"]).argmax(dim=1, keepdim=True)
            q_next = self.target(b["next_obs"]).gather(1, a_star).squeeze(1)
            y = b["return"] * cfg.reward_scale + b["discount"] * (1 - b["terminated"]) * q_next
        q_a = q.gather(1, b["action"][:, None]).squeeze(1)
        td = nn.functional.smooth_l1_loss(q_a, y)
        loss = cfg.td_weight * td
        m = torch.zeros((), device=dev)
        w = torch.full((n,), agent_weight, device=dev)
        if n_demo > 0:
            w[n - n_demo:] = cfg.margin_weight
        if agent_weight > 0 or (n_demo > 0 and cfg.margin_weight > 0):
            per = demo_loss(cfg.demo_loss, q, _valid_mask(b["obs"]), b["expert"], cfg.margin)
            m = (w * per).mean()
            loss = loss + m
        return loss, td, m

    def state_dict(self) -> dict[str, Any]:
        return {"target": self.target.state_dict(), "optimizer": self.optimizer.state_dict(),
                "n_updates": self.n_updates}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.target.load_state_dict(sd["target"])
        self.optimizer.load_state_dict(sd["optimizer"])
        self.n_updates = int(sd["n_updates"])


def _valid_mask(obs: torch.Tensor) -> torch.Tensor:
    """``(N, K + 1)`` centralized action mask recomputed from observations: a row is
    instructable while it is on the segment (non-zero row) with ``z = 0``; unconnected vehicles
    are not in demonstrations (``safe_sequential`` never instructs them)."""
    active = obs.abs().sum(-1) > 0
    can = active & (obs[..., 3] == 0)
    return torch.cat([can, torch.ones_like(can[:, :1])], dim=1)
