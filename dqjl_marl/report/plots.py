"""Figures of evaluation results: grid heatmaps, passing-time distributions, time-space diagrams.

matplotlib is imported inside the functions (Agg backend, figures built with
``matplotlib.figure.Figure``, no pyplot state), so importing this module stays cheap. Every
figure is written atomically as a small PNG.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.runs import write_atomic

METRIC_LABELS = {
    "emv_passing_time": "EMV passing time [s]",
    "emv_reduction_vs_siren": "EMV passing time reduction vs siren [%]",
    "clear_time": "clear time [s]",
    "collided": "collision rate",
    "vehicle_delay": "vehicle delay [s]",
    "return": "return",
}


def _save(fig, path: str | Path, dpi: int = 90) -> Path:
    return write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi))


def _grid(cells: Sequence[Mapping[str, Any]], metric: str):
    """(spacings, speeds, mean (S, V), ci (S, V)) of per-cell summaries."""
    spacings = sorted({c["spacing"] for c in cells})
    speeds = sorted({c["v_b"] for c in cells})
    mean = np.full((len(spacings), len(speeds)), np.nan)
    ci = np.full_like(mean, np.nan)
    for c in cells:
        s = c.get(metric)
        if not s:
            continue
        i, j = spacings.index(c["spacing"]), speeds.index(c["v_b"])
        mean[i, j], ci[i, j] = s["mean"], s["ci"]
    return spacings, speeds, mean, ci


def heatmaps(
    cells_by_policy: Mapping[str, Sequence[Mapping[str, Any]]],
    metric: str,
    path: str | Path,
    cmap: str | None = None,
    center: float | None = None,
) -> Path:
    """One heatmap panel per policy over (spacing, v_b) of ``metric``, each cell annotated with
    its mean and 95% CI half-width; a shared colour scale (``center`` makes it symmetric)."""
    from matplotlib.figure import Figure

    labels = [k for k, v in cells_by_policy.items() if v and v[0].get("v_b") is not None]
    if not labels:
        raise ValueError("heatmaps need grid suites (cells with spacing and v_b)")
    grids = {k: _grid(cells_by_policy[k], metric) for k in labels}
    allv = np.concatenate([g[2].ravel() for g in grids.values()])
    allv = allv[np.isfinite(allv)]
    vmin, vmax = (float(allv.min()), float(allv.max())) if allv.size else (0.0, 1.0)
    if center is not None:
        # 95th percentile of the deviations: one extreme policy does not wash out the others.
        dev = np.abs(allv - center) if allv.size else np.ones(1)
        half = max(float(np.percentile(dev, 95)), 1e-9)
        vmin, vmax = center - half, center + half
    scale = 100.0 if metric == "collided" else 1.0
    n = len(labels)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(4.2 * cols + 0.8, 3.4 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    im = None
    for ax, label in zip(axes, labels, strict=False):
        spacings, speeds, mean, ci = grids[label]
        im = ax.imshow(mean, origin="lower", aspect="auto", vmin=vmin, vmax=vmax,
                       cmap=cmap or ("RdBu" if center is not None else "viridis_r"))
        ax.set_xticks(range(len(speeds)), [f"{v:g}" for v in speeds])
        ax.set_yticks(range(len(spacings)), [f"{s:g}" for s in spacings])
        ax.set_xlabel("v_b [m/s]")
        ax.set_ylabel("spacing [m/veh]")
        ax.set_title(label, fontsize=9)
        for i in range(len(spacings)):
            for j in range(len(speeds)):
                if np.isfinite(mean[i, j]):
                    txt = f"{mean[i, j] * scale:.0f}" if scale != 1 else f"{mean[i, j]:.1f}"
                    if np.isfinite(ci[i, j]):
                        txt += f"\n±{ci[i, j] * scale:.1f}"
                    r, g, b, _ = im.cmap(im.norm(mean[i, j]))
                    ink = "white" if 0.299 * r + 0.587 * g + 0.114 * b < 0.5 else "black"
                    ax.text(j, i, txt, ha="center", va="center", fontsize=5.5, color=ink)
    for ax in axes[n:]:
        ax.set_visible(False)
    if im is not None:
        fig.colorbar(im, ax=list(axes[:n]), shrink=0.8, label=METRIC_LABELS.get(metric, metric))
    return _save(fig, path)


def distributions(
    rows_by_policy: Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | Path,
    metric: str = "emv_passing_time",
) -> Path:
    """Violin plot of ``metric`` per policy, with collided episodes marked separately."""
    from matplotlib.figure import Figure

    labels = list(rows_by_policy)
    data = []
    for k in labels:
        v = np.array([np.nan if r[metric] is None else r[metric] for r in rows_by_policy[k]],
                     dtype=float)
        data.append(v[np.isfinite(v)])
    fig = Figure(figsize=(1.3 * len(labels) + 2.5, 3.6), layout="constrained")
    ax = fig.subplots()
    pos = np.arange(1, len(labels) + 1)
    keep = [i for i, d in enumerate(data) if d.size]
    if keep:
        ax.violinplot([data[i] for i in keep], positions=pos[keep], showmedians=True)
    for i, k in enumerate(labels):
        rows = rows_by_policy[k]
        coll = np.array([bool(r["collided"]) for r in rows]) if rows else np.zeros(0, bool)
        if coll.size:
            ax.text(pos[i], ax.get_ylim()[1] if keep else 0, f"{100 * coll.mean():.0f}% coll.",
                    ha="center", va="top", fontsize=7)
    ax.set_xticks(pos, labels, rotation=20, fontsize=8)
    ax.set_ylabel(METRIC_LABELS.get(metric, metric))
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


def time_space(
    runs: Sequence[tuple[str, dict[str, np.ndarray]]],
    params,
    path: str | Path,
    row: int = 0,
    metrics: Sequence[Mapping[str, Any] | None] | None = None,
) -> Path:
    """Time-space diagrams of one scenario under each policy side by side
    (:func:`dqjl_marl.envs.render.time_space_grid`)."""
    from dqjl_marl.envs.render import time_space_grid

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    time_space_grid(list(runs), params, row=row, path=path, metrics=metrics)
    return path


def mdp_vs_sumo_figure(csv_path: Path, path: Path) -> bool:
    """Scatter of MDP against SUMO EMV passing time per scenario and system pair."""
    import csv

    import numpy as np
    from matplotlib.figure import Figure

    if not csv_path.is_file():
        return False
    with csv_path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return False
    fig = Figure(figsize=(4.6, 4.2), dpi=100, layout="constrained")
    ax = fig.subplots()
    pairs = sorted({(r["mdp_policy"], r["sumo_system"]) for r in rows})
    hi = 0.0
    for k, (m, s) in enumerate(pairs):
        sel = [r for r in rows if r["mdp_policy"] == m and r["sumo_system"] == s]
        x = np.array([float(r["mdp_emv_passing_time"]) for r in sel])
        y = np.array([float(r["sumo_emv_passing_time"]) for r in sel])
        ok = np.isfinite(x) & np.isfinite(y)
        if ok.any():
            hi = max(hi, float(x[ok].max()), float(y[ok].max()))
        ax.scatter(x[ok], y[ok], s=8, alpha=0.6, color=f"C{k}", label=f"{m} / {s}")
    ax.plot([0, hi], [0, hi], color="0.5", lw=1, ls=":")
    ax.set_xlabel("MDP EMV passing time [s]")
    ax.set_ylabel("SUMO EMV passing time [s]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    write_atomic(path, fig.savefig)
    return True
