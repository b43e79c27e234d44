"""The "Decentralized learners" table of docs/results_learning.md from `dqjl evaluate` folders.

`python scripts/marl_dqfd_table.py EV` reads EV/<model>_s<seed>/episodes.csv (best_marl runs),
EV/<model>_none and EV/<model>_safe_sequential (model: paper, realistic) and prints, per model,
per-seed and pooled mean ± 95% CI over the paper_grid scenarios, with the paired differences
against none and safe_sequential on the same scenarios. The EMV passing time is NaN where the EMV
never gets through; its mean covers the other episodes, whose share is the "EMV passes" column.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from dqjl_marl import core

KEYS = ("return", "collided", "emv_passing_time")
HEAD = ("| policy | seed | return | collisions [%] | EMV passing time [s] | EMV passes [%] | "
        "return − none | return − safe_sequential |\n|---|---|---|---|---|---|---|---|")


def load(ev: Path, name: str) -> dict[str, np.ndarray] | None:
    f = ev / name / "episodes.csv"
    if not f.is_file():
        return None
    rows = sorted(csv.DictReader(f.open()), key=lambda r: int(r["index"]))
    return {k: np.array([float(r[k]) for r in rows]) for k in KEYS}


def cell(x: np.ndarray, digits: int = 1) -> str:
    m = core.mean_ci(x)
    return core.format_mean_ci(m.mean, m.ci, digits)


def emv(m: dict) -> str:
    """The EMV passing time over the episodes where the EMV passes, and their share."""
    t = m["emv_passing_time"]
    ok = np.isfinite(t)
    return f"{cell(t[ok], 2)} | {100 * ok.mean():.1f}"


def line(name: str, seed: str, m: dict, base: dict, reps: int = 1) -> str:
    diffs = [cell(m["return"] - np.tile(b["return"], reps)) if b is not None else ""
             for b in (base["none"], base["safe_sequential"])]
    return (f"| {name} | {seed} | {cell(m['return'])} | {cell(100 * m['collided'], 2)} | "
            f"{emv(m)} | {diffs[0]} | {diffs[1]} |")


def main(ev: Path) -> None:
    for model in ("paper", "realistic"):
        base = {p: load(ev, f"{model}_{p}") for p in ("none", "safe_sequential")}
        print(f"\n#### {model}\n\n{HEAD}")
        for p, m in base.items():
            if m is not None:
                print(f"| {p} | – | {cell(m['return'])} | {cell(100 * m['collided'], 2)} | "
                      f"{emv(m)} | | |")
        seeds = [(s, m) for s in (0, 1, 2) if (m := load(ev, f"{model}_s{s}")) is not None]
        for s, m in seeds:
            print(line("best_marl", str(s), m, base))
        if len(seeds) > 1:
            pool = {k: np.concatenate([m[k] for _, m in seeds]) for k in KEYS}
            print(line("best_marl", f"pooled ({len(seeds)} seeds)", pool, base, len(seeds)))


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "ev"))
