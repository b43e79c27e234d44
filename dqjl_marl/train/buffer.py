"""A uniform replay buffer of a preallocated torch table.

TorchRL's ``ReplayBuffer(LazyTensorStorage)`` does the same job, but building and indexing
tensordicts costs ~0.1-0.2 ms per add/sample here, a large part of the paper recipe's budget of
~0.75 ms per env step; this buffer writes and gathers rows of one plain tensor. Sampling uses its
own seeded ``torch.Generator``, saved in checkpoints, so resumed runs draw the same batches.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class ReplayBuffer:
    """Circular buffer of ``(obs, action, reward, next_obs, next_mask, terminated)``.

    All fields of a transition are one row of a single float32 table (actions, flags and mask
    bits are small integers, exact in float32), so adding is one row write and sampling one
    ``index_select``; the fields are column slices of the sampled rows.

    Args:
        capacity: number of transitions kept.
        obs_shape: shape of one observation, ``(K, 6)``.
        n_actions: size of the action mask, ``K + 1``.
        seed: seed of the sampling generator.
    """

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], n_actions: int, seed: int):
        self.capacity = int(capacity)
        self.obs_shape = tuple(obs_shape)
        self.n_actions = int(n_actions)
        d = int(np.prod(obs_shape))
        # columns: obs | next_obs | next_mask | action | reward | terminated
        self._cols = {
            "obs": slice(0, d), "next_obs": slice(d, 2 * d),
            "next_mask": slice(2 * d, 2 * d + n_actions),
        }
        self._a, self._r, self._t = 2 * d + n_actions, 2 * d + n_actions + 1, 2 * d + n_actions + 2
        self.data = torch.zeros((capacity, self._t + 1), dtype=torch.float32)
        self.pos = 0
        self.size = 0
        self.generator = torch.Generator().manual_seed(int(seed))

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward, next_obs, next_mask, terminated) -> None:
        """Append a batch of ``B`` transitions (numpy arrays with leading ``B``)."""
        n = len(action)
        rows = np.concatenate([
            obs.reshape(n, -1), next_obs.reshape(n, -1), next_mask,
            np.asarray(action).reshape(n, 1), np.asarray(reward).reshape(n, 1),
            np.asarray(terminated).reshape(n, 1),
        ], axis=1, dtype=np.float32)
        if self.pos + n <= self.capacity:
            self.data[self.pos:self.pos + n] = torch.from_numpy(rows)
        else:
            idx = (self.pos + np.arange(n)) % self.capacity
            self.data[torch.from_numpy(idx)] = torch.from_numpy(rows)
        self.pos = int((self.pos + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)

    def _fields(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        n = rows.shape[0]
        c = self._cols
        return {
            "obs": rows[:, c["obs"]].reshape(n, *self.obs_shape),
            "action": rows[:, self._a].long(),
            "reward": rows[:, self._r],
            "next_obs": rows[:, c["next_obs"]].reshape(n, *self.obs_shape),
            "next_mask": rows[:, c["next_mask"]].bool(),
            "terminated": rows[:, self._t],
        }

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """A uniform batch (with replacement) as a dict of tensors."""
        i = torch.randint(self.size, (batch_size,), generator=self.generator)
        return self._fields(self.data.index_select(0, i))

    _FIELDS = ("obs", "next_obs", "action", "reward", "terminated", "next_mask")

    def state_dict(self) -> dict[str, Any]:
        # The checkpoint keeps one tensor per field (its dtype), as before the single table.
        f = self._fields(self.data[: self.size])
        out: dict[str, Any] = {k: f[k].clone() for k in self._FIELDS}
        out["terminated"] = out["terminated"].float()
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
        rows = self.data[:n]
        for k in ("obs", "next_obs", "next_mask"):
            rows[:, self._cols[k]] = sd[k].reshape(n, -1).float()
        rows[:, self._a] = sd["action"].float()
        rows[:, self._r] = sd["reward"].float()
        rows[:, self._t] = sd["terminated"].float()
        self.pos, self.size = int(sd["pos"]), n
        self.generator.set_state(sd["generator"])
