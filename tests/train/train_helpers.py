"""Tiny-budget settings, the CLI helper and the metrics reader shared by the training tests."""

from __future__ import annotations

import csv
import json
import signal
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


def check_ctrl_c_resume(monkeypatch, trainer: type, method: str, after: int, args: list[str],
                        full: Path, part: Path) -> None:
    """Train ``args`` into ``part`` with one Ctrl-C (SIGINT) raised from ``trainer.method`` once
    ``after`` episodes are done, then ``--resume``: the same metrics (but wall time) and final
    evaluation as the uninterrupted run ``full``."""
    orig = getattr(trainer, method)

    def interrupting(self):
        orig(self)
        if self.episodes_done >= after and not getattr(self, "_sent", False):
            self._sent = True
            signal.raise_signal(signal.SIGINT)  # Ctrl-C in the middle of training

    monkeypatch.setattr(trainer, method, interrupting)
    res = train_cli([*args, "--run-dir", str(part)])
    assert res.exit_code == 130, res.output
    assert "interrupted" in res.output
    assert not (part / "summary.json").exists()
    monkeypatch.setattr(trainer, method, orig)
    res = train_cli(["--resume", str(part)])
    assert res.exit_code == 0, res.output
    assert metric_rows(part) == metric_rows(full)
    ef = json.loads((full / "eval.json").read_text())
    ep = json.loads((part / "eval.json").read_text())
    assert ef["policies"][ef["model"]] == ep["policies"][ep["model"]]

