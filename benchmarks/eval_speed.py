"""Evaluation throughput: scenarios per second of each policy on a suite (issue 4).

Runs each policy in this process (one core) on a subset of the suite, batched like
``dqjl evaluate`` (shards of ``--shard-size`` scenarios), and prints scenarios/s; for the planner
also the compute per decision (wall time / rows planned). The lead records the numbers in
docs/benchmarks.md on a quiet machine.

    python benchmarks/eval_speed.py                       # paper_grid, every 10th scenario
    python benchmarks/eval_speed.py --every 1             # the whole suite
    python benchmarks/eval_speed.py --every 56 --policies none,siren --planner horizon=10
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dqjl_marl.experiments.evaluate import build_policy
from dqjl_marl.policies import rollout
from dqjl_marl.suites import load_suite


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="paper_grid")
    ap.add_argument("--every", type=int, default=10, help="take every N-th scenario (subset)")
    ap.add_argument("--shard-size", type=int, default=30)
    ap.add_argument("--policies", default="none,all_now,siren,safe_sequential,planner")
    ap.add_argument("--planner", default="", help="planner options, e.g. n_samples=4,horizon=20")
    args = ap.parse_args()
    suite = load_suite(args.suite)
    params = suite.params()
    idx = np.arange(0, len(suite), max(1, args.every))
    print(f"suite {suite.name}: {idx.size} of {len(suite)} scenarios, shards of {args.shard_size}")
    print(f"{'policy':<28} {'scen/s':>9} {'wall s':>8}  notes")
    for name in args.policies.split(","):
        spec = f"planner:{args.planner}" if name == "planner" and args.planner else name
        t0 = time.perf_counter()
        decisions = 0
        for s in range(0, idx.size, args.shard_size):
            sh = idx[s : s + args.shard_size]
            pol = build_policy(spec)
            rollout(params, pol, suite.build(sh), seed=int(sh[0]))
            decisions += getattr(pol, "decisions", 0)
        wall = time.perf_counter() - t0
        note = f"{1e3 * wall / decisions:.2f} ms per planned decision ({decisions})" if (
            decisions) else ""
        print(f"{spec:<28} {idx.size / wall:9.2f} {wall:8.2f}  {note}")


if __name__ == "__main__":
    main()
