"""A run's ``metrics.csv`` (and TensorBoard events with ``logger: tensorboard``), written by
every trainer.

One file with a ``kind`` column. ``kind=episode`` rows (one per finished episode): ``episode,
env_step, update, return, length [steps], clear_time [s], collided, epsilon``; ``kind=update``
rows: ``episode, env_step, update, epsilon, loss`` (the mean loss since the last such row).
Every row has ``wall_s``: seconds of training wall time since the run started (continuing across
resume; the only column that differs between a resumed and an uninterrupted run).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from dqjl_marl.config import ConfigError

METRIC_COLUMNS = (
    "kind", "episode", "env_step", "update", "return", "length", "clear_time", "collided",
    "epsilon", "loss", "wall_s",
)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


class MetricsLog:
    """``metrics.csv`` (and TensorBoard events with ``logger=tensorboard``)."""

    def __init__(self, run_dir: Path, tensorboard: bool, truncate_at: int | None) -> None:
        self.path = run_dir / "metrics.csv"
        if truncate_at is None:
            self.file = self.path.open("w", newline="")
            self.file.write(",".join(METRIC_COLUMNS) + "\n")
        else:
            # Resume: drop rows written after the checkpoint, so a resumed run's file is the
            # same as an uninterrupted one's.
            self.file = self.path.open("r+", newline="")
            self.file.truncate(truncate_at)
            self.file.seek(truncate_at)
        self.writer = csv.writer(self.file, lineterminator="\n")
        self.bad_loss: tuple[int, float] | None = None
        """``(update, loss)`` of the first non-finite loss logged (the trainers stop on it)."""
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:  # pragma: no cover - optional dependency
                raise ConfigError(
                    "logger=tensorboard needs the tensorboard package "
                    "(pip install dqjl_marl[tensorboard]); use logger=csv"
                ) from exc
            self.tb = SummaryWriter(str(run_dir / "tb"))

    def episode(
        self, ep: int, env_step: int, upd: int, m: dict[str, Any], eps: float, wall_s: float
    ) -> None:
        self.writer.writerow([_fmt(v) for v in (
            "episode", ep, env_step, upd, m["return"], m["length"], m["clear_time"],
            int(m["collided"]), eps, float("nan"), round(wall_s, 3))])
        if self.tb is not None:
            self.tb.add_scalar("episode/return", m["return"], ep)
            self.tb.add_scalar("episode/length", m["length"], ep)
            self.tb.add_scalar("episode/collided", float(m["collided"]), ep)
            if not math.isnan(m["clear_time"]):
                self.tb.add_scalar("episode/clear_time", m["clear_time"], ep)
            if not math.isnan(eps):
                self.tb.add_scalar("train/epsilon", eps, ep)

    def loss(
        self, ep: int, env_step: int, upd: int, eps: float, loss: float, wall_s: float
    ) -> None:
        nan = float("nan")
        if self.bad_loss is None and not math.isfinite(loss):
            self.bad_loss = (upd, loss)
        self.writer.writerow([_fmt(v) for v in (
            "update", ep, env_step, upd, nan, nan, nan, "", eps, loss, round(wall_s, 3))])
        if self.tb is not None:
            self.tb.add_scalar("train/loss", loss, upd)

    def flush(self) -> int:
        self.file.flush()
        if self.tb is not None:
            self.tb.flush()
        return self.file.tell()

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()
