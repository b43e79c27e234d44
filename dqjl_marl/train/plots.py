"""Learning curves of a run; the figures live in :mod:`dqjl_marl.report.curves` (one style for
every figure) and the metrics.csv reader in :mod:`dqjl_marl.runs`. These names stay importable
from here for the trainers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dqjl_marl import runs
from dqjl_marl.report.curves import learning_curve, running_mean

__all__ = ["learning_curve", "read_episodes", "running_mean"]


def read_episodes(metrics_csv: Path) -> dict[str, np.ndarray]:
    """The ``kind=episode`` rows of a run's metrics.csv (:func:`dqjl_marl.runs.read_episodes`)."""
    return runs.read_episodes(metrics_csv)
