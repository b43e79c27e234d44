"""Native batched TorchRL environment over the vectorised numpy core (the training fast path).

Description:
    The paper's centralized controller (docs/model.md §3, §5, §6) as a TorchRL ``EnvBase`` with
    ``batch_size=[B]``: one :class:`dqjl_marl.core.State` of ``B`` rows is stepped at once, so
    ``B`` environments cost one vectorised core step. Independent of the Gymnasium env.

Action Space:
    ``action``: ``Categorical(K + 1)`` index per row (TorchRL's ``QValueModule`` with
    ``action_space="categorical"`` writes it). ``a < K`` instructs slot ``a``; ``a = K`` nobody.
    A masked action (``action_mask`` False) is a no-op, as in the Gymnasium env; an index out
    of range or a float/bool action tensor (``3.7``) raises ``ValueError`` (a one-hot
    ``(B, K + 1)`` tensor is also accepted). With
    ``rho < 1`` the mask excludes unconnected vehicles (they yield by the siren rule).

Observation Space:
    ``observation``: ``(B, K, 6)`` float32 rows ``[x, y, v, z, b*, l]`` in SI units
    (:func:`dqjl_marl.core.observation.central`); ``action_mask``: ``(B, K + 1)`` bool;
    logging keys ``clear_time`` [s] (``-1`` until lane 0 has cleared), ``collided`` (bool) and
    ``episode_return``, all ``(B, 1)``.

Rewards:
    ``reward`` ``(B, 1)``: ``-N_0`` per step, the collision reward on a collision (docs/model.md
    §5).

Starting State:
    Random scenarios of the preset's training distribution; episode keys come from a numpy
    Generator seeded by ``set_seed`` (default seed 0), so runs are reproducible.

Episode End:
    ``terminated`` when lane 0 is clear or on a collision, ``truncated`` at ``T_max``;
    ``done = terminated | truncated``. Finished rows are reset by ``reset()`` with a ``_reset``
    mask (TorchRL's ``step_and_maybe_reset`` and collectors do this): only those rows get fresh
    episodes (:func:`dqjl_marl.core.where`).

Arguments:
    params: scenario preset name, YAML path or :class:`~dqjl_marl.core.Params` (default paper).
    batch_size: number of environments ``B``.
    seed: seed of the episode-key generator.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dqjl_marl import core
from dqjl_marl.core.observation import CENTRAL_DIM
from dqjl_marl.core.params import Params


class DQJLTorchEnv(EnvBase):
    """Batched DQJL centralized env for TorchRL (see the module docstring)."""

    def __init__(
        self,
        params: str | Params = "paper",
        batch_size: int = 1,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size = {batch_size!r} is invalid; valid: an integer >= 1")
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.params = params if isinstance(params, Params) else core.make_params(params)
        B, K, A = batch_size, self.params.K, self.params.n_actions
        self.observation_spec = Composite(
            observation=Unbounded((B, K, CENTRAL_DIM), dtype=torch.float32, device=device),
            action_mask=Binary(n=A, shape=(B, A), dtype=torch.bool, device=device),
            clear_time=Unbounded((B, 1), dtype=torch.float32, device=device),
            collided=Binary(n=1, shape=(B, 1), dtype=torch.bool, device=device),
            episode_return=Unbounded((B, 1), dtype=torch.float32, device=device),
            shape=(B,),
            device=device,
        )
        self.action_spec = Categorical(A, shape=(B,), dtype=torch.int64, device=device)
        self.reward_spec = Unbounded((B, 1), dtype=torch.float32, device=device)
        done = Categorical(2, shape=(B, 1), dtype=torch.bool, device=device)
        self.done_spec = Composite(
            done=done.clone(),
            terminated=done.clone(),
            truncated=done.clone(),
            shape=(B,),
            device=device,
        )
        self._rng = np.random.default_rng(0)
        self.state: core.State | None = None
        self._set_seed(seed)

    # --- helpers --------------------------------------------------------------------------
    def _fresh(self) -> core.State:
        keys = core.keys_from_generator(self._rng, int(self.batch_size[0]))
        return core.sample(self.params, keys)

    def _obs(self, s: core.State) -> dict[str, torch.Tensor]:
        dev = self.device
        clear = np.where(np.isnan(s.clear_time), -1.0, s.clear_time).astype(np.float32)
        return {
            "observation": torch.from_numpy(core.observation.central(s)).to(dev),
            "action_mask": torch.from_numpy(core.observation.action_mask(s)).to(dev),
            "clear_time": torch.from_numpy(clear[:, None]).to(dev),
            "collided": torch.from_numpy(s.collided[:, None].copy()).to(dev),
            "episode_return": torch.from_numpy(s.ep_return[:, None].astype(np.float32)).to(dev),
        }

    def _dones(self, s: core.State) -> dict[str, torch.Tensor]:
        t = torch.from_numpy(s.terminated[:, None].copy()).to(self.device)
        tr = torch.from_numpy(s.truncated[:, None].copy()).to(self.device)
        return {"terminated": t, "truncated": tr, "done": t | tr}

    # --- EnvBase API --------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        fresh = self._fresh()
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1).cpu().numpy().astype(bool)
        if self.state is None or mask is None:
            self.state = fresh
        else:
            self.state = core.where(mask, fresh, self.state)
        return TensorDict(
            {**self._obs(self.state), **self._dones(self.state)},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = tensordict.get("action")
        if a.shape[-1:] == (self.params.n_actions,) and a.ndim == 2:  # one-hot input
            a = a.argmax(-1)
        elif a.dtype.is_floating_point or a.dtype.is_complex or a.dtype == torch.bool:
            # as the Gymnasium env: 3.7 is not an action (a cast would truncate it to 3)
            raise ValueError(
                f"action must be an integer tensor (Categorical index 0..{self.params.K}) or a "
                f"one-hot (B, {self.params.n_actions}) tensor, got dtype {a.dtype}: "
                f"{a.reshape(-1)[:8].tolist()}"
            )
        actions = a.reshape(-1).cpu().numpy().astype(np.int64)
        if actions.min() < 0 or actions.max() > self.params.K:
            raise ValueError(f"action {actions.tolist()} out of range; valid: 0..{self.params.K}")
        s = self.state
        valid = core.observation.action_mask(s)[np.arange(len(actions)), actions]
        actions = np.where(valid, actions, self.params.K)  # masked action: a no-op
        self.state, res = core.step(s, core.central_instructions(s, actions), self.params)
        reward = torch.from_numpy(res.reward.astype(np.float32)[:, None]).to(self.device)
        return TensorDict(
            {**self._obs(self.state), **self._dones(self.state), "reward": reward},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
