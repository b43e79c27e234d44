"""DAgger rounds for the risk head after training (the learning recipe's ``risk_rounds``).

The online risk head (:mod:`dqjl_marl.train.risk_head`) learns from the teacher's rollouts of
the states the *training* behaviour visits: the teacher's demonstrations, epsilon's actions
and a Q-network that is still moving. At evaluation its mask decides the states the frozen,
masked greedy policy reaches, on which it has had fewer labels. Each round here deploys the
run's ``best`` model (its Q-network masked by the current head at ``risk_tau``) on fresh
training scenarios (never the held-out suites) for ``risk_round_steps`` batched steps, labels
every state it visits as the online head's labels are made (``risk_verify`` teacher rollouts
of the action taken and of the two best valid actions by Q-value: :meth:`~dqjl_marl.train.
teachers.PlannerTeacher.verify`), and fits a fresh head of the same shape on the union of all
rounds' labels (``risk_round_updates`` Adam steps of the recipe's ``lr``, ``batch_size`` and
``grad_clip``). Round 1 deploys the online head; round ``r`` the head of round ``r - 1``; the
last round's head replaces ``best``'s (the Q-network is kept bit for bit, or, with
``q_refit_steps``, replaced before round 1 by its refit on the run's teacher labels:
:mod:`dqjl_marl.train.q_refit`, which also runs with ``risk_rounds: 0``); with
``risk_ensemble: K`` the last round's head and ``K - 1`` further fits on the same labels are
deployed as the mean of their predicted collision probabilities (:func:`deploy`). The research
behind it: docs/results_learning.md, research log, "Session 14" (scripts/risk_inputs.py, the
probe this stage was built from), "Session 15", for the refit "Session 17" and "Session 18",
for the ensemble "Session 19".

Files, in ``RUN/risk_rounds/best_<env steps of best>/`` (``..._refit<steps>b<batch>/`` with
the refit, beside ``q_refit.pt``): ``online.pt`` (the ``best``
checkpoint as training left it, also where it was copied from an earlier stage's folder of the
same ``best``), ``labels_<r>.pt`` (round ``r``'s label rows), ``head_<r>.pt``
(the head fit after it) and ``rounds.json`` (per round: label rows, episodes and collisions
of the deployed policy, the share of its greedy actions the deploying head vetoed, the new
fit's held-out loss). Each is written through a temporary file and a
rename and none is overwritten; a stage that was stopped goes on from the files it finds
(``dqjl train --resume RUN``), and a run trained without the stage gets it with ``dqjl train
--resume RUN risk_rounds=2`` (more rounds later reuse the first ones).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.core.observation import action_mask
from dqjl_marl.runs import write_atomic
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train import q_refit
from dqjl_marl.train.central_dqn import greedy_actions
from dqjl_marl.train.dqfd_learner import make_model
from dqjl_marl.train.risk_head import RiskLearner, risk_loss
from dqjl_marl.train.seeding import STREAMS
from dqjl_marl.train.teachers import PlannerTeacher
from dqjl_marl.train.updaters import masked_values

TOP = 2
"""Labelled actions per state beside the one taken: the best valid ones by Q-value."""

MAX_ENSEMBLE = 16
"""Most heads ``risk_ensemble`` fits (each costs a round's fit)."""

VAL_SHARE = 10
"""One row in this many is held out of each fit, for its logged loss."""


def label_actions(q: torch.Tensor, mask: np.ndarray, taken: np.ndarray, top: int = TOP):
    """``(top + 1, B)``: the ``top`` best valid actions by ``q`` ``(B, A)`` and ``taken``
    (a row with fewer valid actions repeats its best)."""
    best = masked_values(q, torch.from_numpy(mask)).topk(top, dim=-1).indices.numpy().T
    valid = np.take_along_axis(mask, best.T, axis=1).T
    best = np.where(valid, best, best[:1])
    return np.concatenate([best, taken[None]])


def collect(model, observe, params, teacher, rng: np.random.Generator, steps: int, envs: int,
            rollouts: int) -> dict[str, Any]:
    """Run ``model`` (a frozen :class:`~dqjl_marl.train.risk_head.RiskMaskedQ`, greedy) on
    ``envs`` fresh scenarios from ``rng`` for ``steps`` batched steps, finished rows
    restarting on fresh ones; label every visited state with ``rollouts`` teacher rollouts
    of the actions of :func:`label_actions`. Returns the label rows (``obs``, ``n``, ``k``),
    the deployed policy's episode and collision counts and the share of its decisions whose
    unmasked greedy action the head vetoed."""
    s = core.sample(params, core.keys_from_generator(rng, envs))
    rows, ns, ks = [], [], []
    episodes = collisions = vetoed = 0
    A = params.n_actions
    for _ in range(steps):
        obs, valid = observe(s), action_mask(s)
        with torch.no_grad():
            q = model.q(torch.from_numpy(obs))
        taken = greedy_actions(model, obs, valid)
        vetoed += int((masked_values(q, torch.from_numpy(valid)).argmax(-1).numpy()
                       != taken).sum())
        teacher.counts = (np.zeros((envs, A)), np.zeros((envs, A)))
        teacher.verify(s, params, label_actions(q, valid, taken), rollouts)
        n, k = teacher.counts
        keep = n.sum(axis=1) > 0
        rows.append(obs[keep])
        ns.append(n[keep])
        ks.append(k[keep])
        s2, res = core.step(s, core.central_instructions(s, taken), params)
        if s2.done.any():
            episodes += int(s2.done.sum())
            collisions += int(res.collision.sum())
            fresh = core.sample(params, core.keys_from_generator(rng, envs))
            s2 = core.where(s2.done, fresh, s2)
        s = s2
    return {"obs": torch.from_numpy(np.concatenate(rows)),
            "n": torch.from_numpy(np.concatenate(ns)).float(),
            "k": torch.from_numpy(np.concatenate(ks)).float(),
            "episodes": episodes, "collided": collisions,
            "veto_share": vetoed / (steps * envs)}


def fit(head: torch.nn.Module, labels: list[dict[str, Any]], updates: int, batch_size: int,
        lr: float, grad_clip: float | None, generator: torch.Generator) -> float:
    """Train ``head`` (freshly initialised) on the union of ``labels`` with the online head's
    optimizer and loss, one uniform minibatch per update, one row in :data:`VAL_SHARE` held
    out; returns the held-out loss. Leaves ``head`` in eval mode."""
    obs, n, k = (torch.cat([d[key] for d in labels]) for key in ("obs", "n", "k"))
    perm = torch.randperm(obs.shape[0], generator=generator)
    val, train = perm[: obs.shape[0] // VAL_SHARE], perm[obs.shape[0] // VAL_SHARE:]
    learner = RiskLearner(head, lr, grad_clip, torch.device("cpu"))
    head.train()
    for _ in range(updates):
        b = train[torch.randint(train.numel(), (batch_size,), generator=generator)]
        learner.update({"obs": obs[b], "n": n[b], "k": k[b]})
    head.eval()
    with torch.no_grad():
        return float(risk_loss(head(obs[val]), n[val], k[val])) if val.numel() else float("nan")


def check_stage_fields(cfg: Any, need) -> None:
    """Check the keys of the stages after training (:class:`~dqjl_marl.train.dqfd.DQfDConfig`'s
    ``risk_rounds``, ``risk_round_*``, ``risk_ensemble``, ``q_refit_*``) with its ``need``."""
    need(cfg.risk_rounds == 0 or (cfg.risk_rounds >= 1 and cfg.risk_verify >= 1),
         "risk_rounds", "0, or >= 1 rounds with risk_head true and risk_verify >= 1 (the "
         "rounds' labels are risk_verify rollouts)")
    need(cfg.risk_round_steps >= 1, "risk_round_steps", ">= 1 batched steps")
    need(cfg.risk_round_updates >= 1, "risk_round_updates", ">= 1 updates")
    need(cfg.risk_ensemble == 1 or (2 <= cfg.risk_ensemble <= MAX_ENSEMBLE
                                    and cfg.risk_rounds >= 1),
         "risk_ensemble", f"1, or 2 to {MAX_ENSEMBLE} heads with risk_rounds >= 1 (they are "
         "the last round's fits)")
    need(cfg.q_refit_steps == 0 or (cfg.q_refit_steps >= 1 and cfg.demo_policy != "none"),
         "q_refit_steps", "0, or >= 1 steps with a demo_policy (its labels are the "
         "demonstrator's actions)")
    need(cfg.q_refit_batch >= 1, "q_refit_batch", ">= 1 rows")


def fit_head(cfg, p, labels: list[dict[str, Any]], r: int, j: int = 1) -> tuple[Any, float]:
    """Round ``r``'s fit ``j`` (``j > 1``: the further heads of ``risk_ensemble``): a fresh
    head of the recipe's shape, its initialisation and minibatch order seeded by ``seed``,
    ``r`` and ``j`` (``j = 1``: the seeds the rounds used before ``risk_ensemble``, so an
    earlier run's rounds fit again bit for bit), fit by :func:`fit`; returns it and its
    held-out loss."""
    torch.manual_seed(cfg.seed + 100 + r + 1000 * (j - 1))
    head = make_model(cfg, p).risk  # a fresh initialisation
    g = torch.Generator().manual_seed(cfg.seed * 1000 + r + 10 ** 6 * (j - 1))
    val = fit(head, labels, cfg.risk_round_updates, cfg.batch_size, cfg.lr, cfg.grad_clip, g)
    return head, val


def head_file(path: Path, cfg, p, labels: list[dict[str, Any]], r: int, j: int = 1):
    """The head saved in ``path`` and its held-out loss, or :func:`fit_head`'s, then saved
    there (a stopped stage goes on from the fits it finds)."""
    if not path.is_file():
        head, val = fit_head(cfg, p, labels, r, j)
        _save(path, {"head": head.state_dict(), "val_loss": val})
        return head, val
    head = make_model(cfg, p).risk
    saved = torch.load(path, weights_only=True)
    head.load_state_dict(saved["head"])
    return head, saved["val_loss"]


def deploy(cfg, p, model, folder: Path, labels: list[dict[str, Any]], records) -> Any:
    """The model ``best`` holds after the rounds: ``model`` (its Q-network and the last
    round's head), or with ``risk_ensemble: K > 1`` its Q-network masked by the
    :class:`~dqjl_marl.train.risk_head.MeanRisk` of the last round's head and ``K - 1``
    further fits on the same labels (``head_<R>_<j>.pt``, j = 2..K; their held-out losses in
    the last round's record as ``ensemble_val_loss``)."""
    K, R = cfg.risk_ensemble, cfg.risk_rounds
    heads, losses = [model.risk], []
    for j in range(2, K + 1):
        head, val = head_file(folder / f"head_{R}_{j}.pt", cfg, p, labels, R, j)
        heads.append(head)
        losses.append(val)
    last = next(rec for rec in records if rec["round"] == R)
    if last.get("ensemble_val_loss", []) != losses:  # the fits of the deployed ensemble
        last["ensemble_val_loss"] = losses
        write_atomic(folder / "rounds.json", json.dumps(records, indent=1))
    if K == 1:
        return model
    out = make_model(cfg, p, risk_heads=K)
    out.q.load_state_dict(model.q.state_dict())
    for slot, head in zip(out.risk.heads, heads, strict=True):
        slot.load_state_dict(head.state_dict())
    return out.eval()


def _save(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(".tmp")  # a crash mid-write keeps the files written before
    torch.save(obj, tmp)
    tmp.replace(path)


def run_rounds(trainer) -> tuple[list[dict[str, Any]], dict[str, Any] | None,
                                 dict[str, torch.Tensor]]:
    """The stages after training on a finished :class:`~dqjl_marl.train.dqfd.DQfDTrainer`
    (its ``best`` checkpoint; see the module docstring): the Q-network's refit
    (``q_refit_steps``, :mod:`dqjl_marl.train.q_refit`), then the rounds. Returns
    ``rounds.json``'s records, the refit's record (``None`` without it) and the state dict
    written into ``best`` (the deployed model)."""
    cfg, p = trainer.cfg, trainer.params
    fmt = trainer.CHECKPOINT_FORMAT
    best = trainer.ckpt_dir / "best.pt"
    data = ckpt.load(best, fmt)
    # the files of one best checkpoint (a resumed run that trains on may save a new best)
    # and one refit of its Q-network (q_refit_steps; none: the folder of the first runs)
    stem = f"best_{int(data['counters']['env_steps'])}"
    folder = trainer.run_dir / "risk_rounds" / (stem + q_refit.folder_suffix(cfg))
    online = folder / "online.pt"
    if not online.is_file():  # the stages ran on this best before: training's own is kept
        earlier = sorted((trainer.run_dir / "risk_rounds").glob(f"{stem}*/online.pt"))
        earlier = [f for f in earlier if f.parent.name.partition("_refit")[0] == stem]
        folder.mkdir(parents=True, exist_ok=True)
        ckpt.copy(earlier[0] if earlier else best, online)
    data = ckpt.load(online, fmt)
    model = make_model(cfg, p)
    model.load_state_dict(data["model"])
    model.eval()
    refit = q_refit.apply(trainer, model, folder) if cfg.q_refit_steps else None
    log_path = folder / "rounds.json"
    records = json.loads(log_path.read_text()) if log_path.is_file() else []
    records = [rec for rec in records if rec["round"] <= cfg.risk_rounds]
    stream = STREAMS["risk_rounds"]
    labels = []
    for r in range(1, cfg.risk_rounds + 1):
        lab_path, head_path = folder / f"labels_{r}.pt", folder / f"head_{r}.pt"
        t0 = time.perf_counter()
        if lab_path.is_file():
            lab = torch.load(lab_path, weights_only=True)
        else:
            rng = np.random.default_rng([cfg.seed, stream, r])  # round r's scenarios
            teacher = PlannerTeacher(np.random.default_rng([cfg.seed, stream, r, 1]),
                                     cfg.teacher, record=True)
            lab = collect(model, trainer.observe, p, teacher, rng, cfg.risk_round_steps,
                          cfg.num_envs, cfg.risk_verify)
            _save(lab_path, lab)
        labels.append(lab)
        head, val = head_file(head_path, cfg, p, labels, r)
        model.risk.load_state_dict(head.state_dict())
        model.eval()
        if not any(rec["round"] == r for rec in records):
            records.append({"round": r, "label_rows": len(lab["obs"]),
                            "episodes": lab["episodes"], "collided": lab["collided"],
                            "veto_share": lab["veto_share"], "val_loss": val,
                            "wall_s": time.perf_counter() - t0})
            write_atomic(log_path, json.dumps(records, indent=1))
    if cfg.risk_rounds:
        model = deploy(cfg, p, model, folder, labels, records)
    data = dict(data)
    data["model"] = model.state_dict()
    data["config"] = {**data["config"], "risk_rounds": cfg.risk_rounds,
                      "q_refit_steps": cfg.q_refit_steps, "q_refit_batch": cfg.q_refit_batch,
                      "risk_ensemble": cfg.risk_ensemble}
    ckpt.save(best, data, fmt)
    return records, refit, data["model"]
