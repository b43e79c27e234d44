"""The ingredients of the decentralized learning recipe (:mod:`dqjl_marl.train.marl_dqfd`): the
demonstrator's per-agent labels, safe exploration, the per-agent margin loss, the per-agent
n-step Double-DQN targets on the team reward and the updater that combines them. Each is checked
against a hand computation in ``tests/train/test_marl_dqfd.py``."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from dqjl_marl import core
from dqjl_marl.core.params import Params
from dqjl_marl.policies.safe_sequential import safe_instructions
from dqjl_marl.train.agent_networks import greedy_yields, make_agent_network
from dqjl_marl.train.dqfd_learner import DQfDUpdater

EXPLORE_SETS = ("safe", "valid")
DEMO_LOSSES = ("margin", "ce")


def make_network(cfg: Any, params: Params) -> nn.Module:
    """The recipe's shared per-agent network ``(..., K, 6) -> (..., K, 2)``."""
    return make_agent_network(params, cfg.network, cfg.embed_dim, cfg.hidden)


def live_agents(state: core.State) -> np.ndarray:
    """``(B, K)`` agents acting in ``state``: connected real vehicles on the segment (the env's
    ``("vehicle", "mask")`` of a row in progress)."""
    return state.real & state.connected & ~state.departed


def expert_yields(state: core.State, params: Params) -> np.ndarray:
    """``(B, K)`` the demonstrator's per-agent labels: ``safe_instructions`` of the state,
    restricted to the agents that may yield."""
    return safe_instructions(state, params) & core.observation.instructable(state)


def exploratory_yields(
    kind: str, can: np.ndarray, expert: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """``(B, K)`` an exploring agent's action: continue or yield with probability 1/2 each,
    where yield is allowed by ``kind``: ``safe``, only where the demonstrator instructs the agent
    (``expert``); ``valid``, wherever the agent may yield (``can``). Elsewhere continue."""
    if kind == "safe":
        allowed = expert & can
    elif kind == "valid":
        allowed = can
    else:
        raise ValueError(f"explore {kind!r} is invalid; valid: {', '.join(EXPLORE_SETS)}")
    return allowed & (rng.random(can.shape) < 0.5)


def agent_margin_loss(q: torch.Tensor, can: torch.Tensor, expert: torch.Tensor, margin: float):
    """``(..., K)`` DQfD's large-margin loss per agent over its valid actions:
    ``max_a [Q(a) + m 1(a != a_E)] - Q(a_E)``. With two actions it is
    ``relu(Q(other) + m - Q(a_E))`` where the agent may yield, and 0 where only continue is
    valid (then ``a_E`` is continue)."""
    e = expert.long().unsqueeze(-1)
    q_e = q.gather(-1, e).squeeze(-1)
    q_o = q.gather(-1, 1 - e).squeeze(-1)
    return torch.where(can, torch.relu(q_o + margin - q_e), torch.zeros_like(q_e))


def agent_ce_loss(q: torch.Tensor, can: torch.Tensor, expert: torch.Tensor) -> torch.Tensor:
    """``(..., K)`` per-agent cross-entropy of the demonstrator's action with the agent's two
    Q-values as logits, over its valid actions: ``logsumexp(Q) - Q(a_E)`` where the agent may
    yield, and 0 where only continue is valid (a softmax over one action). Unlike the margin it
    never stops pushing the two values apart: a rare label keeps its gradient once it is met."""
    e = expert.long().unsqueeze(-1)
    q_e = q.gather(-1, e).squeeze(-1)
    ce = torch.logsumexp(q, dim=-1) - q_e
    return torch.where(can, ce, torch.zeros_like(q_e))


def agent_demo_loss(kind: str, q: torch.Tensor, can: torch.Tensor, expert: torch.Tensor,
                    margin: float) -> torch.Tensor:
    """``(..., K)`` the per-agent demonstration loss ``kind``: ``margin``
    (:func:`agent_margin_loss`) or ``ce`` (:func:`agent_ce_loss`)."""
    if kind == "margin":
        return agent_margin_loss(q, can, expert, margin)
    if kind == "ce":
        return agent_ce_loss(q, can, expert)
    raise ValueError(f"demo_loss {kind!r} is invalid; valid: {', '.join(DEMO_LOSSES)}")


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


def td_targets(
    q_next_online: torch.Tensor, q_next_target: torch.Tensor, batch: dict[str, torch.Tensor],
    reward_scale: float,
) -> torch.Tensor:
    """``(N, K)`` per-agent n-step Double-DQN targets (see
    :mod:`~dqjl_marl.train.agent_replay`): ``R + gamma^L (1 - term) B_i`` with ``B_i`` agent
    ``i``'s target-network value of its online-greedy action where it acts at the bootstrap
    step, else the mean of that over the agents acting there (the team's value)."""
    a_star = greedy_yields(q_next_online, batch["next_can"]).long().unsqueeze(-1)
    v = q_next_target.gather(-1, a_star).squeeze(-1)  # (N, K)
    live = batch["next_live"]
    m = live.to(v.dtype)
    team = (v * m).sum(-1) / m.sum(-1).clamp(min=1.0)
    boot = torch.where(live, v, team.unsqueeze(-1))
    base = batch["return"] * reward_scale
    cont = batch["discount"] * (1.0 - batch["terminated"])
    return base.unsqueeze(-1) + cont.unsqueeze(-1) * boot


class AgentDQfDUpdater(DQfDUpdater):
    """Per-agent n-step Double-DQN TD loss (Huber, over the acting agents) + the demonstration
    loss (``demo_loss``: margin or cross-entropy);
    the optimizer step, target updates and state of
    :class:`~dqjl_marl.train.dqfd_learner.DQfDUpdater` (its target network is built by this
    module's :func:`make_network`)."""

    @staticmethod
    def make_target(cfg: Any, params: Params) -> nn.Module:
        return make_network(cfg, params)

    def losses(self, batch: dict[str, torch.Tensor], n_demo: int, agent_weight: float):
        """``(total, td, demo)`` losses of ``batch`` whose last ``n_demo`` rows are
        demonstrations; the demonstration loss (``demo_loss``) weighs ``margin_weight`` on
        those and ``agent_weight`` (DAgger) on the others."""
        cfg, dev = self.cfg, self.device
        b = {k: v.to(dev, non_blocking=True) for k, v in batch.items()}
        n = b["obs"].shape[0]
        q = self.model(b["obs"])
        with torch.no_grad():
            y = td_targets(self.model(b["next_obs"]), self.target(b["next_obs"]), b,
                           cfg.reward_scale)
        q_a = q.gather(-1, b["action"].long().unsqueeze(-1)).squeeze(-1)
        live = b["live"]
        td = masked_mean(nn.functional.smooth_l1_loss(q_a, y, reduction="none"), live)
        loss = td
        m = torch.zeros((), device=dev)
        is_demo = torch.zeros(n, dtype=torch.bool, device=dev)
        is_demo[n - n_demo:] = n_demo > 0
        w_demo = cfg.margin_weight if n_demo > 0 else 0.0
        if agent_weight > 0 or w_demo > 0:
            per = agent_demo_loss(cfg.demo_loss, q, b["can"], b["expert"], cfg.margin)
            sel = live & b["can"]
            parts = []
            if w_demo > 0:
                parts.append(w_demo * masked_mean(per, sel & is_demo[:, None]))
            if agent_weight > 0 and n_demo < n:
                parts.append(agent_weight * masked_mean(per, sel & ~is_demo[:, None]))
            m = sum(parts)
            loss = loss + m
        return loss, td, m

