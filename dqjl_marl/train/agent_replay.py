"""A time-major replay of batched multi-agent steps with per-agent n-step targets.

The multi-agent counterpart of :class:`~dqjl_marl.train.seq_replay.SeqReplay`: one row per
batched env step (``width`` envs), each holding the ``(K, 6)`` matrix every agent observes, the
``K`` agents' actions, which agents were acting (``live``) and allowed to yield (``can``), the
demonstrator's per-agent labels (``expert``), the team reward and the row's end flags. The
rewards are the team's (docs/model.md §5), the same for every agent, so the n-step window is
the row's::

    R = sum_{k<L} gamma^k r_{t+k},    y_i = R + gamma^L (1 - term) B_i(s_{t+L})

with ``L <= n`` cut at the row's end or the newest step (as in ``SeqReplay``). The bootstrap
``B_i`` (computed by the learner from what :meth:`AgentReplay.sample` returns) is agent ``i``'s
own value when it is still acting at ``s_{t+L}``, and the team's value (mean over the agents
acting there) once it departed: the team keeps paying ``-N_0`` after a vehicle leaves, and an
agent whose return stopped at its departure would learn that staying in lane 0 (departing
early) beats yielding (staying until the end).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from dqjl_marl.train.seq_replay import n_step_windows


class AgentReplay:
    """Ring buffer of ``capacity_steps`` batched steps of ``width`` envs with ``K`` agents.

    Args:
        capacity_steps: batched steps kept.
        width: envs per batched step.
        n_agents: ``K``.
        seed: seed of the sampling generator.
    """

    FIELDS = ("obs", "action", "live", "can", "expert", "reward", "terminated", "ended",
              "next_obs", "next_live", "next_can")

    def __init__(self, capacity_steps: int, width: int, n_agents: int, seed: int) -> None:
        T, B, K = int(capacity_steps), int(width), int(n_agents)
        self.T, self.B, self.K = T, B, K
        self.obs = torch.zeros((T, B, K, 6))
        self.next_obs = torch.zeros((T, B, K, 6))
        for name in ("action", "live", "can", "expert", "next_live", "next_can"):
            setattr(self, name, torch.zeros((T, B, K), dtype=torch.bool))
        self.reward = torch.zeros((T, B))
        self.terminated = torch.zeros((T, B), dtype=torch.bool)
        self.ended = torch.zeros((T, B), dtype=torch.bool)
        self.pos = 0
        self.filled = 0
        self.generator = torch.Generator().manual_seed(int(seed))

    def __len__(self) -> int:
        return self.filled * self.B

    def add(self, **step: np.ndarray) -> None:
        """One batched step: every field of :data:`FIELDS` as a numpy array with leading
        ``width`` (``action``, ``live``, ``can``, ``expert``, ``next_*``: ``(width, K)``)."""
        if set(step) != set(self.FIELDS):
            raise ValueError(f"add() needs exactly the fields {self.FIELDS}")
        p = self.pos
        for name, value in step.items():
            getattr(self, name)[p] = torch.from_numpy(np.ascontiguousarray(value))
        self.pos = (p + 1) % self.T
        self.filled = min(self.filled + 1, self.T)

    def sample(self, batch_size: int, n_step: int, gamma: float) -> dict[str, torch.Tensor]:
        """A uniform batch of ``batch_size`` (row, step) samples with every agent of the row:
        the n-step team return, the bootstrap step's matrix and agent masks, its termination
        flag and ``gamma^L``."""
        if self.filled == 0:
            raise ValueError("sample from an empty replay")
        t, b, last, ret, discount = n_step_windows(self, batch_size, n_step, gamma)
        return {
            "obs": self.obs[t, b],
            "action": self.action[t, b],
            "live": self.live[t, b],
            "can": self.can[t, b],
            "expert": self.expert[t, b],
            "return": ret,
            "next_obs": self.next_obs[last, b],
            "next_live": self.next_live[last, b],
            "next_can": self.next_can[last, b],
            "terminated": self.terminated[last, b].float(),
            "discount": discount,
        }

    def state_dict(self) -> dict[str, Any]:
        n = self.T if self.filled == self.T else self.filled
        out: dict[str, Any] = {f: getattr(self, f)[:n].clone() for f in self.FIELDS}
        out.update(pos=self.pos, filled=self.filled, T=self.T, B=self.B, K=self.K,
                   generator=self.generator.get_state())
        return out

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if (int(sd["T"]), int(sd["B"]), int(sd["K"])) != (self.T, self.B, self.K):
            raise ValueError(
                f"replay shape {sd['T']} x {sd['B']} x {sd['K']} in the checkpoint differs from "
                f"the config's {self.T} x {self.B} x {self.K} (buffer_size / num_envs)"
            )
        for f in self.FIELDS:
            v = sd[f]
            getattr(self, f)[: v.shape[0]] = v
        self.pos, self.filled = int(sd["pos"]), int(sd["filled"])
        self.generator.set_state(sd["generator"])
