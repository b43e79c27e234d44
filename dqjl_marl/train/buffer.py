"""A uniform replay buffer of preallocated torch tensors.

TorchRL's ``ReplayBuffer(LazyTensorStorage)`` does the same job, but building and indexing
tensordicts costs ~0.1-0.2 ms per add/sample here, which is most of the paper recipe's budget of
~1 ms per env step; this buffer writes and gathers plain tensors. Sampling uses its own seeded
``torch.Generator``, saved in checkpoints, so resumed runs draw the same batches.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class ReplayBuffer:
    """Circular buffer of ``(obs, action, reward, next_obs, next_mask, terminated)``.

    Args:
        capacity: number of transitions kept.
        obs_shape: shape of one observation, ``(K, 6)``.
        n_actions: size of the action mask, ``K + 1``.
        seed: seed of the sampling generator.
    """

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], n_actions: int, seed: int):
        self.capacity = int(capacity)
        self.obs = torch.zeros((capacity, *obs_shape), dtype=torch.float32)
        self.next_obs = torch.zeros((capacity, *obs_shape), dtype=torch.float32)
        self.action = torch.zeros(capacity, dtype=torch.int64)
        self.reward = torch.zeros(capacity, dtype=torch.float32)
        self.terminated = torch.zeros(capacity, dtype=torch.float32)
        self.next_mask = torch.zeros((capacity, n_actions), dtype=torch.bool)
        self.pos = 0
        self.size = 0
        self.generator = torch.Generator().manual_seed(int(seed))

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward, next_obs, next_mask, terminated) -> None:
        """Append a batch of ``B`` transitions (numpy arrays with leading ``B``)."""
        n = len(action)
        idx = (self.pos + np.arange(n)) % self.capacity
        ti = torch.from_numpy(idx)
        self.obs[ti] = torch.from_numpy(obs)
        self.next_obs[ti] = torch.from_numpy(next_obs)
        self.action[ti] = torch.from_numpy(np.asarray(action, dtype=np.int64))
        self.reward[ti] = torch.from_numpy(np.asarray(reward, dtype=np.float32))
        self.terminated[ti] = torch.from_numpy(np.asarray(terminated, dtype=np.float32))
        self.next_mask[ti] = torch.from_numpy(next_mask)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """A uniform batch (with replacement) as a dict of tensors."""
        i = torch.randint(self.size, (batch_size,), generator=self.generator)
        return {
            "obs": self.obs[i],
            "action": self.action[i],
            "reward": self.reward[i],
            "next_obs": self.next_obs[i],
            "next_mask": self.next_mask[i],
            "terminated": self.terminated[i],
        }

    _FIELDS = ("obs", "next_obs", "action", "reward", "terminated", "next_mask")

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {f: getattr(self, f)[: self.size].clone() for f in self._FIELDS}
        out.update(pos=self.pos, size=self.size, capacity=self.capacity,
                   generator=self.generator.get_state())
        return out

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if int(sd["capacity"]) != self.capacity:
            raise ValueError(
                f"replay buffer capacity {sd['capacity']} in the checkpoint differs from the "
                f"config's buffer_size {self.capacity}"
            )
        n = int(sd["size"])
        for f in self._FIELDS:
            getattr(self, f)[:n] = sd[f]
        self.pos, self.size = int(sd["pos"]), n
        self.generator.set_state(sd["generator"])
