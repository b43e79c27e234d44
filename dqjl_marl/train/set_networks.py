"""Permutation-aware Q-networks over the set of vehicle rows (the learning issue's ingredient 6).

The centralized observation is a set of ``K`` vehicle rows ``[x, y, v, z, b*, l]`` (padding and
departed rows zero), and the action is "which row yields now" or "nobody". The paper's flat MLP
has to learn the same geometric rule once per slot position; these networks share one per-row
(and per-pair) function across the slots, so a rule learned for one vehicle holds for all, and
the Q-value of "instruct row ``i``" is a function of row ``i`` and of the other rows as a set.

- :class:`RelationQNetwork` (``network: relation``): a relation network. For every ordered pair
  ``(i, j)`` a shared layer sees both rows plus their bumper gaps in metres (rear of one minus
  front of the other, both ways), whether they share a lane and whether ``j`` lies entirely
  ahead of or entirely behind ``i`` (with the collision distance ``d`` as the tolerance); the
  pair codes are max- and mean-pooled over ``j`` (masked to vehicles on the segment), joined
  with row ``i``'s own code, and a shared head gives ``Q(s, i)``. ``Q(s, nobody)`` comes from
  the pooled row codes. Sharp conditions such as "every lane-1 vehicle behind ``i``'s rear has
  stopped" are a max over pairs, which this form computes directly.
- :class:`AttentionQNetwork` (``network: attention``): rows embedded by a shared MLP, then
  ``n_layers`` Transformer encoder layers with the padding masked out; same heads.

Both normalise the SI inputs inside the model (like :mod:`dqjl_marl.train.networks`), take a
``(..., K, 6)`` observation and return ``(..., K + 1)`` action values, so every consumer of the
flat Q-network (``QPolicy``, evaluation, SUMO) takes them unchanged. ``LayerNorm`` follows each
hidden layer (it keeps the TD targets' scale in check, as in PQN).
"""

from __future__ import annotations

import torch
from torch import nn

from dqjl_marl.core.observation import CENTRAL_DIM, learner_observation
from dqjl_marl.core.params import Params
from dqjl_marl.train.networks import feature_scales

GAP_SCALE = 2.0
"""Metres per unit of the pairwise gap features (clamped to +-10 units, i.e. +-20 m: farther
vehicles do not interact within a decision; ``d = 0.2 m`` becomes 0.1)."""


def _block(n_in: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, n_out), nn.LayerNorm(n_out), nn.ReLU())


