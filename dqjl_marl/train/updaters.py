"""The DQN update, two implementations with the same numbers.

- :class:`TorchRLUpdater`: TorchRL's ``DQNLoss`` (``double_dqn`` for Double DQN) over a
  ``QValueActor`` with ``action_mask_key``, ``HardUpdate`` for the target network, batches as
  tensordicts. The reference.
- :class:`FastUpdater`: the same TD target and its gradient written on plain tensors (no
  autograd, no tensordicts). TorchRL's path costs ~2.4 ms per update here and autograd over the
  plain network still ~1.2 ms; the paper recipe makes one update per env step, so the update is
  most of its wall time. ``tests/train`` checks that both give the same loss and the same
  parameters (to float rounding) after several steps on the same batches.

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

from dqjl_marl.train.dqn_config import TrainConfig
from dqjl_marl.train.networks import DuelingQNetwork
from dqjl_marl.train.variants import get_variant


def make_optimizer(params, lr: float) -> torch.optim.Optimizer:
    """Adam; the fused CPU kernel saves ~20% of the step where this torch build has it (the
    plain Adam where it lacks the kernel, ``torch._fused_adam_``)."""
    if getattr(torch, "_fused_adam_", None) is None:
        return torch.optim.Adam(params, lr=lr)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # pragma: no cover - older torch
        return torch.optim.Adam(params, lr=lr)


def gradient_step(loss: torch.Tensor, optimizer: torch.optim.Optimizer, module: nn.Module,
                  grad_clip: float | None, what: str) -> None:
    """One optimizer step on ``loss`` (gradients clipped at ``grad_clip``, if set); a
    non-finite loss raises ``FloatingPointError("non-finite " + what)`` before any change.
    Shared by the learning recipe's Q-network updater (:mod:`~dqjl_marl.train.dqfd_learner`) and
    its risk head's learner (:mod:`~dqjl_marl.train.risk_head`)."""
    if not torch.isfinite(loss):
        raise FloatingPointError(f"non-finite {what}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip is not None:
        nn.utils.clip_grad_norm_(module.parameters(), grad_clip)
    optimizer.step()


_TINY = torch.tensor([1e-38])


def flushes_denormals() -> bool:
    """Whether this thread flushes subnormal floats to zero now (torch has a setter only:
    ``1e-38 * 0.01`` is subnormal, and 0 when flushing)."""
    return bool((_TINY * 0.01).item() == 0.0)


_LOWEST = {torch.float32: torch.tensor(torch.finfo(torch.float32).min)}


def masked_values(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Action values with masked actions set to the dtype's minimum (as TorchRL does)."""
    lowest = _LOWEST.get(q.dtype)  # a 0-d tensor: a Python scalar is converted every call
    return torch.where(mask, q, torch.finfo(q.dtype).min if lowest is None else lowest)


def _linears(model: nn.Module) -> tuple[list[nn.Linear], list[nn.Linear]]:
    """The trunk's layers and the head layers (``[head]`` or ``[value, advantage]``)."""
    trunk = [m for m in model.trunk if isinstance(m, nn.Linear)]
    if isinstance(model, DuelingQNetwork):
        return trunk, [model.value, model.advantage]
    return trunk, [model.head]


class FastUpdater:
    """DQN / Double DQN update with hand-written gradients (see the module docstring).

    Why not autograd: at the paper's sizes (batch 64, ``120 -> 128 -> 256 -> 21``) the matrix
    products take ~0.28 ms of an update and the autograd graph, the module calls and the
    optimizer's Python wrapper most of the rest (~1.2 ms in all). The network is two
    ``addmm`` + ReLU layers and a linear (or dueling) head, whose gradients are a few matrix
    products; computing them directly, with one forward of the online network over ``s`` and
    ``s'`` together, costs about half (0.62 ms measured alone). The parameters, the optimizer
    (``torch.optim.Adam``, whose ``.grad`` tensors this writes) and the checkpoints are those
    of the ``nn.Module``; ``tests/train`` checks loss and parameters against TorchRL's
    ``DQNLoss`` (to float rounding) for every variant, both losses and gradient clipping.
    """

    def __init__(self, model: nn.Module, cfg: TrainConfig) -> None:
        self.model = model
        self.target = copy.deepcopy(model).requires_grad_(False)
        self.double = get_variant(cfg.variant).double
        self.dueling = isinstance(model, DuelingQNetwork)
        self.gamma = cfg.gamma
        self.loss_name = cfg.loss
        self.grad_clip = cfg.grad_clip
        self.target_update = cfg.target_update
        self.optimizer = make_optimizer(model.parameters(), cfg.lr)
        self._adam: tuple | None = None  # the optimizer's tensors, see _adam_step
        self.n_updates = 0
        self.trunk, self.heads = _linears(model)
        for p in model.parameters():  # written in place by _backward, read by Adam
            p.grad = torch.zeros_like(p)
        # (W^T, b) of each layer, trunk then head(s): views that follow the in-place updates
        # of Adam and load_state_dict, made once (a .t() call costs as much as a small op).
        self.online_layers = [(lin.weight.t(), lin.bias) for lin in (*self.trunk, *self.heads)]
        t_trunk, t_heads = _linears(self.target)
        self.target_layers = [(lin.weight.t(), lin.bias) for lin in (*t_trunk, *t_heads)]
        self.n_trunk = len(self.trunk)
        # The flattened per-feature divisors of the model's input normalisation.
        self.scale = model.scale.repeat(model.n_slots)

    # -- forward ---------------------------------------------------------------------------
    def _forward(self, x: torch.Tensor, layers) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Action values of the normalised flat input ``x`` and the trunk's activations
        (``F.linear`` is this ``addmm``, so the values equal the module's)."""
        acts = [x]
        for wt, b in layers[: self.n_trunk]:
            x = torch.addmm(b, x, wt).relu_()
            acts.append(x)
        if not self.dueling:
            wt, b = layers[-1]
            return torch.addmm(b, x, wt), acts
        (wv, bv), (wa, ba) = layers[-2:]
        adv = torch.addmm(ba, x, wa)
        return torch.addmm(bv, x, wv) + adv - adv.mean(dim=-1, keepdim=True), acts

    def _inputs(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.reshape(obs.shape[0], -1) / self.scale

    def q_values(self, obs: torch.Tensor) -> torch.Tensor:
        """The online network's action values ``(B, K + 1)`` of ``(B, K, 6)`` observations."""
        with torch.no_grad():
            return self._forward(self._inputs(obs), self.online_layers)[0]

    # -- the update ------------------------------------------------------------------------
    def _td(self, b: dict[str, torch.Tensor]):
        """Online values and activations of ``s`` (and ``s'``), and the TD error ``q - y``."""
        n = b["action"].shape[0]
        xx = self._inputs(torch.cat([b["obs"], b["next_obs"]]))  # s rows, then s' rows
        x, x_next = xx[:n], xx[n:]
        q_next_target = self._forward(x_next, self.target_layers)[0]
        if self.double:  # one pass of the online network over s and s'
            q_all, acts = self._forward(xx, self.online_layers)
            q = q_all[:n]
            a_next = masked_values(q_all[n:], b["next_mask"]).argmax(1)
            v_next = q_next_target.gather(1, a_next[:, None]).squeeze(1)
        else:
            q, acts = self._forward(x, self.online_layers)
            v_next = masked_values(q_next_target, b["next_mask"]).max(1).values
        y = torch.addcmul(b["reward"], 1.0 - b["terminated"], v_next, value=self.gamma)
        q_sa = q.gather(1, b["action"][:, None]).squeeze(1)
        return q_sa, [a[:n] for a in acts], q_sa - y

    def loss(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """The TD loss of a batch (no gradient)."""
        with torch.no_grad():
            q_sa, _, d = self._td(b)
            y = q_sa - d
            return F.mse_loss(q_sa, y) if self.loss_name == "l2" else F.smooth_l1_loss(q_sa, y)

    def _backward(self, acts: list[torch.Tensor], action: torch.Tensor, d: torch.Tensor) -> None:
        """Write the loss gradient into every parameter's ``.grad``."""
        n = d.shape[0]
        # d loss / d Q(s, a): mean squared error 2 d / n; smooth L1 (beta 1) clamp(d) / n.
        g = d * (2.0 / n) if self.loss_name == "l2" else d.clamp(-1.0, 1.0) / n
        gq = torch.zeros((n, self.model.n_actions), dtype=g.dtype).scatter_(
            1, action[:, None], g[:, None])
        h = acts[-1]
        if not self.dueling:
            head = self.heads[0]
            torch.mm(gq.t(), h, out=head.weight.grad)
            torch.sum(gq, 0, out=head.bias.grad)
            dh = torch.mm(gq, head.weight)
        else:  # Q = V + A - mean(A)
            value, adv = self.heads
            gv = gq.sum(1, keepdim=True)
            ga = gq - gq.mean(1, keepdim=True)
            torch.mm(gv.t(), h, out=value.weight.grad)
            torch.sum(gv, 0, out=value.bias.grad)
            torch.mm(ga.t(), h, out=adv.weight.grad)
            torch.sum(ga, 0, out=adv.bias.grad)
            dh = torch.addmm(torch.mm(gv, value.weight), ga, adv.weight)
        for i in range(self.n_trunk - 1, -1, -1):
            lin = self.trunk[i]
            # ReLU's gradient, with autograd's own kernel (a comparison + masked fill of
            # these shapes costs ~15x more on the CPU)
            dh = torch.ops.aten.threshold_backward(dh, acts[i + 1], 0)
            torch.mm(dh.t(), acts[i], out=lin.weight.grad)
            torch.sum(dh, 0, out=lin.bias.grad)
            if i:
                dh = torch.mm(dh, lin.weight)

    def _adam_step(self) -> None:
        """``self.optimizer.step()``, through torch's fused Adam kernel once its state exists.

        The same kernel, on the optimizer's own state tensors, with the same step counting as
        ``Adam.step(fused=True)`` (so checkpoints and numbers are the optimizer's; a test checks
        them equal); this skips its per-call wrapper, state lookup and tensor grouping (~0.1 ms
        a step, a tenth of the paper recipe's per-step budget).
        """
        group = self.optimizer.param_groups[0]
        # torch's private kernel (Adam(fused=True)'s own) may be missing from a torch build:
        # then the public step.
        fused_adam = getattr(torch, "_fused_adam_", None)
        if fused_adam is None:
            self.optimizer.step()
            return
        if self._adam is None or not group.get("fused"):
            self.optimizer.step()  # creates the state
            st = self.optimizer.state
            params = [p for g in self.optimizer.param_groups for p in g["params"]]
            # The per-parameter step counters (equal: every parameter steps every time) become
            # 0-d views of one tensor, counted up in one call (the optimizer's own foreach add
            # is one op per 0-d tensor on the CPU); Adam.step() counts each view once as before.
            self._steps = torch.stack([st[p]["step"] for p in params])
            for i, p in enumerate(params):
                st[p]["step"] = self._steps[i]
            self._adam = (
                params, [p.grad for p in params], [st[p]["exp_avg"] for p in params],
                [st[p]["exp_avg_sq"] for p in params], [], [st[p]["step"] for p in params],
            )
            return
        beta1, beta2 = group["betas"]
        self._steps.add_(1)
        fused_adam(
            *self._adam, amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2,
            weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
        )

    def update(self, b: dict[str, torch.Tensor]) -> float:
        # Adam's moments of weights whose gradient is (nearly) always zero, such as those of
        # the empty vehicle slots, decay into subnormal floats, on which the CPU is ~20x
        # slower; flushing them to zero (this thread, during the update only, so the
        # simulator's arithmetic is untouched) changes nothing measurable in training. The
        # caller's setting is restored afterwards (on if it was on).
        was_flushing = flushes_denormals()
        torch.set_flush_denormal(True)
        try:
            with torch.no_grad():
                q_sa, acts, d = self._td(b)
                if self.loss_name == "l2":
                    loss = float(torch.dot(d, d)) / d.shape[0]
                else:
                    loss = float(F.smooth_l1_loss(q_sa, q_sa - d))
                self._backward(acts, b["action"], d)
            if self.grad_clip is not None:
                nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
            self._adam_step()
        finally:
            if not was_flushing:
                torch.set_flush_denormal(False)
        self.n_updates += 1
        if self.n_updates % self.target_update == 0:
            self.target.load_state_dict(self.model.state_dict())
        return loss

    def state_dict(self) -> dict[str, Any]:
        return {
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "n_updates": self.n_updates,
        }

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.target.load_state_dict(sd["target"])
        self.optimizer.load_state_dict(sd["optimizer"])
        self._adam = None  # the loaded state has new tensors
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
        # gradient steps, as docs/model.md §10 says (and as FastUpdater does).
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
