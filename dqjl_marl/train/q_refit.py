"""Refit the Q-network on the run's teacher labels after training (the learning recipe's
``q_refit_steps``).

During training the Q-network learns the teacher's choices through the demonstration loss
beside the TD loss, on a replay that keeps moving; at the end it takes only 30-40% of the
teacher's most frequent instruction, "pull the rearmost lane-0 vehicle over", on its *own*
replay (an under-fit of one decision, docs/results_learning.md, research log, "Session 17").
This stage fits a fresh Q-network of the recipe's shape to convergence on every labelled
state the run stored (its replay and its demonstrations: each state's teacher action), with
the masked cross-entropy of the recipe's ``demo_loss: ce``: ``q_refit_steps`` Adam steps of
``q_refit_batch`` uniform rows, the recipe's ``lr`` decayed to 0 on a cosine and its
``grad_clip``; 5% of the states are held out for the logged accuracy (a state whose label its
validity mask forbids is dropped and counted). The refit network
replaces ``best``'s Q-network; the risk head stays as training left it, and the ``risk_rounds``
that follow deploy the refit network (:mod:`dqjl_marl.train.risk_rounds`). The evaluated
policy is still the network alone (masked by its learned head).

The stage keeps its result in the rounds' folder, ``RUN/risk_rounds/best_<env steps>_refit
<steps>b<batch>/q_refit.pt`` (the refit weights and their held-out accuracy), so a resumed
run reuses it and more ``risk_rounds`` later build on the same network.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from dqjl_marl.train.dqfd_learner import _valid_mask, demo_loss, make_q_network
from dqjl_marl.train.seeding import STREAMS
from dqjl_marl.train.updaters import masked_values

HELD_OUT = 20
"""One labelled state in this many is held out of the fit, for the logged accuracy."""


def stored_labels(buffers) -> tuple[torch.Tensor, torch.Tensor]:
    """``(obs, label)``: the states of the :class:`~dqjl_marl.train.seq_replay.SeqReplay`
    ``buffers`` (``None`` entries skipped) that hold a vehicle, with their teacher actions."""
    obs, label = [], []
    for buf in buffers:
        if buf is None or buf.filled == 0:
            continue
        o = buf.obs[: buf.filled].reshape(-1, *buf.obs.shape[2:])
        e = buf.expert[: buf.filled].reshape(-1)
        live = o.abs().sum((-1, -2)) > 0  # an empty road has only one action
        obs.append(o[live])
        label.append(e[live])
    if not obs:
        raise ValueError("q_refit: the run stored no labelled state (empty replay)")
    return torch.cat(obs), torch.cat(label)


def rearmost_lane0(obs: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The slot of the rearmost instructable lane-0 vehicle of each observation (the planner
    teacher's ``next`` pull-over) and whether there is one."""
    K = mask.shape[-1] - 1
    cand = mask[:, :K] & (obs[..., 1] == 0)
    x = torch.where(cand, obs[..., 0], torch.full_like(obs[..., 0], math.inf))
    return x.argmin(1), cand.any(1)


def greedy(net: torch.nn.Module, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The masked greedy actions of ``net`` on ``obs`` (in chunks of 4096 rows)."""
    with torch.no_grad():
        return torch.cat([masked_values(net(o), m).argmax(1)
                          for o, m in zip(obs.split(4096), mask.split(4096), strict=True)])


def accuracy(net: torch.nn.Module, obs: torch.Tensor, label: torch.Tensor) -> dict[str, Any]:
    """How often ``net``'s greedy action is the label: over all states, over those whose label
    instructs somebody, and over those whose label is the rearmost lane-0 pull-over."""
    mask = _valid_mask(obs)
    ok = greedy(net, obs, mask) == label
    nxt, has = rearmost_lane0(obs, mask)
    instruct = label != mask.shape[-1] - 1
    is_next = has & (label == nxt)

    def share(sel: torch.Tensor) -> float:
        return float(ok[sel].float().mean()) if sel.any() else float("nan")

    return {"states": len(label), "all": share(torch.ones_like(ok)),
            "instruct": share(instruct), "next": share(is_next),
            "next_states": int(is_next.sum())}


def refit(cfg: Any, params, obs: torch.Tensor, label: torch.Tensor,
          old: torch.nn.Module | None = None) -> tuple[torch.nn.Module, dict[str, Any]]:
    """A fresh Q-network of the recipe ``cfg`` fit to ``label`` on ``obs`` (the module
    docstring); returns it (eval mode, CPU) and the record of the fit: its :func:`accuracy`
    on the held-out states (``held_out``), that of the network ``old`` it replaces on the
    same states (``before``, if given) and its wall time."""
    rng = np.random.default_rng([cfg.seed, STREAMS["q_refit"]])
    g = torch.Generator().manual_seed(int(rng.integers(2**62)))
    torch.manual_seed(int(rng.integers(2**62)))  # the fresh network's initialisation
    net = make_q_network(cfg, params)
    mask = _valid_mask(obs)
    valid = mask.gather(1, label[:, None]).squeeze(1)  # a masked label: no finite loss
    obs, label, mask = obs[valid], label[valid], mask[valid]
    perm = torch.randperm(len(obs), generator=g)
    val, train = perm[: len(obs) // HELD_OUT], perm[len(obs) // HELD_OUT:]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.q_refit_steps)
    t0 = time.perf_counter()
    net.train()
    for _ in range(cfg.q_refit_steps):
        b = train[torch.randint(len(train), (cfg.q_refit_batch,), generator=g)]
        loss = demo_loss("ce", net(obs[b]), mask[b], label[b], 0.0).mean()
        opt.zero_grad()
        loss.backward()
        if cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        sched.step()
    net.eval()
    record = {"steps": cfg.q_refit_steps, "batch": cfg.q_refit_batch,
              "masked_labels_dropped": int((~valid).sum()), "wall_s": time.perf_counter() - t0,
              "held_out": accuracy(net, obs[val], label[val])}
    if old is not None:
        record["before"] = accuracy(old, obs[val], label[val])
    return net, record


def folder_suffix(cfg: Any) -> str:
    """The rounds' folder suffix of a refit recipe (``""`` without the stage)."""
    return f"_refit{cfg.q_refit_steps}b{cfg.q_refit_batch}" if cfg.q_refit_steps else ""


def apply(trainer, model: torch.nn.Module, folder) -> dict[str, Any]:
    """Put the stage's Q-network into ``model`` (the run's ``best`` model as training left
    it): the one saved in ``folder`` by an earlier call, or a new fit on the trainer's stored
    labels, saved there first. Returns the fit's record, with the held-out accuracy of
    training's own Q-network on the same states (``before``)."""
    path = folder / "q_refit.pt"
    q = model.q if hasattr(model, "risk") else model
    if path.is_file():
        saved = torch.load(path, weights_only=False)
        q.load_state_dict(saved["q"])
        return saved["record"]
    obs, label = stored_labels([trainer.buffer, trainer.demos])
    net, record = refit(trainer.cfg, trainer.params, obs, label, q)
    tmp = path.with_suffix(".tmp")  # a crash mid-write keeps nothing half written
    torch.save({"q": net.state_dict(), "record": record}, tmp)
    tmp.replace(path)
    q.load_state_dict(net.state_dict())
    return record
