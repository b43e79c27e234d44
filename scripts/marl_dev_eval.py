"""Development-subset evaluation of ``best_marl`` runs (docs/results_learning.md, decentralized
ablation): the greedy policy of ``RUN[:CKPT]`` on every ``--step``-th ``paper_grid`` scenario
under ``--preset``; mean return, collision rate and EMV passing time. ``CKPT`` is ``best``,
``last`` or the file name of a kept checkpoint snapshot in ``RUN/checkpoints``.

    python scripts/marl_dev_eval.py runs/marl2/ce3000_paper_s2:best --preset paper
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.policies import rollout
from dqjl_marl.runs import scenario_params
from dqjl_marl.suites import load_suite
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train import marl_dqfd as md
from dqjl_marl.train.agent_networks import AgentQPolicy
from dqjl_marl.train.policy import load_policy


def _policy(run: Path, name: str):
    if not name.endswith(".pt"):
        return load_policy(run, name), name
    cfg = md.load_run_config(run)
    data = ckpt.load(run / "checkpoints" / name, md.MarlDQfDTrainer.CHECKPOINT_FORMAT)
    net = md.make_network(cfg, scenario_params(cfg.scenario, cfg.env_overrides))
    net = ckpt.load_weights(net, data, run / "checkpoints" / name)
    return AgentQPolicy(net), f"{name} (episode {data['counters']['episodes_done']})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="RUN or RUN:CKPT")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--step", type=int, default=7)
    a = ap.parse_args()
    torch.set_num_threads(1)
    params = core.load_preset(a.preset)
    suite = load_suite("paper_grid")
    state = suite.build(np.arange(0, len(suite), a.step), params=params)
    for spec in a.runs:
        run, _, name = spec.partition(":")
        t = time.perf_counter()
        pol, label = _policy(Path(run), name or "best")
        _, m, _ = rollout(params, pol, state, seed=0)
        print(f"{run} {label}: return {m['return'].mean():.1f}, collisions "
              f"{100 * m['collided'].mean():.2f}%, EMV {np.nanmean(m['emv_passing_time']):.2f} s "
              f"({time.perf_counter() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
