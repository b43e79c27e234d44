"""Shared per-agent Q-networks of the decentralized learning recipe, and its greedy policy.

Every vehicle is an agent with two actions, 0 continue and 1 yield. With the multi-agent env's
``observation="global"`` an agent ``i`` sees the centralized matrix ``(K, 6)`` plus its own slot
index (a one-hot); its network ``q_i = f(matrix, i)`` gives ``(Q_i(continue), Q_i(yield))``, the
same function ``f`` for every agent (parameter sharing).

- :class:`AgentRelationQNetwork` (``network: relation``): the relation network of
  :class:`~dqjl_marl.train.set_networks.RelationQNetwork` (pair features in metres,
  "entirely ahead / behind" flags, the stopped flag) gives the code of row ``i`` as a function
  of row ``i`` and of the set of the other rows; a shared head maps that code, joined with the
  mean and max of all row codes, to the agent's two values. Since agent ``i``'s values depend on
  its own observation only (the matrix and ``i``), the one forward that computes the row codes
  of all rows at once gives every agent exactly what its own forward would
  (:meth:`agent_values` is that per-agent forward; the tests check both agree).
- :class:`AgentMLPQNetwork` (``network: mlp``): a flat MLP over one agent's global observation
  ``7K`` (the matrix flattened + the one-hot), the decentralized counterpart of the paper's MLP.

Both take the ``(..., K, 6)`` matrix and return ``(..., K, 2)``.
:class:`AgentQPolicy` acts with them alone: each agent yields iff ``Q_i(yield) > Q_i(continue)``
and it may still yield (its action mask); no demonstrator, shield or heuristic is involved.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dqjl_marl import core
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.policies.rules import Policy
from dqjl_marl.train.networks import feature_scales
from dqjl_marl.train.set_networks import RelationQNetwork, _block

NETWORKS = ("relation", "mlp")


class AgentRelationQNetwork(RelationQNetwork):
    """Per-agent values ``(..., K, 6) -> (..., K, 2)`` from the relation encoding of the rows.

    Args:
        params: scenario parameters (``K``, normalisation scales, the collision distance).
        embed_dim: width of the row codes.
        pair_dim: width of the pair codes.
    """

    def __init__(self, params: Params, embed_dim: int = 64, pair_dim: int = 32) -> None:
        super().__init__(params, embed_dim, pair_dim)
        del self.row_head, self.none_head  # the centralized heads; replaced by the agent head
        self.agent_head = nn.Sequential(_block(3 * embed_dim, embed_dim),
                                        nn.Linear(embed_dim, 2))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:-2]
        obs = obs.reshape(-1, *obs.shape[-2:])
        emb, active = self.encode(obs)
        w = active.to(emb.dtype).unsqueeze(-1)
        mean = (emb * w).sum(-2) / w.sum(-2).clamp(min=1.0)
        mx = torch.where(active.unsqueeze(-1), emb, torch.finfo(emb.dtype).min).amax(-2)
        mx = torch.where(active.any(-1, keepdim=True), mx, torch.zeros_like(mx))
        ctx = torch.cat([mean, mx], dim=-1).unsqueeze(-2).expand(*emb.shape[:-1], -1)
        q = self.agent_head(torch.cat([emb, ctx], dim=-1))
        return q.reshape(*lead, self.n_slots, 2)

    def agent_values(self, global_obs: torch.Tensor) -> torch.Tensor:
        """One agent's forward: its ``(N, 7K)`` global observation -> ``(N, 2)``."""
        return agent_values(self, global_obs, self.n_slots)


class AgentMLPQNetwork(nn.Module):
    """A shared MLP over each agent's global observation (the matrix flattened + one-hot)."""

    def __init__(self, params: Params, hidden: tuple[int, ...]) -> None:
        super().__init__()
        K = params.K
        self.n_slots = K
        # the global observation's divisors (as train/marl.py's observation_scales)
        self.register_buffer("scale", torch.cat((feature_scales(params).repeat(K), torch.ones(K))))
        self.register_buffer("eye", torch.eye(K))
        layers: list[nn.Module] = []
        n_in = 7 * K
        for h in hidden:
            layers += [nn.Linear(n_in, h), nn.LayerNorm(h), nn.ReLU()]
            n_in = h
        layers.append(nn.Linear(n_in, 2))
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead, K = obs.shape[:-2], self.n_slots
        flat = obs.reshape(*lead, 1, K * 6).expand(*lead, K, K * 6)
        eye = self.eye.expand(*lead, K, K)
        return self.net(torch.cat([flat, eye], dim=-1) / self.scale)

    def agent_values(self, global_obs: torch.Tensor) -> torch.Tensor:
        return agent_values(self, global_obs, self.n_slots)


def agent_values(net: nn.Module, global_obs: torch.Tensor, K: int) -> torch.Tensor:
    """``(N, 2)`` values of the agents whose ``(N, 7K)`` global observations are given: the
    matrix is read from the observation, the agent from its one-hot."""
    mat = global_obs[:, : 6 * K].reshape(-1, K, 6)
    slot = global_obs[:, 6 * K:].argmax(-1)
    return net(mat)[torch.arange(len(slot)), slot]


def make_agent_network(params: Params, kind: str, embed_dim: int,
                       hidden: tuple[int, ...]) -> nn.Module:
    if kind == "relation":
        return AgentRelationQNetwork(params, embed_dim)
    if kind == "mlp":
        return AgentMLPQNetwork(params, tuple(hidden))
    raise ValueError(f"network {kind!r} is invalid; valid: {', '.join(NETWORKS)}")


def greedy_yields(q: torch.Tensor, can: torch.Tensor) -> torch.Tensor:
    """``(..., K)`` bool: each agent's masked argmax (yield iff allowed and
    ``Q(yield) > Q(continue)``)."""
    return (q[..., 1] > q[..., 0]) & can


class AgentQPolicy(Policy):
    """Greedy decentralized execution of a shared per-agent Q-network over the core State."""

    def __init__(self, net: nn.Module, name: str = "marl_dqfd") -> None:
        self.net = net.eval()
        self.name = name

    def __call__(self, state: State, params: Params) -> np.ndarray:
        obs = torch.from_numpy(core.observation.central(state))
        can = torch.from_numpy(core.observation.instructable(state))
        with torch.no_grad():
            return greedy_yields(self.net(obs), can).numpy()
