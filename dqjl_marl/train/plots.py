"""Learning curves (matplotlib, Agg backend, imported lazily)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dqjl_marl import runs
from dqjl_marl.runs import write_atomic


def read_episodes(metrics_csv: Path) -> dict[str, np.ndarray]:
    """The ``kind=episode`` rows of a run's metrics.csv (:func:`dqjl_marl.runs.read_episodes`)."""
    return runs.read_episodes(metrics_csv)


def running_mean(x: np.ndarray, window: int = 100) -> np.ndarray:
    """Mean of the last ``window`` values at each index (fewer at the start)."""
    if x.size == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def learning_curve(metrics_csv: Path, out_png: Path, label: str, window: int = 100) -> None:
    """Episode return and its running mean against episodes (the paper's training figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = read_episodes(metrics_csv)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(ep["episode"], ep["return"], color="0.8", lw=0.5, label="episode return")
    ax.plot(ep["episode"], running_mean(ep["return"], window), color="C0",
            label=f"running mean ({window})")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(label, fontsize=9)
    lo = np.nanpercentile(ep["return"], 2) if ep["return"].size else -1
    ax.set_ylim(bottom=min(lo, -300), top=0)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    write_atomic(out_png, fig.savefig, mkdir=False)
    plt.close(fig)
