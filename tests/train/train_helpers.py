"""Tiny-budget settings and the CLI helper shared by the training tests."""

from __future__ import annotations

from typer.testing import CliRunner

TINY = [
    "episodes=6", "buffer_size=512", "batch_size=16", "learning_starts=16", "eval_episodes=8",
    "checkpoint_every=3", "progress=false", "eps_steps=200", "loss_log_every=10",
]


def train_cli(args: list[str]):
    from dqjl_marl.cli import app

    return CliRunner().invoke(app, ["train", *args], catch_exceptions=False)
