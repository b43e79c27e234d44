"""One head of a deployed ``risk_ensemble`` as a run of its own, to evaluate it alone.

``python scripts/one_head.py RUN J OUT`` writes ``OUT/config.yaml`` and
``OUT/checkpoints/best.pt``: RUN's ``best`` (a Q-network masked by the mean of K risk heads,
dqjl_marl/train/risk_rounds.py ``deploy``) with its Q-network and only head ``J`` (1-based:
1 is the last round's own head, 2..K its further fits ``head_<R>_<J>.pt``), so that ``dqjl
evaluate -p OUT ...`` scores that one fit (docs/results_learning.md, research log, "Session
20": the fit-to-fit spread beside the mean). OUT must not hold a checkpoint yet.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import yaml

from dqjl_marl.runs import read_run_mapping, write_atomic
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.dqfd import DQfDTrainer
from dqjl_marl.train.dqfd_learner import risk_heads_of


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("j", type=int)
    ap.add_argument("out", type=Path)
    a = ap.parse_args()
    fmt = DQfDTrainer.CHECKPOINT_FORMAT
    data = ckpt.load(a.run / "checkpoints" / "best.pt", fmt)
    sd, k = data["model"], risk_heads_of(data["model"])
    if k == 1:
        raise SystemExit(f"{a.run}'s best holds one risk head (risk_ensemble 1): it is that "
                         "head already")
    if not 1 <= a.j <= k:
        raise SystemExit(f"j {a.j} is invalid: {a.run}'s best holds {k} risk heads; valid: "
                         f"1 to {k}")
    target = a.out / "checkpoints" / "best.pt"
    if target.exists():
        raise SystemExit(f"{target} exists; give a new OUT")
    pre = f"risk.heads.{a.j - 1}."
    one = {key: v for key, v in sd.items() if not key.startswith("risk.")}
    one.update({"risk." + key[len(pre):]: v for key, v in sd.items() if key.startswith(pre)})
    cfg = {**read_run_mapping(a.run), "risk_ensemble": 1}
    write_atomic(a.out / "config.yaml", yaml.safe_dump(cfg, sort_keys=False))
    target.parent.mkdir(parents=True, exist_ok=True)
    ckpt.save(target, {**data, "model": one, "config": {**data["config"], "risk_ensemble": 1}},
              fmt)
    print(f"wrote {target}: head {a.j} of {k}")


if __name__ == "__main__":
    main()
