"""A time-major replay of batched env steps with n-step targets computed at sampling time.

TorchRL's ``MultiStep`` transform folds n-step returns into a collector's output before it
reaches the buffer, one window per transition; the trainers of this package step the numpy core
directly (no collector), and the learning recipe keeps the per-step rewards so that ``n_step``
can change without re-collecting and so that a window that meets the newest data is simply
shorter (no transition waits ``n`` steps to enter the buffer). Hence this small buffer: one row
per batched env step (``num_envs`` columns), and :meth:`SeqReplay.sample` gathers the windows.

An n-step target from step ``t`` of env ``b`` (rewards ``r``, discount ``gamma``)::

    R = sum_{k<L} gamma^k r_{t+k},    target = R + gamma^L (1 - term) max_a Q'(s_{t+L}, a)

where ``L <= n`` stops early at the step where the episode ended (terminated or truncated) or at
the newest step written; ``term`` is the termination flag of step ``t + L - 1``, so a truncated
episode (``T_max``) bootstraps from its true final observation and a terminated one does not.
"""

from __future__ import annotations

from typing import Any

import torch


def n_step_windows(buf: Any, batch_size: int, n_step: int, gamma: float):
    """Draw ``batch_size`` uniform (step, env) samples from a time-major ring ``buf`` (its
    ``reward`` and ``ended`` ``(T, B)``, ``pos``, ``filled``, ``T``, ``B`` and ``generator``)
    and their n-step windows (see the module docstring). Returns ``(t, b, last, R, gamma^L)``:
    the sampled steps and env columns, the window's last step, its discounted reward sum and
    the bootstrap discount. Shared by :class:`SeqReplay` and the multi-agent replay."""
    g = buf.generator
    # Step indices counted back from the newest one (age 0), then env columns.
    age = torch.randint(buf.filled, (batch_size,), generator=g)
    b = torch.randint(buf.B, (batch_size,), generator=g)
    t = (buf.pos - 1 - age) % buf.T
    k = torch.arange(n_step)
    idx = (t[:, None] + k[None, :]) % buf.T  # (N, n)
    written = k[None, :] <= age[:, None]
    ended = buf.ended[idx, b[:, None]] & written
    # alive_k: step t + k belongs to the window (no end strictly before it, and written).
    before = torch.cumsum(ended.long(), dim=1) - ended.long()
    alive = written & (before == 0)
    L = alive.sum(dim=1)  # >= 1
    disc = gamma ** k.to(torch.float32)
    ret = (buf.reward[idx, b[:, None]] * disc[None, :] * alive).sum(dim=1)
    last = (t + L - 1) % buf.T
    return t, b, last, ret, torch.pow(torch.tensor(gamma), L.to(torch.float32))


class SeqReplay:
    """Ring buffer of ``capacity_steps`` batched steps of ``width`` envs.

    Args:
        capacity_steps: batched steps kept (``capacity_steps * width`` transitions).
        width: envs per batched step (the trainer's ``num_envs``).
        obs_shape: one observation's shape, ``(K, 6)``.
        n_actions: ``K + 1``.
        seed: seed of the sampling generator.
    """

    FIELDS = ("obs", "action", "reward", "terminated", "ended", "next_obs", "next_mask", "expert")

    def __init__(
        self, capacity_steps: int, width: int, obs_shape: tuple[int, ...], n_actions: int,
        seed: int,
    ) -> None:
        T, B = int(capacity_steps), int(width)
        self.T, self.B = T, B
        self.obs = torch.zeros((T, B, *obs_shape))
        self.next_obs = torch.zeros((T, B, *obs_shape))
        self.next_mask = torch.zeros((T, B, n_actions), dtype=torch.bool)
        self.action = torch.zeros((T, B), dtype=torch.long)
        self.expert = torch.zeros((T, B), dtype=torch.long)
        self.reward = torch.zeros((T, B))
        self.terminated = torch.zeros((T, B), dtype=torch.bool)
        self.ended = torch.zeros((T, B), dtype=torch.bool)
        self.pos = 0
        self.filled = 0
        self.generator = torch.Generator().manual_seed(int(seed))

    def __len__(self) -> int:
        return self.filled * self.B

    def add(self, obs, action, reward, terminated, ended, next_obs, next_mask, expert) -> None:
        """One batched step: numpy arrays with leading ``width``."""
        p = self.pos
        self.obs[p] = torch.from_numpy(obs)
        self.next_obs[p] = torch.from_numpy(next_obs)
        self.next_mask[p] = torch.from_numpy(next_mask)
        self.action[p] = torch.from_numpy(action)
        self.expert[p] = torch.from_numpy(expert)
        self.reward[p] = torch.from_numpy(reward)
        self.terminated[p] = torch.from_numpy(terminated)
        self.ended[p] = torch.from_numpy(ended)
        self.pos = (p + 1) % self.T
        self.filled = min(self.filled + 1, self.T)

    def sample(self, batch_size: int, n_step: int, gamma: float) -> dict[str, torch.Tensor]:
        """A uniform batch with the n-step return, bootstrap observation, mask, flag and
        discount of each sampled transition (see the module docstring)."""
        if self.filled == 0:
            raise ValueError("sample from an empty replay")
        t, b, last, ret, discount = n_step_windows(self, batch_size, n_step, gamma)
        return {
            "obs": self.obs[t, b],
            "action": self.action[t, b],
            "expert": self.expert[t, b],
            "return": ret,
            "next_obs": self.next_obs[last, b],
            "next_mask": self.next_mask[last, b],
            "terminated": self.terminated[last, b].float(),
            "discount": discount,
        }

    def state_dict(self) -> dict[str, Any]:
        n = self.filled
        out: dict[str, Any] = {f: getattr(self, f)[:n].clone() for f in self.FIELDS}
        if n == self.T:  # full ring: keep every row (they are all in use)
            out = {f: getattr(self, f).clone() for f in self.FIELDS}
        out.update(pos=self.pos, filled=self.filled, T=self.T, B=self.B,
                   generator=self.generator.get_state())
        return out

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if int(sd["T"]) != self.T or int(sd["B"]) != self.B:
            raise ValueError(
                f"replay shape {sd['T']} x {sd['B']} in the checkpoint differs from the "
                f"config's {self.T} x {self.B} (buffer_size / num_envs)"
            )
        for f in self.FIELDS:
            v = sd[f]
            getattr(self, f)[: v.shape[0]] = v
        self.pos, self.filled = int(sd["pos"]), int(sd["filled"])
        self.generator.set_state(sd["generator"])
