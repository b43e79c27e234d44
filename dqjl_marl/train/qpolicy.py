"""The greedy masked policy of a centralized Q-network (numpy core state in, instructions out).

Its own module so that the trainers' final evaluation (:mod:`dqjl_marl.train.evaluate`) can
build it without importing the run loaders of :mod:`dqjl_marl.train.policy` (which import the
trainers: that was an import cycle).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dqjl_marl.core.dynamics import central_instructions
from dqjl_marl.core.observation import action_mask, learner_observation
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.policies.rules import Policy


class QPolicy(Policy):
    """Greedy masked policy of a Q-network.

    Args:
        model: a :class:`~dqjl_marl.train.networks.QNetwork` (``(B, K, F) -> (B, K + 1)``); its
            ``observation`` attribute (default ``central``) names the rows it reads.
        name: shown in tables, e.g. ``ddqn@<run-folder>``.
    """

    def __init__(self, model: Any, name: str = "qnet") -> None:
        self.model = model.eval()
        self.name = name
        self.n_slots = int(model.n_slots)
        # The observation the network was trained on (the paper's rows unless it says).
        self.observe = learner_observation(getattr(model, "observation", "central"))[0]

    def actions(self, state: State) -> np.ndarray:
        """``(B,)`` centralized actions (``K`` = instruct nobody)."""
        import torch

        if state.n_slots != self.n_slots:
            raise ValueError(
                f"policy {self.name} was trained with K = {self.n_slots} slots; "
                f"the state has {state.n_slots}"
            )
        with torch.no_grad():
            q = self.model(torch.from_numpy(self.observe(state)))
            mask = torch.from_numpy(action_mask(state))
            q = torch.where(mask, q, torch.finfo(q.dtype).min)
            return q.argmax(-1).numpy()

    def __call__(self, state: State, params: Params) -> np.ndarray:
        return central_instructions(state, self.actions(state))
