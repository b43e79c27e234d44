"""RL fine-tuning of a converged ``best_central`` run (docs/results_learning.md, research log,
session 5): a fresh run of the recipe whose network and target network start from the source
run's ``best`` weights.

    python scripts/finetune_probe.py runs/learning/best_central__realistic__s0 runs/ft/r_s0_a \\
        scenario=realistic seed=0 pretrain_updates=0 dagger_weight=0 margin_weight=0.1 \\
        explore=candidates eps_start=0.1 eps_end=0.05 lr=1e-4 episodes=500
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from dqjl_marl.config import parse_overrides
from dqjl_marl.train import dqfd
from dqjl_marl.train.registry import load_config


def main(src: str, out: str, overrides: list[str]) -> None:
    cfg = load_config("best_central", {"progress": False, "eval_episodes": 0,
                                       **parse_overrides(overrides)})
    trainer = dqfd.DQfDTrainer(cfg, Path(out))
    model, _, _ = dqfd.load_model(Path(src), "best")
    trainer.model.load_state_dict(model.state_dict())
    trainer.updater.target.load_state_dict(model.state_dict())
    print(json.dumps(trainer.run()["summary"], default=str))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
