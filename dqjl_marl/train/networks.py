"""Q-networks of the centralized controller (docs/model.md §10): the paper's MLP and its dueling
form.

Both take the raw ``(..., K, 6)`` SI observation of :func:`dqjl_marl.core.observation.central`
and normalise it inside the model with fixed per-feature scales taken from the scenario
:class:`~dqjl_marl.core.Params` (``x / L``, ``v / speed_max``, ``b* / decel_max``,
``l / length_max``; lane and yield status are already 0/1), so the env hands out SI units and a
saved model carries its own normalisation.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import nn

from dqjl_marl.core.observation import CENTRAL_DIM, learner_observation
from dqjl_marl.core.params import Params


def feature_scales(params: Params, n_features: int = CENTRAL_DIM) -> torch.Tensor:
    """``(n_features,)`` divisors of the features ``[x, y, v, z, b*, l]`` and of any 0/1 flags
    after them (``observation: reported``'s ``reacted``: divisor 1)."""
    return torch.tensor(
        [
            params.road_length,
            1.0,
            max(params.speed_max, params.emv_max_speed),
            1.0,
            params.decel_max,
            params.length_max,
        ] + [1.0] * (n_features - CENTRAL_DIM),
        dtype=torch.float32,
    )


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


class QNetwork(nn.Module):
    """The paper's MLP ``6K -> 128 -> 256 -> K + 1`` with ReLU (hidden sizes configurable).

    Args:
        params: scenario parameters (``K`` and the normalisation scales).
        hidden: hidden layer sizes; the paper's ``(128, 256)``.
        observation: the learner observation it reads
            (:data:`~dqjl_marl.core.observation.LEARNER_OBSERVATIONS`; the paper's ``central``).
    """

    def __init__(self, params: Params, hidden: Sequence[int] = (128, 256),
                 observation: str = "central") -> None:
        super().__init__()
        self.n_slots = params.K
        self.n_actions = params.n_actions
        self.observation = observation
        n_features = learner_observation(observation)[1]
        self.register_buffer("scale", feature_scales(params, n_features))
        self.trunk = _mlp([n_features * params.K, *hidden])
        self.head = nn.Linear(hidden[-1], self.n_actions)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs / self.scale
        return self.trunk(x.flatten(-2))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``(..., K, 6)`` observation -> ``(..., K + 1)`` action values."""
        return self.head(self.features(obs))


class DuelingQNetwork(QNetwork):
    """Dueling DQN: value and advantage streams after the trunk, ``Q = V + A - mean(A)``."""

    def __init__(self, params: Params, hidden: Sequence[int] = (128, 256)) -> None:
        super().__init__(params, hidden)
        del self.head
        self.value = nn.Linear(hidden[-1], 1)
        self.advantage = nn.Linear(hidden[-1], self.n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.features(obs)
        adv = self.advantage(h)
        return self.value(h) + adv - adv.mean(dim=-1, keepdim=True)
