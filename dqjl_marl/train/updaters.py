"""The DQN update, two implementations with the same numbers.

- :class:`TorchRLUpdater`: TorchRL's ``DQNLoss`` (``double_dqn`` for Double DQN) over a
  ``QValueActor`` with ``action_mask_key``, ``HardUpdate`` for the target network, batches as
  tensordicts. The reference.
- :class:`FastUpdater`: the same TD target written on plain tensors. TorchRL's tensordict
  plumbing costs ~1.5 ms per update here (the paper's MLP itself ~1 ms), and the paper recipe
  makes one update per env step, so this halves its wall time. ``tests/train`` checks that both
  give the same loss and the same parameters after a step on the same batch.

Both: ``Q(s, a)`` of the online network against ``r + gamma (1 - terminated) Q'(s', a')``, with
``a'`` the masked argmax of the target network (DQN) or of the online network (Double DQN) and
``Q'`` the target network; masked actions of ``s'`` never give the bootstrap value.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from dqjl_marl.train.config import TrainConfig
from dqjl_marl.train.variants import get_variant


def make_optimizer(params, lr: float) -> torch.optim.Optimizer:
    """Adam; the fused CPU kernel saves ~20% of the step where this torch build has it."""
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # pragma: no cover - older torch
        return torch.optim.Adam(params, lr=lr)


def masked_values(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Action values with masked actions set to the dtype's minimum (as TorchRL does)."""
    return torch.where(mask, q, torch.finfo(q.dtype).min)


class FastUpdater:
    """Hand-written DQN / Double DQN update (see the module docstring)."""

    def __init__(self, model: nn.Module, cfg: TrainConfig) -> None:
        self.model = model
        self.target = copy.deepcopy(model).requires_grad_(False)
        self.double = get_variant(cfg.variant).double
        self.gamma = cfg.gamma
        self.loss_name = cfg.loss
        self.grad_clip = cfg.grad_clip
        self.target_update = cfg.target_update
        self.optimizer = make_optimizer(model.parameters(), cfg.lr)
        self.n_updates = 0

    def loss(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        q = self.model(b["obs"]).gather(1, b["action"][:, None]).squeeze(1)
        with torch.no_grad():
            q_next_target = self.target(b["next_obs"])
            if self.double:
                a_next = masked_values(self.model(b["next_obs"]), b["next_mask"]).argmax(1)
                v_next = q_next_target.gather(1, a_next[:, None]).squeeze(1)
            else:
                v_next = masked_values(q_next_target, b["next_mask"]).max(1).values
            y = b["reward"] + self.gamma * (1.0 - b["terminated"]) * v_next
        if self.loss_name == "l2":
            return F.mse_loss(q, y)
        return F.smooth_l1_loss(q, y)

    def update(self, b: dict[str, torch.Tensor]) -> float:
        loss = self.loss(b)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        self.n_updates += 1
        if self.n_updates % self.target_update == 0:
            self.target.load_state_dict(self.model.state_dict())
        return float(loss.detach())

    def state_dict(self) -> dict[str, Any]:
        return {
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.target.load_state_dict(sd["target"])
        self.optimizer.load_state_dict(sd["optimizer"])
        self.n_updates = int(sd["n_updates"])


def make_qvalue_actor(model: nn.Module, n_actions: int):
    """The TorchRL actor: ``observation`` (+ ``action_mask``) -> ``action_value``, ``action``."""
    from torchrl.data import Categorical
    from torchrl.modules import QValueActor

    return QValueActor(
        model,
        in_keys=["observation"],
        spec=Categorical(n_actions),
        action_space="categorical",
        action_mask_key="action_mask",
    )


def to_tensordict(b: dict[str, torch.Tensor]):
    """A replay batch in TorchRL's layout (``next`` sub-tensordict)."""
    from tensordict import TensorDict

    n = b["action"].shape[0]
    term = b["terminated"].bool()[:, None]
    return TensorDict(
        {
            "observation": b["obs"],
            # The loss reads Q(s, a) of the stored action; the current mask only shapes the
            # actor's greedy output, which the loss ignores, so the buffer does not store it.
            "action_mask": torch.ones_like(b["next_mask"]),
            "action": b["action"],
            "next": {
                "observation": b["next_obs"],
                "action_mask": b["next_mask"],
                "reward": b["reward"][:, None],
                "terminated": term,
                "truncated": torch.zeros_like(term),
                "done": term,
            },
        },
        batch_size=[n],
    )


class TorchRLUpdater:
    """DQN update through TorchRL's ``DQNLoss`` and ``HardUpdate`` (the reference path)."""

    def __init__(self, model: nn.Module, cfg: TrainConfig) -> None:
        from torchrl.objectives import DQNLoss, HardUpdate

        self.model = model
        n_actions = model.n_actions
        self.actor = make_qvalue_actor(model, n_actions)
        self.loss_module = DQNLoss(
            self.actor,
            loss_function=cfg.loss,
            delay_value=True,
            double_dqn=get_variant(cfg.variant).double,
            action_space="categorical",
        )
        self.loss_module.make_value_estimator(gamma=cfg.gamma)
        # HardUpdate copies when its counter (0, 1, ...) equals the interval, i.e. every
        # interval + 1 steps; interval = target_update - 1 gives a copy every target_update
        # gradient steps, as SPEC 10 says (and as FastUpdater does).
        self.target_updater = HardUpdate(
            self.loss_module, value_network_update_interval=cfg.target_update - 1
        )
        self.grad_clip = cfg.grad_clip
        self.optimizer = make_optimizer(self.loss_module.parameters(), cfg.lr)
        self.n_updates = 0

    def loss(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.loss_module(to_tensordict(b))["loss"]

    def update(self, b: dict[str, torch.Tensor]) -> float:
        loss = self.loss(b)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.loss_module.parameters(), self.grad_clip)
        self.optimizer.step()
        self.target_updater.step()
        self.n_updates += 1
        return float(loss.detach())

    def state_dict(self) -> dict[str, Any]:
        return {
            "loss_module": self.loss_module.state_dict(),
            "target_updater": self.target_updater.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.loss_module.load_state_dict(sd["loss_module"])
        self.target_updater.load_state_dict(sd["target_updater"])
        self.optimizer.load_state_dict(sd["optimizer"])
        self.n_updates = int(sd["n_updates"])


UPDATERS = {"fast": FastUpdater, "torchrl": TorchRLUpdater}


def make_updater(model: nn.Module, cfg: TrainConfig):
    return UPDATERS[cfg.update_impl](model, cfg)
