"""Research probe: is the risk head's estimation noise what sets the collision / EMV frontier of
``distill_central``? (docs/results_learning.md, research log, "Session 11".)

Refits ``K`` risk heads of the run's shape from fresh initialisations, each on its own
bootstrap resample of the run's risk replay (the teacher's rollout counts stored in the
checkpoint), on 90% of the replay rows; reports the held-out 10%'s risk loss for the run's own
head, each refit head and their mean probability, and evaluates the run's Q-network masked by
the run's head and by the refit ensemble (mean, or max, of the heads' probabilities) on a
scenario set at several thresholds.

    python scripts/risk_refit.py RUN[:last] K UPDATES SCENARIOS TAU[,TAU...] [OUT.pt]
    python scripts/risk_refit.py RUN0+RUN1+RUN2 2 12000 heldout:500 0.05 [OUT.pt] [--first]
        [--labels=RUN2] [--weight=10]

``SCENARIOS`` as in ``scripts/policy_probe.py`` (``heldout:500``, or every k-th paper_grid
scenario). With several runs (``RUN0+RUN1+...``) the heads fit on the union of their risk
replays and every run's Q-network is evaluated masked by their mean (``--first``: the first
run's only). The refit heads are saved to ``OUT.pt`` (default
``RUN0/risk_refit_[<n>runs_]K<K>_<checkpoint>.pt``); an existing file of that name is loaded
instead of refitting (with the union in the order it was fit). ``--labels=RUN+...`` fits on
those members' replays only (e.g. one run's labels masking another run's Q-network);
``--weight=W`` weighs each labelled action's cross-entropy ``1 + W * k / n`` (Session 12).
"""

from __future__ import annotations

import copy
import sys
import time
from pathlib import Path

import torch

from dqjl_marl import core
from dqjl_marl.policies import rollout
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.dqfd import DQfDTrainer
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.resolve import resolve_policy
from dqjl_marl.train.risk_head import RiskLearner, RiskMaskedQ, risk_loss

sys.path.insert(0, str(Path(__file__).parent))
from policy_probe import _Mean, policy, report, scenarios


class _Max(torch.nn.Module):
    """The logit of the largest of the heads' predicted probabilities (their mean:
    ``policy_probe._Mean(heads, logit=True)``)."""

    def __init__(self, heads: list) -> None:
        super().__init__()
        self.heads = torch.nn.ModuleList(heads)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        p = torch.sigmoid(torch.stack([h(obs) for h in self.heads])).amax(0)
        return torch.logit(p, eps=1e-7)


