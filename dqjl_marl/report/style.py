"""The one figure style of the package's result figures.

Every figure is a :class:`matplotlib.figure.Figure` on the Agg canvas (no pyplot state, no
display), laid out with ``constrained`` layout, with a light grid, written atomically as PNG
(:func:`save`). matplotlib is imported inside the functions, so importing this module is cheap.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dqjl_marl.runs import write_atomic

GRID_ALPHA = 0.3
"""Grid of every axis."""


def new_figure(figsize: tuple[float, float], dpi: int = 100, nrows: int = 1, ncols: int = 1,
               **subplots: Any):
    """``(fig, axes)``: a constrained-layout Figure and its axes (``fig.subplots``)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi, layout="constrained")
    return fig, fig.subplots(nrows, ncols, **subplots)


def grid(ax: Any) -> None:
    """The package's light grid on ``ax``."""
    ax.grid(alpha=GRID_ALPHA)


def save(fig: Any, path: str | Path, dpi: int | None = None) -> Path:
    """Write ``fig`` as PNG atomically (:func:`dqjl_marl.runs.write_atomic`)."""
    kwargs = {} if dpi is None else {"dpi": dpi}
    return write_atomic(path, lambda tmp: fig.savefig(tmp, **kwargs))


def colormap(name: str):
    """A registered matplotlib colormap (``viridis``, ``RdBu``, ...)."""
    import matplotlib

    return matplotlib.colormaps[name]
