"""Does the student's Q-network miss the teacher's pull-overs because the cross-entropy lets
it? The research log's "Session 17" probe (docs/results_learning.md).

``python scripts/weighted_refit.py STEPS WEIGHT RUN``: a fresh relation network (the recipes'
64/32) fit from scratch on every planner-labelled state stored in ``RUN``'s ``last``
checkpoint (its replay and demonstrations), with the masked cross-entropy of
``scripts/distill_probe.py`` and the labels that instruct somebody weighted ``WEIGHT``
(nobody's: 1); 5% of the labels held out. Prints how many of the held-out labels that pull the
rearmost lane-0 vehicle over (the teacher's ``next``) the fit takes, then scores it on every
14th ``paper_grid`` scenario under ``realistic`` (120) alone and masked by ``RUN``'s own risk
head (its ``best`` model's, at its ``risk_tau``), against siren, as ``scripts/policy_probe.py``.

``... RUN OUT``: also writes ``OUT``, a copy of ``RUN`` (without its ``risk_rounds`` folder,
``risk_rounds: 0`` in its config) whose ``best`` checkpoint holds the refit Q-network beside
the run's head, so that ``dqjl train --resume OUT risk_rounds=2`` runs the risk rounds with the
refit network deployed.
"""

from __future__ import annotations

import re
import shutil
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from distill_probe import (
    _valid_mask,
    fit,
    greedy,
    make_probe_net,
    rearmost_lane0,
    split,
    stored_labels,
)
from policy_probe import report, scenarios

from dqjl_marl import core
from dqjl_marl.policies import rollout
from dqjl_marl.train import dqfd
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.resolve import resolve_policy
from dqjl_marl.train.risk_head import Columns, RiskMaskedQ


def main(steps: int, weight: float, run: str, out: str | None = None) -> None:
    torch.set_num_threads(1)
    obs, label = stored_labels([run])
    live = obs.abs().sum((-1, -2)) > 0
    best = dqfd.load_model(Path(run), "best")[0]
    width = best.q.width if isinstance(best.q, Columns) else obs.shape[-1]
    obs, label = obs[live][..., :width], label[live]  # the Q-network's own columns
    mask = _valid_mask(obs)
    params = core.load_preset("realistic")
    val, tr = split(len(obs), 20)
    net = make_probe_net("relation", params, 64, 32)
    t0 = time.perf_counter()
    fit(net, obs, label, mask, val, tr, steps, 256, max(steps // 4, 1), weight)
    nxt, has = rearmost_lane0(obs[val], mask[val])
    is_next = (label[val] == nxt) & has
    pred = greedy(net, obs, mask, val)
    print(f"weight {weight}, {steps} steps ({time.perf_counter() - t0:.0f} s): held-out 'next' "
          f"taken in {int((is_next & (pred == label[val])).sum())} of {int(is_next.sum())}; "
          f"pulled over where nobody: "
          f"{int(((label[val] == net.n_actions - 1) & (pred != label[val])).sum())} of "
          f"{int((label[val] == net.n_actions - 1).sum())}", flush=True)
    state = scenarios("14", params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    report(f"refit w={weight} alone", QPolicy(net, name="refit"), params, state, siren)
    q = Columns(net, width, best.observation) if isinstance(best.q, Columns) else net
    masked = QPolicy(RiskMaskedQ(q, best.risk, best.tau), name="refit+head")
    report(f"refit w={weight} + {Path(run).name}'s head", masked, params, state, siren)
    if out:
        save_copy(Path(run), Path(out), net, "q.net." if isinstance(best.q, Columns) else "q.")


def save_copy(run: Path, out: Path, net: torch.nn.Module, prefix: str) -> None:
    """``out``: ``run`` with ``net`` as its ``best`` checkpoint's Q-network (module docstring)."""
    from dqjl_marl.train import checkpoint as ckpt

    if out.exists():
        raise SystemExit(f"{out} exists; not overwritten")
    shutil.copytree(run, out, ignore=shutil.ignore_patterns("risk_rounds"))
    cfg = out / "config.yaml"
    cfg.write_text(re.sub(r"(?m)^risk_rounds: \d+", "risk_rounds: 0", cfg.read_text()))
    path = out / "checkpoints" / "best.pt"
    data = ckpt.load(path, dqfd.DQfDTrainer.CHECKPOINT_FORMAT)
    weights = {prefix + k: v for k, v in net.state_dict().items()}
    missing = set(weights) - set(data["model"])
    if missing:
        raise SystemExit(f"{path}: no {sorted(missing)[0]} in its model")
    data["model"].update(weights)
    data.pop("format")
    ckpt.save(path, data, dqfd.DQfDTrainer.CHECKPOINT_FORMAT)
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]), float(sys.argv[2]), sys.argv[3], *sys.argv[4:5])
