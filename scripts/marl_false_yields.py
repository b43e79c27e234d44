"""Where a ``best_marl`` run's greedy policy differs from ``safe_instructions`` on the states it
visits (every 7th ``paper_grid`` scenario, ``paper``): false yields (the agent yields, the
label says continue) and missed yields per episode, for collided and clean episodes
(docs/results_learning.md, decentralized diagnosis).

    python scripts/marl_false_yields.py runs/learning/marl/best_marl__paper__s2 [best|last]
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.suites import load_suite
from dqjl_marl.train.agent_dqfd import expert_yields
from dqjl_marl.train.policy import load_policy


def main(run: str, checkpoint: str = "best") -> None:
    torch.set_num_threads(1)
    p = core.load_preset("paper")
    s = load_suite("paper_grid").build(np.arange(0, 1680, 7), params=p)
    pol = load_policy(run, checkpoint)
    B = s.t.shape[0]
    false_y, missed_y = np.zeros(B, int), np.zeros(B, int)
    for _ in range(int(s.t_max.max()) + 1):
        if (s.terminated | s.truncated).all():
            break
        act, label = pol(s, p), expert_yields(s, p)
        alive = ~(s.terminated | s.truncated)
        false_y += (act & ~label).sum(1) * alive
        missed_y += (~act & label).sum(1) * alive
        s, _ = core.step(s, act, p)
    c = s.collided
    print(f"collided {c.sum()} of {B}")
    for name, sel in (("collided", c), ("clean", ~c)):
        if sel.any():
            print(f"{name}: false yields per episode {false_y[sel].mean():.2f}, missed "
                  f"{missed_y[sel].mean():.2f}; episodes with a false yield "
                  f"{(false_y[sel] > 0).mean():.2f}")


if __name__ == "__main__":
    main(*sys.argv[1:])
