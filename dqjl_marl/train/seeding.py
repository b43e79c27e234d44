"""The one seeding function of the trainers.

:func:`seed_everything` seeds torch's global generator (network initialisation, TorchRL's
exploration modules) and returns :class:`Seeds`, from which a trainer takes one numpy
Generator per named stream, ``numpy.random.default_rng([seed, stream])``. Streams are fixed
numbers, so adding a stream never changes the numbers of another (and the runs written before
this module existed are reproduced bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Stream numbers: episode keys of the batched-core trainers' env rows (``reset``), their
#: exploration draws (``explore``), the multi-agent learners' episode keys (``episode``), the
#: centralized learning recipe's demonstration episodes (``demos``) and the per-agent one's
#: (``agent_demos``: number 2, the number that trainer drew them with before it had a stream
#: name; it has no ``episode`` stream), PQN's minibatch order (``minibatch``) and the
#: centralized recipe's planner demonstrator (``teacher``) and its risk head's DAgger rounds
#: after training (``risk_rounds``: round ``r`` draws ``[seed, 6, r]`` and ``[seed, 6, r, 1]``)
#: and the Q-network's refit before them (``q_refit``: its initialisation, split and batches).
STREAMS = {"reset": 0, "explore": 1, "episode": 2, "demos": 3, "agent_demos": 2,
           "minibatch": 4, "teacher": 5, "risk_rounds": 6, "q_refit": 7}


@dataclass(frozen=True)
class Seeds:
    """The run's seed and its named numpy streams."""

    seed: int

    def generator(self, stream: str) -> np.random.Generator:
        """A fresh Generator of ``stream`` (one of :data:`STREAMS`)."""
        if stream not in STREAMS:
            raise ValueError(f"unknown seed stream {stream!r}; valid: {', '.join(STREAMS)}")
        return np.random.default_rng([self.seed, STREAMS[stream]])


def seed_everything(seed: int) -> Seeds:
    """Seed torch's global generator with ``seed``; returns the run's :class:`Seeds`."""
    import torch

    torch.manual_seed(seed)
    return Seeds(int(seed))
