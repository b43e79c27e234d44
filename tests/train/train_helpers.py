"""Tiny-budget settings, the CLI helper and the metrics reader shared by the training tests."""

from __future__ import annotations

import csv
from pathlib import Path

from typer.testing import CliRunner

TINY = [
    "episodes=6", "buffer_size=512", "batch_size=16", "learning_starts=16", "eval_episodes=8",
    "checkpoint_every=3", "progress=false", "eps_steps=200", "loss_log_every=10",
]


def train_cli(args: list[str]):
    from dqjl_marl.cli import app

    return CliRunner().invoke(app, ["train", *args], catch_exceptions=False)


def metric_rows(run: Path, wall: bool = False) -> list[list[str]]:
    """metrics.csv rows; without the ``wall_s`` column unless ``wall`` (it differs on resume)."""
    with (run / "metrics.csv").open() as f:
        rows = list(csv.reader(f))
    if wall:
        return rows
    j = rows[0].index("wall_s")
    return [r[:j] + r[j + 1:] for r in rows]
