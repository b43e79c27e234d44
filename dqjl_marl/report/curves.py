"""Training-curve figures from run folders: one run's learning curve, every run of a list, and
the variant comparison (mean over seeds with a min..max band). Drawn in the style of
:mod:`dqjl_marl.report.style`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl import runs
from dqjl_marl.report import style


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
    ep = runs.read_episodes(metrics_csv)
    fig, ax = style.new_figure((6, 3.5))
    ax.plot(ep["episode"], ep["return"], color="0.8", lw=0.5, label="episode return")
    ax.plot(ep["episode"], running_mean(ep["return"], window), color="C0",
            label=f"running mean ({window})")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(label, fontsize=9)
    lo = np.nanpercentile(ep["return"], 2) if ep["return"].size else -1
    ax.set_ylim(bottom=min(lo, -300), top=0)
    ax.legend(fontsize=8, loc="lower right")
    style.grid(ax)
    style.save(fig, out_png)


def runs_curves(run_dirs: Sequence[str | Path], path: Path, window: int = 100,
                title: str = "decentralized learners") -> None:
    """Running-mean training return of every run in ``run_dirs`` (from its ``metrics.csv``)."""
    fig, ax = style.new_figure((7, 4))
    drawn = 0
    for k, r in enumerate(run_dirs):
        try:
            ep = runs.read_episodes(Path(r) / "metrics.csv")
            y = running_mean(np.asarray(ep["return"], dtype=float), window)
        except Exception:  # a recipe family that logs differently: leave it out of the figure
            continue
        ax.plot(np.arange(1, len(y) + 1), y, color=f"C{k}", label=Path(r).name)
        drawn += 1
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return (running mean of {window})")
    ax.set_title(title, fontsize=9)
    style.grid(ax)
    if drawn:
        ax.legend(fontsize=7, loc="lower right")
    style.save(fig, path)


def variant_curves(bands: Sequence[dict[str, Any]], path: Path, recipe: str, window: int,
                   none_return: float | None = None) -> None:
    """The variant comparison: per band ``{"color", "label", "curves"}`` (one running-mean
    curve per seed) the mean over seeds and its min..max band; the paper's -250 and, if given,
    the held-out return of never instructing."""
    fig, ax = style.new_figure((7, 4))
    for b in bands:
        n = min(len(c) for c in b["curves"])
        c = np.stack([c[:n] for c in b["curves"]])
        x = np.arange(1, n + 1)
        ax.plot(x, c.mean(0), color=b["color"], label=b["label"])
        ax.fill_between(x, c.min(0), c.max(0), color=b["color"], alpha=0.2, lw=0)
    ax.set_xlabel("episode")
    ax.set_ylabel(f"return (running mean of {window})")
    ax.set_title(f"{recipe} recipe: mean over seeds, band = min..max", fontsize=9)
    ax.axhline(-250, color="0.5", ls=":", lw=1, label="paper: DDQN/Dueling ≈ -250")
    if none_return is not None:
        ax.axhline(none_return, color="k", ls="--", lw=1,
                   label="never instruct (none), held-out mean")
    ax.legend(fontsize=8, loc="lower right")
    style.grid(ax)
    style.save(fig, path)
