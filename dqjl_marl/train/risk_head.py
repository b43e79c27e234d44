"""The learned risk head of the centralized learning recipe (``risk_head: true``).

The planner teacher (``demo_policy: planner``) rolls every candidate action out dozens of
times at each decision and sees which rollouts collide (:class:`~dqjl_marl.train.teachers.
PlannerTeacher` ``counts``). A distilled Q-network copies the teacher's choices but not that
knowledge: its fatal pipelined pull-overs are actions the teacher's rollouts rate 20-100% risky
(docs/results_learning.md, research log, "Session 8"). The risk head is a second network of the
Q-network's shape, trained online on those outcomes (:func:`risk_loss`: the cross-entropy
against each labelled action's collision share ``k / n``); the recipe's greedy action is the masked
argmax of the Q-values over the actions whose predicted collision probability is at most
``risk_tau`` (nobody is never masked). Both parts are learned networks saved in one model
(:class:`RiskMaskedQ`): at evaluation nothing else decides.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from dqjl_marl.train.updaters import gradient_step


class RiskMaskedQ(nn.Module):
    """``(..., K, F) -> (..., K + 1)``: the Q-values of ``q`` with every action whose predicted
    risk ``sigmoid(risk(obs))`` exceeds ``tau`` set to the dtype's lowest value (the last
    action, nobody, never is). ``q`` and ``risk`` are modules of the same output shape."""

    def __init__(self, q: nn.Module, risk: nn.Module, tau: float) -> None:
        super().__init__()
        self.q, self.risk, self.tau = q, risk, float(tau)
        self.n_slots = q.n_slots
        self.observation = getattr(q, "observation", "central")

    def veto(self, obs: torch.Tensor) -> torch.Tensor:
        """``(..., K + 1)`` bool: the actions the risk head masks."""
        out = torch.sigmoid(self.risk(obs)) > self.tau
        out[..., -1] = False
        return out

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        q = self.q(obs)
        return torch.where(self.veto(obs), torch.finfo(q.dtype).min, q)


class MeanRisk(nn.Module):
    """``(..., K, F) -> (..., K + 1)``: the logit of the mean predicted collision probability
    of ``heads`` (modules of one output shape), so that a :class:`RiskMaskedQ` masks the
    actions whose mean exceeds ``tau``: the deployed head of ``risk_ensemble``
    (:mod:`~dqjl_marl.train.risk_rounds`). The mean is clipped to ``[1e-6, 1 - 1e-6]``
    before the logit."""

    def __init__(self, heads: list[nn.Module]) -> None:
        super().__init__()
        self.heads = nn.ModuleList(heads)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        p = torch.stack([torch.sigmoid(h(obs)) for h in self.heads]).mean(0)
        return torch.logit(p, eps=1e-6)


class Columns(nn.Module):
    """``net`` reading the first ``width`` columns of wider rows: the Q-network or the risk
    head of a :class:`RiskMaskedQ` whose two parts read different observations
    (``risk_observation``; the learner observations share their leading columns, docs/model.md
    §6). ``observation`` names the wider rows the model is given."""

    def __init__(self, net: nn.Module, width: int, observation: str) -> None:
        super().__init__()
        self.net, self.width, self.observation = net, int(width), observation
        self.n_slots = net.n_slots

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs[..., : self.width])


def risk_loss(logits: torch.Tensor, n: torch.Tensor, k: torch.Tensor,
              weight: float = 0.0) -> torch.Tensor:
    """Cross-entropy of the predicted collision logits ``(N, A)`` against each labelled
    action's collision share ``k / n`` (``k`` collisions in ``n`` rollouts), every labelled
    action weighing the same; actions with ``n = 0`` carry no weight. ``weight`` > 0 weighs
    each labelled action ``1 + weight * k / n`` instead (the risky labels count more; still
    divided by the number of labelled actions): a research probe's option
    (``scripts/risk_refit.py --weight``; docs/results_learning.md, "Session 12": no gain).

    Not weighted by ``n`` (the binomial likelihood of the rollouts): the planner verifies a
    candidate with 256 more rollouts only where it is about to choose it, so the verified
    actions, mostly safe (1.2% of their rollouts collide), held 92% of the rollouts in the
    first runs' labels and the 8-rollout ones, the candidates it rejects (13.4%), 3%; a head
    trained on the rollouts then predicted 16% where the label said at least 50%
    (docs/results_learning.md, research log, "Session 9")."""
    share = k / n.clamp(min=1)
    per = nn.functional.binary_cross_entropy_with_logits(logits, share, reduction="none")
    labelled = (n > 0).to(per.dtype)
    if weight:
        per = per * (1 + weight * share)
    return (labelled * per).sum() / labelled.sum().clamp(min=1)


class RiskReplay:
    """Ring buffer of the states the teacher rolled out: observation ``(K, F)`` and the
    rollout counts ``n``, ``k`` ``(K + 1)``; uniform sampling with its own generator."""

    def __init__(self, capacity: int, obs_shape: tuple[int, ...], n_actions: int,
                 seed: int) -> None:
        self.capacity = int(capacity)
        self.obs = torch.zeros((self.capacity, *obs_shape), dtype=torch.float32)
        self.n = torch.zeros((self.capacity, n_actions), dtype=torch.float32)
        self.k = torch.zeros((self.capacity, n_actions), dtype=torch.float32)
        self.pos = 0
        self.filled = 0
        self.generator = torch.Generator().manual_seed(int(seed))

    def __len__(self) -> int:
        return self.filled

    def add(self, obs: np.ndarray, n: np.ndarray, k: np.ndarray) -> None:
        """Keep the rows of ``obs`` ``(B, K, F)`` for which some rollout ran (``n`` > 0)."""
        rows = np.nonzero(n.sum(axis=1) > 0)[0]
        if rows.size == 0:
            return
        idx = (self.pos + np.arange(rows.size)) % self.capacity
        t = torch.from_numpy(idx)
        self.obs[t] = torch.as_tensor(obs[rows], dtype=torch.float32)
        self.n[t] = torch.as_tensor(n[rows], dtype=torch.float32)
        self.k[t] = torch.as_tensor(k[rows], dtype=torch.float32)
        self.pos = int((self.pos + rows.size) % self.capacity)
        self.filled = min(self.capacity, self.filled + int(rows.size))

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        i = torch.randint(self.filled, (batch_size,), generator=self.generator)
        return {"obs": self.obs[i], "n": self.n[i], "k": self.k[i]}

    def state_dict(self) -> dict[str, Any]:
        f = self.filled
        return {"obs": self.obs[:f].clone(), "n": self.n[:f].clone(), "k": self.k[:f].clone(),
                "pos": self.pos, "filled": f, "generator": self.generator.get_state()}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        f = int(sd["filled"])
        self.obs[:f], self.n[:f], self.k[:f] = sd["obs"], sd["n"], sd["k"]
        self.pos, self.filled = int(sd["pos"]), f
        self.generator.set_state(sd["generator"])


class RiskLearner:
    """Adam on the risk network alone (its own optimizer: the Q-network's TD and
    demonstration losses do not move it, nor it them)."""

    def __init__(self, risk: nn.Module, lr: float, grad_clip: float | None,
                 device: torch.device, weight: float = 0.0) -> None:
        self.risk, self.device, self.grad_clip, self.weight = risk, device, grad_clip, weight
        self.optimizer = torch.optim.Adam(risk.parameters(), lr=lr)
        self.n_updates = 0

    def update(self, batch: dict[str, torch.Tensor]) -> float:
        b = {key: v.to(self.device) for key, v in batch.items()}
        loss = risk_loss(self.risk(b["obs"]), b["n"], b["k"], self.weight)
        gradient_step(loss, self.optimizer, self.risk, self.grad_clip,
                      f"risk-head loss {loss.item()} at update {self.n_updates}; lower lr "
                      "or set grad_clip")
        self.n_updates += 1
        return float(loss.detach())

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict(), "n_updates": self.n_updates}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(sd["optimizer"])
        self.n_updates = int(sd["n_updates"])