def refit(model: RiskMaskedQ, replay: dict, k: int, updates: int, seed: int,
          weight: float = 0.0):
    """``k`` fresh heads, each on a bootstrap resample of 90% of the rows; the other 10%."""
    n_rows = int(replay["filled"])
    obs, n, kk = replay["obs"][:n_rows], replay["n"][:n_rows], replay["k"][:n_rows]
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n_rows, generator=g)
    val, train = perm[: n_rows // 10], perm[n_rows // 10:]
    heads = []
    for i in range(k):
        torch.manual_seed(seed + 100 + i)
        head = copy.deepcopy(model.risk)
        for m in head.modules():
            if m is not head and hasattr(m, "reset_parameters"):
                m.reset_parameters()
        boot = train[torch.randint(train.numel(), (train.numel(),), generator=g)]
        t = time.perf_counter()
        train_head(head, {"obs": obs, "n": n, "k": kk},
                   (boot[torch.randint(boot.numel(), (128,), generator=g)]
                    for _ in range(updates)),
                   weight=weight, every=2000 if i == 0 else 0, replay=replay, val=val)
        heads.append(head)
        print(f"head {i}: {updates} updates in {time.perf_counter() - t:.0f} s", flush=True)
    return heads, val


def train_head(head, rows: dict, batches, lr: float = 1e-3, grad_clip: float = 10.0,
               weight: float = 0.0, every: int = 0, replay: dict | None = None,
               val=None, name: str = "head 0"):
    """Train ``head`` with the recipe's risk-head Adam (``lr``, ``grad_clip``) on ``rows``
    (``obs``, ``n``, ``k``), one step per index batch of ``batches``; with ``every`` > 0 print
    ``replay``'s ``val`` loss every that many steps. Leaves ``head`` in eval mode."""
    learner = RiskLearner(head, lr, grad_clip, torch.device("cpu"), weight)
    head.train()
    for u, b in enumerate(batches):
        if every and u % every == 0:
            print(f"  {name} at {u} updates: val loss {val_loss(head, replay, val):.4f}",
                  flush=True)
        learner.update({"obs": rows["obs"][b], "n": rows["n"][b], "k": rows["k"][b]})
    return head.eval()


def union(reps: list[dict]) -> dict:
    """The rows of several risk replays (``RiskReplay.state_dict``s) in one replay dict."""
    out = {key: torch.cat([r[key][: int(r["filled"])] for r in reps]) for key in ("obs", "n", "k")}
    out["filled"] = sum(int(r["filled"]) for r in reps)
    return out


def val_loss(net, replay, val) -> float:
    with torch.no_grad():
        return float(risk_loss(net(replay["obs"][val]), replay["n"][val], replay["k"][val]))


def main(runs: str, k: int, updates: int, which: str, taus: str, out: str | None,
         first: bool = False, labels: str | None = None, weight: float = 0.0) -> None:
    """``runs``: ``RUN[:last]`` or ``RUN+RUN+...`` (the heads fit on the union of their risk
    replays, or of ``labels``' only, ``RUN+...`` among them; every run's Q-network is evaluated
    with the refit heads, with ``first`` the first run's only)."""
    torch.set_num_threads(1)
    members = runs.split("+")
    datas = []
    for run in members:
        run_dir, _, ck = run.partition(":")
        datas.append(ckpt.load(Path(run_dir) / "checkpoints" / f"{ck or 'best'}.pt",
                               DQfDTrainer.CHECKPOINT_FORMAT))
    models = [policy(run).model for run in members]
    base = models[0]
    run_dir, _, ck = members[0].partition(":")
    tag = f"{len(members)}runs_" if len(members) > 1 else ""
    out_path = Path(out or Path(run_dir) / f"risk_refit_{tag}K{k}_{ck or 'best'}.pt")
    saved = torch.load(out_path, map_location="cpu", weights_only=True) \
        if out_path.exists() else None
    fit = labels.split("+") if labels else members
    if not set(fit) <= set(members):
        raise SystemExit(f"--labels={labels}: every label run must be one of {runs}")
    order = saved.get("members", fit) if saved else fit  # the fit's union order
    replay = union([datas[members.index(r)]["risk"]["replay"] for r in order])
    if saved:
        heads = []
        for sd in saved["heads"]:
            h = copy.deepcopy(base.risk)
            h.load_state_dict(sd)
            heads.append(h.eval())
        val = saved["val"]
    else:
        heads, val = refit(base, replay, k, updates, seed=int(datas[0]["config"]["seed"]),
                           weight=weight)
        torch.save({"heads": [h.state_dict() for h in heads], "val": val, "members": order},
                   out_path)
    print(f"val loss ({val.numel()} of {replay['filled']} rows): run heads "
          + ", ".join(f"{val_loss(m.risk, replay, val):.4f}" for m in models) + "; refit "
          + ", ".join(f"{val_loss(h, replay, val):.4f}" for h in heads)
          + f"; mean {val_loss(_Mean(heads, True), replay, val):.4f}", flush=True)

    params = core.load_preset(datas[0]["config"]["scenario"])
    state = scenarios(which, params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    for tau in [float(x) for x in taus.split(",")]:
        for run, model in list(zip(members, models, strict=True))[: 1 if first else None]:
            masks = [("mean", _Mean(heads, True))]
            if len(members) == 1:  # pooled: the runs' own heads are policy_probe's RUN@tau=X
                masks = [*masks, ("run", model.risk)] + ([("max", _Max(heads))] if k > 1
                                                           else [])
            for name, risk in masks:
                report(f"{run} {name:5s} tau {tau:5.3f}",
                       QPolicy(RiskMaskedQ(model.q, risk, tau), name=f"{name}@{tau}"),
                       params, state, siren)


if __name__ == "__main__":
    a = [x for x in sys.argv[1:] if not x.startswith("--")]
    opts = dict(x[2:].split("=", 1) for x in sys.argv[1:] if x.startswith("--") and "=" in x)
    main(a[0], int(a[1]), int(a[2]), a[3], a[4], a[5] if len(a) > 5 else None,
         "--first" in sys.argv, opts.get("labels"), float(opts.get("weight", 0.0)))
