"""Figures of a SUMO sensitivity study: passing time against spacing per speed and system,
and the heatmap of the reduction against ``siren`` per cell."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.report import style


def plot_sensitivity(per_cell: dict[str, dict[str, Any]], path: Path) -> None:
    """EMV passing time against spacing, one line per background speed, one panel per system."""
    systems = list(per_cell)
    if not systems:
        return
    fig, axes = style.new_figure((3.6 * len(systems), 3.4), 100, 1, len(systems), sharey=True,
                                 squeeze=False)
    speeds = sorted({c["v_b"] for s in systems for c in per_cell[s].values()})
    cmap = style.colormap("viridis")
    for ax, s in zip(axes[0], systems, strict=True):
        for j, vb in enumerate(speeds):
            cs = sorted((c for c in per_cell[s].values() if c["v_b"] == vb),
                        key=lambda c: c["spacing"])
            x = [c["spacing"] for c in cs]
            y = np.array([c["mean"] for c in cs])
            e = np.nan_to_num(np.array([c["ci"] for c in cs]))
            col = cmap(j / max(len(speeds) - 1, 1))
            ax.plot(x, y, "o-", ms=3, color=col, label=f"{vb:g} m/s")
            ax.fill_between(x, y - e, y + e, color=col, alpha=0.15)
        ax.set_title(s)
        ax.set_xlabel("spacing [m/veh]")
        style.grid(ax)
    axes[0][0].set_ylabel("EMV passing time [s]")
    axes[0][-1].legend(title="v_b", fontsize=7, title_fontsize=7)
    style.save(fig, path, dpi=120)


def plot_heatmap(reductions: dict[str, dict[str, Any]], path: Path) -> None:
    """Reduction [%] of EMV passing time against siren per (spacing, v_b) cell, with 95% CIs."""
    # "none" (nobody yields) dwarfs every other colour scale; show it only when it is alone.
    systems = [s for s in reductions if s != "none"] or list(reductions)
    cells = [c for c in reductions[systems[0]].values() if "spacing" in c]
    sps = sorted({c["spacing"] for c in cells})
    vbs = sorted({c["v_b"] for c in cells})
    fig, axes = style.new_figure((4.6 * len(systems), 4.0), 100, 1, len(systems), squeeze=False)
    for ax, s in zip(axes[0], systems, strict=True):
        lim = max([abs(c["mean"]) for c in reductions[s].values()
                   if "spacing" in c and np.isfinite(c["mean"])] or [1.0])
        grid = np.full((len(vbs), len(sps)), np.nan)
        ci = np.full_like(grid, np.nan)
        for c in reductions[s].values():
            if "spacing" in c:
                grid[vbs.index(c["v_b"]), sps.index(c["spacing"])] = c["mean"]
                ci[vbs.index(c["v_b"]), sps.index(c["spacing"])] = c["ci"]
        im = ax.imshow(grid, origin="lower", cmap="RdBu", vmin=-lim, vmax=lim, aspect="auto")
        for i in range(len(vbs)):
            for j in range(len(sps)):
                if np.isfinite(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.0f}\n±{ci[i, j]:.0f}", ha="center",
                            va="center", fontsize=6)
        ax.set_xticks(range(len(sps)), [f"{v:g}" for v in sps], fontsize=7)
        ax.set_yticks(range(len(vbs)), [f"{v:g}" for v in vbs], fontsize=7)
        ax.set_xlabel("spacing [m/veh]")
        ax.set_ylabel("v_b [m/s]")
        ax.set_title(f"{s}: reduction vs siren [%]", fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    style.save(fig, path, dpi=120)
