"""The reference-policy table of docs/model.md: 1000 scenarios per policy at v_b = 5 m/s, n = 12.

Usage: .venv/bin/python scripts/model_table.py [--scenarios 1000] [--seed 0]
Prints a markdown table per preset (paper, realistic) with 95% confidence intervals.
"""

from __future__ import annotations

import argparse

import numpy as np

from dqjl_marl import core
from dqjl_marl.policies import make_policy, rollout


def fmt(values: np.ndarray, scale: float = 1.0) -> str:
    m, h, n = core.mean_ci(np.asarray(values, dtype=float) * scale)
    return f"{m:.2f} ± {h:.2f}" if n else "n/a"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--v-b", type=float, default=5.0)
    args = ap.parse_args()
    keys = core.keys_from_seeds(np.arange(args.seed, args.seed + args.scenarios))
    for preset in ("paper", "realistic"):
        params = core.make_params(preset)
        state = core.sample(params, keys, n=args.n, v_b=args.v_b)
        cell = f"n = {args.n}, v_b = {args.v_b} m/s, {args.scenarios} scenarios"
        print(f"\n### `{preset}` ({cell})\n")
        print(
            "| policy | clear time [s] | lane 0 cleared | EMV passing time [s] | EMV blocked |"
            " collision rate [%] | return | vehicle delay [s] |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for name in ("none", "all_now", "siren"):
            _, m, _ = rollout(params, make_policy(name), state, seed=args.seed)
            cleared = np.isfinite(m["clear_time"])
            blocked = ~np.isfinite(m["emv_passing_time"])
            print(
                f"| {name} | {fmt(m['clear_time'])} | {cleared.mean():.1%} |"
                f" {fmt(m['emv_passing_time'])} | {blocked.mean():.1%} |"
                f" {fmt(m['collided'], 100)} | {fmt(m['return'])} | {fmt(m['vehicle_delay'])} |"
            )


if __name__ == "__main__":
    main()