class _SetQBase(nn.Module):
    """Shared input normalisation and the two heads (per-row Q and "nobody" Q)."""

    ROW_DIM = 9  # the 6 normalised features, rear / L, the on-segment flag, the stopped flag

    def __init__(self, params: Params, embed_dim: int, observation: str = "central") -> None:
        super().__init__()
        self.n_slots = params.K
        self.n_actions = params.n_actions
        self.observation = observation
        n_features = learner_observation(observation)[1]
        # Flags after the 6 features (observation: reported) join each row's code as they are.
        self.ROW_DIM = type(self).ROW_DIM + n_features - CENTRAL_DIM
        self.register_buffer("scale", feature_scales(params, n_features))
        self.register_buffer("road_length", torch.tensor(float(params.road_length)))
        self.safety_gap = float(params.safety_gap)
        self.row_head = nn.Sequential(_block(embed_dim, embed_dim), nn.Linear(embed_dim, 1))
        self.none_head = nn.Sequential(_block(2 * embed_dim, embed_dim), nn.Linear(embed_dim, 1))

    def rows(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(..., K, ROW_DIM)`` normalised rows and the ``(..., K)`` on-segment mask."""
        active = obs.abs().sum(-1) > 0
        rear = (obs[..., 0] - obs[..., 5]) / self.road_length
        stopped = active & (obs[..., 2] <= 0)
        scaled = obs / self.scale
        feats = torch.cat(
            [scaled[..., :CENTRAL_DIM], rear.unsqueeze(-1), active.unsqueeze(-1).to(obs.dtype),
             stopped.unsqueeze(-1).to(obs.dtype), scaled[..., CENTRAL_DIM:]], dim=-1
        )
        return feats, active

    def heads(self, emb: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
        """``(..., K, E)`` row codes -> ``(..., K + 1)`` action values."""
        q_rows = self.row_head(emb).squeeze(-1)
        w = active.to(emb.dtype).unsqueeze(-1)
        mean = (emb * w).sum(-2) / w.sum(-2).clamp(min=1.0)
        mx = torch.where(active.unsqueeze(-1), emb, torch.finfo(emb.dtype).min).amax(-2)
        mx = torch.where(active.any(-1, keepdim=True), mx, torch.zeros_like(mx))
        q_none = self.none_head(torch.cat([mean, mx], dim=-1))
        return torch.cat([q_rows, q_none], dim=-1)


class RelationQNetwork(_SetQBase):
    """Relation network over vehicle pairs (see the module docstring).

    Args:
        params: scenario parameters (``K`` and the normalisation scales).
        embed_dim: width of the row codes.
        pair_dim: width of the pair codes (the ``K x K`` part: the cost of the network).
    """

    def __init__(self, params: Params, embed_dim: int = 64, pair_dim: int = 32,
                 observation: str = "central") -> None:
        super().__init__(params, embed_dim, observation)
        r, e, p = self.ROW_DIM, embed_dim, pair_dim
        self.row_enc = _block(r, e)
        # The pair layer is linear in [row i, row j, gaps]: the row parts are computed once per
        # row and broadcast, so only the pair features cost K x K work before the ReLU.
        self.pair_i = nn.Linear(r, p)
        self.pair_j = nn.Linear(r, p, bias=False)
        self.pair_g = nn.Linear(self.N_PAIR, p, bias=False)
        self.mix = nn.Sequential(_block(e + 2 * p, e), _block(e, e))

    N_PAIR = 5
    """Pair features of :meth:`pair_features` (a subclass that adds some sets this)."""

    def pair_features(self, obs: torch.Tensor) -> torch.Tensor:
        """``(N, K, 6)`` -> ``(N, K_i, K_j, N_PAIR)``: both bumper gaps (clamped, in units of
        :data:`GAP_SCALE`), same lane, ``j`` entirely ahead of ``i``, entirely behind."""
        x, length, lane = obs[..., 0], obs[..., 5], obs[..., 1]
        # gap_ij: rear of j minus front of i (j ahead of i); gap_ji: rear of i minus front of j.
        gap_ij = (x.unsqueeze(1) - length.unsqueeze(1) - x.unsqueeze(2)) / GAP_SCALE
        gap_ji = (x.unsqueeze(2) - length.unsqueeze(2) - x.unsqueeze(1)) / GAP_SCALE
        same = (lane.unsqueeze(1) == lane.unsqueeze(2)).to(obs.dtype)
        # Which side of i the vehicle j is on, with the collision distance d as the tolerance:
        # entirely ahead, entirely behind (else their spans overlap within d).
        d = self.safety_gap / GAP_SCALE
        ahead, behind = (gap_ij >= d).to(obs.dtype), (gap_ji >= d).to(obs.dtype)
        return torch.stack(
            [gap_ij.clamp(-10, 10), gap_ji.clamp(-10, 10), same, ahead, behind], dim=-1
        )

    def encode(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(N, K, 6)`` -> ``(N, K, E)`` row codes and the ``(N, K)`` on-segment mask."""
        feats, active = self.rows(obs)
        g = self.pair_features(obs)
        codes = torch.relu(
            self.pair_i(feats).unsqueeze(2) + self.pair_j(feats).unsqueeze(1) + self.pair_g(g)
        )  # (N, K_i, K_j, P)
        mean, mx = self.pool(codes, active)
        return self.mix(torch.cat([self.row_enc(feats), mean, mx], dim=-1)), active

    @staticmethod
    def pool(codes: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and max of the ``(N, K_i, K_j, P)`` pair codes (``>= 0``) over the other
        on-segment vehicles ``j``."""
        K = codes.shape[1]
        other = active.unsqueeze(1) & ~torch.eye(K, dtype=torch.bool, device=codes.device)
        w = other.to(codes.dtype).unsqueeze(-1)
        mean = (codes * w).sum(2) / w.sum(2).clamp(min=1.0)
        mx = (codes * w).amax(2)  # codes >= 0, so masked entries (0) never win over a real one
        return mean, mx

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``(..., K, 6)`` observation -> ``(..., K + 1)`` action values."""
        lead = obs.shape[:-2]
        emb, active = self.encode(obs.reshape(-1, *obs.shape[-2:]))
        return self.heads(emb, active).reshape(*lead, self.n_actions)


class AttentionQNetwork(_SetQBase):
    """Transformer encoder over the vehicle rows (see the module docstring).

    Args:
        params: scenario parameters.
        embed_dim: model width.
        n_layers: encoder layers.
        n_heads: attention heads.
    """

    def __init__(
        self, params: Params, embed_dim: int = 64, n_layers: int = 2, n_heads: int = 4,
        observation: str = "central",
    ) -> None:
        super().__init__(params, embed_dim, observation)
        self.row_enc = nn.Sequential(
            _block(self.ROW_DIM, embed_dim), nn.Linear(embed_dim, embed_dim)
        )
        layer = nn.TransformerEncoderLayer(
            embed_dim, n_heads, dim_feedforward=2 * embed_dim, dropout=0.0, batch_first=True,
        )
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        lead = obs.shape[:-2]
        obs = obs.reshape(-1, *obs.shape[-2:])
        feats, active = self.rows(obs)
        # An empty row set would give NaN attention weights: let such rows attend to slot 0.
        pad = ~active
        pad[:, 0] &= active.any(-1)
        emb = self.encoder(self.row_enc(feats), src_key_padding_mask=pad)
        return self.heads(emb, active).reshape(*lead, self.n_actions)


def make_set_network(params: Params, kind: str, embed_dim: int,
                     observation: str = "central") -> nn.Module:
    """``relation`` or ``attention``; anything else is a ValueError naming the valid kinds."""
    if kind == "relation":
        return RelationQNetwork(params, embed_dim, observation=observation)
    if kind == "attention":
        return AttentionQNetwork(params, embed_dim, observation=observation)
    raise ValueError(f"network {kind!r} is invalid; valid: relation, attention, mlp")
