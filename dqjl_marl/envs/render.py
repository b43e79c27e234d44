"""Pictures of DQJL episodes: an ``rgb_array`` road strip and time-space diagrams.

- :func:`road_strip` rasterises one batch row of a core :class:`~dqjl_marl.core.State` into a
  ``uint8 (H, W, 3)`` image with numpy only (the envs' ``rgb_array`` render mode and videos call it
  every step). Colours are :data:`COLORS`; a vehicle's colour is its state (:func:`vehicle_status`).
- :class:`HumanViewer` shows such frames in a matplotlib window (the ``human`` render mode).
- :func:`time_space_diagram` and :func:`time_space_grid` draw position against time per lane from
  a recorded rollout (:meth:`dqjl_marl.policies.Trajectory.arrays`); :func:`save_figure` writes a
  PNG atomically.

matplotlib is imported inside the functions that need it, never at module import. Figures for
files are built with :class:`matplotlib.figure.Figure` on the Agg canvas, so no pyplot state,
display or ``plt.show()`` is involved; only :class:`HumanViewer` uses pyplot.

Why it is long: the road strip, the viewer and the diagrams share the lane geometry and the
colours of :func:`vehicle_status`, so each picture of an episode looks the same everywhere.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.runs import write_atomic

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: RGB colours of :func:`road_strip`. The vehicle entries are the states of
#: :data:`VEHICLE_STATES`; the EMV has its own colour. Tests and docs refer to these names.
COLORS: dict[str, tuple[int, int, int]] = {
    "background": (78, 122, 66),  # verge beside the road
    "road": (68, 68, 72),  # asphalt of the study segment [0, L]
    "road_outside": (104, 104, 108),  # asphalt upstream of 0 and downstream of L
    "marking": (236, 236, 236),  # road edges (solid) and the lane divider (dashed)
    "segment_bound": (250, 212, 50),  # cross lines at x = 0 and x = L
    "time_bar": (200, 200, 200),  # bottom bar: elapsed fraction of the step limit t / T_max
    "driving": (52, 120, 230),  # z = 0: not instructed, keeps driving
    "reacting": (255, 236, 0),  # instructed (z = 1), perception-reaction time not yet over
    "braking": (255, 136, 0),  # yielding, reaction over, still moving (braking to a stop)
    "stopped": (170, 100, 220),  # yielding and stopped: pulled over (lane 1) or held in lane 1
    "crashed": (255, 0, 200),  # part of a collision (``state.crashed``)
    "emv": (230, 25, 25),  # the emergency vehicle (lane 0, front at ``state.emv_x``)
}

#: Vehicle state codes of :func:`vehicle_status`, in code order (0 = driving, ...).
VEHICLE_STATES = ("driving", "reacting", "braking", "stopped", "crashed")

_STATUS_RGB = np.array([COLORS[s] for s in VEHICLE_STATES], dtype=np.uint8)


# Road strip -------------------------------------------------------------------------------------


def vehicle_status(state: State, row: int = 0) -> np.ndarray:
    """``(K,)`` int codes into :data:`VEHICLE_STATES` for batch row ``row``; -1 = not drawn.

    Not drawn: padding slots and departed vehicles. ``crashed`` wins over the yield states;
    ``stopped`` is a yielding vehicle at speed 0; ``reacting`` a yielding one with reaction steps
    left; ``braking`` a yielding one whose reaction is over and that still moves.
    """
    z = state.z[row]
    code = np.where(z, np.where(state.reaction[row] > 0, 1, 2), 0)
    code = np.where(z & (state.v[row] <= 0.0), 3, code)
    code = np.where(state.crashed[row], 4, code)
    return np.where(state.real[row] & ~state.departed[row], code, -1)


@functools.lru_cache(maxsize=32)
def _layout(
    road_length: float, emv_length: float, length_max: float, width: int, height: int
) -> tuple[np.ndarray, float, float, tuple[tuple[int, int], tuple[int, int]]]:
    """Background picture, metres->pixel map and the vehicle rows of both lanes (cached)."""
    margin_up = emv_length + 2.0
    margin_down = length_max + 2.0
    x_min = -margin_up
    scale = width / (road_length + margin_up + margin_down)  # pixels per metre

    img = np.empty((height, width, 3), dtype=np.uint8)
    img[:] = COLORS["background"]
    road_top, road_bot = round(0.2 * height), round(0.8 * height)
    mid = (road_top + road_bot) // 2
    c0 = round((0.0 - x_min) * scale)
    cL = round((road_length - x_min) * scale)
    img[road_top:road_bot] = COLORS["road_outside"]
    img[road_top:road_bot, c0:cL] = COLORS["road"]
    line = max(1, height // 80)
    img[road_top : road_top + line] = COLORS["marking"]
    img[road_bot - line : road_bot] = COLORS["marking"]
    dash = max(2, round(3.0 * scale))  # 3 m dashes, 3 m gaps
    cols = np.arange(width)
    dashed = ((cols - c0) // dash) % 2 == 0
    img[mid - line // 2 - 1 : mid - line // 2 - 1 + line, dashed] = COLORS["marking"]
    bound = max(1, width // 400)
    for c in (c0, cL):
        img[road_top:road_bot, max(0, c - bound // 2) : min(width, c - bound // 2 + bound)] = (
            COLORS["segment_bound"]
        )
    # Vehicle rows: 64% of each lane's height, centred.
    lane_h = (road_bot - road_top) / 2
    pad = 0.18 * lane_h
    rows0 = (round(road_top + pad), round(road_top + lane_h - pad))
    rows1 = (round(road_top + lane_h + pad), round(road_bot - pad))
    img.setflags(write=False)
    return img, x_min, scale, (rows0, rows1)


class StripGeometry(NamedTuple):
    """Where :func:`road_strip` puts things: column ``c`` shows metres ``[x_min + c / scale,
    x_min + (c + 1) / scale)``; lane ``y``'s vehicles fill image rows ``lane_rows[y]`` (half-open).
    """

    x_min: float
    """Road position [m] of the left image edge."""
    scale: float
    """Pixels per metre."""
    lane_rows: tuple[tuple[int, int], tuple[int, int]]
    """``(first, end)`` image rows of the vehicles of lane 0 and of lane 1."""

    def column(self, x: float | np.ndarray) -> np.ndarray:
        """Image column of road position ``x`` [m] (may fall outside the image)."""
        return np.floor((np.asarray(x) - self.x_min) * self.scale).astype(np.int64)


def strip_geometry(params: Params, width: int = 800, height: int = 160) -> StripGeometry:
    """The metres-to-pixels layout of :func:`road_strip` for these parameters and size."""
    _, x_min, scale, rows = _layout(
        float(params.road_length),
        float(params.emv_length),
        float(params.length_max),
        int(width),
        int(height),
    )
    return StripGeometry(x_min, scale, rows)


def road_strip(
    state: State, params: Params, row: int = 0, width: int = 800, height: int = 160
) -> np.ndarray:
    """A top view of batch row ``row`` as an ``uint8 (height, width, 3)`` RGB image.

    Lane 0 (the EMV lane) is the upper lane, lane 1 (curb) the lower one; traffic drives to the
    right. The study segment ``[0, L]`` is the dark asphalt between two yellow cross lines, with
    room upstream for the EMV and downstream for departing vehicles. Every on-segment vehicle is
    a rectangle from its rear to its front coloured by its state (:func:`vehicle_status`,
    :data:`COLORS`); the EMV is red. A light bar along the bottom shows ``t / T_max``.

    Args:
        state: a batched core state.
        params: its scenario parameters (road length, EMV length, vehicle lengths).
        row: batch row to draw.
        width: image width [px] (>= 16).
        height: image height [px] (>= 16).

    Raises:
        ValueError: ``row`` outside the batch, or a too small ``width`` / ``height``.
    """
    if not 0 <= row < state.batch_size:
        raise ValueError(f"row = {row} is invalid; valid: 0 <= row < {state.batch_size}")
    if int(width) < 16 or int(height) < 16:
        raise ValueError(f"width = {width}, height = {height} is invalid; valid: both >= 16 px")
    base, x_min, scale, lane_rows = _layout(
        float(params.road_length),
        float(params.emv_length),
        float(params.length_max),
        int(width),
        int(height),
    )
    img = base.copy()
    W = img.shape[1]

    code = vehicle_status(state, row)
    idx = np.nonzero(code >= 0)[0]
    if idx.size:
        front = state.x[row, idx]
        rear = front - state.length[row, idx]
        c_lo = np.clip(np.floor((rear - x_min) * scale).astype(np.int64) + 1, 0, W)
        c_hi = np.clip(np.floor((front - x_min) * scale).astype(np.int64) + 1, 0, W)
        c_hi = np.maximum(c_hi, np.minimum(c_lo + 1, W))  # at least one pixel wide
        lanes = state.lane[row, idx]
        for c_a, c_b, ln, k in zip(c_lo, c_hi, lanes, code[idx], strict=True):
            r_a, r_b = lane_rows[int(ln)]
            img[r_a:r_b, c_a:c_b] = _STATUS_RGB[k]

    ex = float(state.emv_x[row])
    e_lo = int(np.clip(np.floor((ex - params.emv_length - x_min) * scale) + 1, 0, W))
    e_hi = int(np.clip(np.floor((ex - x_min) * scale) + 1, 0, W))
    if e_hi > e_lo:
        r_a, r_b = lane_rows[0]
        img[r_a:r_b, e_lo:e_hi] = COLORS["emv"]

    t_max = max(int(state.t_max[row]), 1)
    frac = min(max(float(state.t[row]) / t_max, 0.0), 1.0)
    bar = max(2, img.shape[0] // 40)
    img[-bar:, : round(frac * W)] = COLORS["time_bar"]
    return img


# Human window -----------------------------------------------------------------------------------


class HumanViewer:
    """Shows road-strip frames in a matplotlib window (the ``human`` render mode).

    On a headless machine (or with a non-interactive backend such as Agg) it draws into an
    off-screen figure instead, so ``render_mode="human"`` never fails there.

    Args:
        title: window title.
        pause: seconds :meth:`show` waits for the GUI event loop (interactive backends only).
    """

    def __init__(self, title: str = "dqjl", pause: float = 1e-3) -> None:
        self.title = title
        self.pause = pause
        self._fig: Any = None
        self._image: Any = None
        self._interactive = False

    def show(self, frame: np.ndarray) -> None:
        """Display ``frame`` (``uint8 (H, W, 3)``), opening the window at the first call."""
        frame = np.asarray(frame)
        if self._fig is None:
            self._open(frame)
        else:
            if self._image.get_array().shape != frame.shape:
                self._image.set_extent((-0.5, frame.shape[1] - 0.5, frame.shape[0] - 0.5, -0.5))
            self._image.set_data(frame)
        if self._interactive:
            import matplotlib.pyplot as plt

            self._fig.canvas.draw_idle()
            plt.pause(self.pause)
        else:
            self._fig.canvas.draw()

    def _open(self, frame: np.ndarray) -> None:
        import matplotlib

        backend = matplotlib.get_backend().lower()
        headless = os.name == "posix" and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        )
        interactive_backend = backend not in {"agg", "pdf", "ps", "svg", "cairo", "template"}
        if not interactive_backend or (headless and "macosx" not in backend):
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            fig = Figure(figsize=(frame.shape[1] / 100, frame.shape[0] / 100), dpi=100)
            FigureCanvasAgg(fig)
            self._interactive = False
        else:
            import matplotlib.pyplot as plt

            fig = plt.figure(self.title, figsize=(frame.shape[1] / 100, frame.shape[0] / 100))
            plt.ion()
            self._interactive = True
        ax = fig.add_axes((0, 0, 1, 1))
        ax.set_axis_off()
        self._image = ax.imshow(frame, interpolation="nearest")
        self._fig = fig

    def close(self) -> None:
        """Close the window (safe to call twice)."""
        if self._fig is not None and self._interactive:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
        self._fig = None
        self._image = None


# Time-space diagrams ----------------------------------------------------------------------------

_TS_COLORS = {
    "driving": "#3478e6",
    "yielding": "#ff8800",
    "emv": "#e61919",
    "instruction": "#111111",
    "segment": "#7a7a7a",
    "end": "#555555",
}


def _episode_end(done: np.ndarray) -> int:
    """Index of the first done step (the last one if never done)."""
    hits = np.nonzero(done)[0]
    return int(hits[0]) if hits.size else len(done) - 1


def _as_arrays(traj: Any) -> dict[str, np.ndarray]:
    if hasattr(traj, "arrays"):
        traj = traj.arrays()
    need = ("x", "lane", "z", "active", "instructed", "emv_x", "done", "time")
    missing = [k for k in need if k not in traj]
    if missing:
        raise ValueError(
            f"trajectory is missing key(s) {missing}; give Trajectory.arrays() of a recorded "
            "rollout (rollout(..., record=True))"
        )
    return traj


def time_space_diagram(
    traj: dict[str, np.ndarray],
    params: Params,
    row: int = 0,
    ax_lanes: Sequence[Axes] | None = None,
    title: str | None = None,
    metrics: Mapping[str, Any] | None = None,
) -> Figure:
    """Position against time in two stacked panels, lane 0 (EMV lane) above lane 1 (curb).

    One line per vehicle (its front) while it is on the segment and in that lane: blue while it
    drives, orange once it yields, so a pulled-over vehicle's line ends in the lane-0 panel and
    continues (orange, flat) in the lane-1 panel. Black triangles mark instructions, the thick red
    line is the EMV's front, dashed grey lines the segment ends ``0`` and ``L`` and the dotted
    vertical line the episode end.

    Args:
        traj: :meth:`Trajectory.arrays` of a recorded rollout (a ``Trajectory`` works too).
        params: the scenario parameters of the rollout.
        row: batch row to draw.
        ax_lanes: two axes to draw into (lane 0, lane 1); default: a new figure.
        title: title above the lane-0 panel.
        metrics: the rollout's docs/model.md §7 metrics (``(B,)`` arrays as from
            :func:`~dqjl_marl.policies.rollout`, or one episode's scalars). When given, the
            episode-end line is labelled (lane 0 cleared, collision, time limit) and, if
            ``emv_passing_time`` is later than the episode end, a thin dashed red line joins the
            EMV's last recorded position to ``(emv_passing_time, L)`` (the rest of its drive,
            simulated after the episode, drawn straight) with a red dot at the passing time.

    Returns:
        The figure holding the two panels.
    """
    a = _as_arrays(traj)
    B = a["x"].shape[1]
    if not 0 <= row < B:
        raise ValueError(f"row = {row} is invalid; valid: 0 <= row < {B}")
    end = _episode_end(a["done"][:, row])
    sl = slice(0, end + 1)
    t = np.asarray(a["time"])[sl]
    x = a["x"][sl, row]
    lane = a["lane"][sl, row]
    z = a["z"][sl, row].astype(bool)
    act = a["active"][sl, row].astype(bool)
    inst = a["instructed"][sl, row].astype(bool)
    emv = a["emv_x"][sl, row]
    L = float(params.road_length)
    info = _episode_info(metrics, row)
    emv_pass_time = info.get("emv_passing_time")

    if ax_lanes is None:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(6.4, 5.2), layout="constrained")
        axes = fig.subplots(2, 1, sharex=True, sharey=True)
    else:
        if len(ax_lanes) != 2:
            raise ValueError(f"ax_lanes must hold 2 axes (lane 0, lane 1), got {len(ax_lanes)}")
        axes = list(ax_lanes)
        fig = axes[0].figure

    for p, ax in enumerate(axes):
        here = act & (lane == p)
        drive = here & ~z
        yld = here & z
        # Join a line's driving and yielding parts: the last driving point starts the yield part.
        yld_join = yld | (drive & np.vstack([yld[1:], np.zeros_like(yld[:1])]))
        for mask, color in ((drive, _TS_COLORS["driving"]), (yld_join, _TS_COLORS["yielding"])):
            cols = np.nonzero(mask.any(axis=0))[0]
            if cols.size:
                ax.plot(t, np.where(mask[:, cols], x[:, cols], np.nan), color=color, lw=1.1)
        ti, ki = np.nonzero(inst & here)
        if ti.size:
            ax.plot(t[ti], x[ti, ki], "v", color=_TS_COLORS["instruction"], ms=5, zorder=4, mew=0)
        for y in (0.0, L):
            ax.axhline(y, color=_TS_COLORS["segment"], ls="--", lw=0.8, zorder=0)
        ax.axvline(t[-1], color=_TS_COLORS["end"], ls=":", lw=1.0, zorder=0)
        ax.set_ylabel("position [m]")
        ax.set_ylim(-params.emv_length - 2.0, L + params.length_max + 2.0)
        ax.grid(alpha=0.25, lw=0.5)
    ax0, ax1 = axes
    ax0.plot(t, emv, color=_TS_COLORS["emv"], lw=2.4, zorder=5)
    if emv_pass_time is not None and np.isfinite(emv_pass_time) and emv_pass_time > t[-1]:
        ax0.plot([t[-1], emv_pass_time], [emv[-1], L], color=_TS_COLORS["emv"], lw=1.0, ls="--")
        ax0.plot([emv_pass_time], [L], "o", color=_TS_COLORS["emv"], ms=4, zorder=5)
    t_right = max(float(t[-1]), float(emv_pass_time or 0.0), params.dt)
    ax0.set_xlim(-0.01 * t_right, 1.02 * t_right)
    if info.get("end"):
        ax1.annotate(
            info["end"],
            (t[-1], 0.02),
            xycoords=("data", "axes fraction"),
            fontsize=7,
            rotation=90,
            ha="right",
            va="bottom",
            color=_TS_COLORS["end"],
        )
    ax0.set_title(
        "lane 0 (EMV lane)" if title is None else f"{title}\nlane 0 (EMV lane)", fontsize=9
    )
    ax1.set_title("lane 1 (curb lane)", fontsize=9)
    ax1.set_xlabel("time [s]")
    _legend(ax0)
    return fig


def _episode_info(metrics: Mapping[str, Any] | None, row: int) -> dict[str, Any]:
    """EMV passing time and a label of why the episode ended, from the metrics of ``row``."""
    if metrics is None:
        return {}

    def get(key: str) -> Any:
        if key not in metrics:
            return None
        val = np.asarray(metrics[key])
        return (val[row] if val.ndim else val).item()

    out: dict[str, Any] = {}
    ept = get("emv_passing_time")
    if ept is not None and np.isfinite(ept):
        out["emv_passing_time"] = float(ept)
    if get("collided"):
        out["end"] = "collision"
    elif get("terminated"):
        out["end"] = "lane 0 cleared"
    elif get("truncated"):
        out["end"] = "time limit"
    return out


def _legend(ax: Axes) -> None:
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], color=_TS_COLORS["driving"], lw=1.1, label="driving"),
        Line2D([], [], color=_TS_COLORS["yielding"], lw=1.1, label="yielding"),
        Line2D([], [], color=_TS_COLORS["emv"], lw=2.4, label="EMV"),
        Line2D([], [], color=_TS_COLORS["instruction"], marker="v", ls="", label="instruction"),
        Line2D([], [], color=_TS_COLORS["end"], ls=":", label="episode end"),
    ]
    ax.legend(handles=handles, fontsize=7, loc="upper left", framealpha=0.85)


def time_space_grid(
    runs: list[tuple[str, dict[str, np.ndarray]]],
    params: Params,
    row: int = 0,
    path: str | Path | None = None,
    metrics: Sequence[Mapping[str, Any] | None] | None = None,
) -> Figure:
    """Several policies' time-space diagrams of one scenario side by side, one column each.

    Args:
        runs: ``(label, Trajectory.arrays())`` per policy, all of the same scenario.
        params: the scenario parameters.
        row: batch row to draw in every run.
        path: write the figure there as PNG (:func:`save_figure`) when given.
        metrics: per run, the metrics passed to :func:`time_space_diagram` (or None).

    Returns:
        The figure.
    """
    if not runs:
        raise ValueError("runs is empty: give at least one (label, trajectory) pair")
    if metrics is not None and len(metrics) != len(runs):
        raise ValueError(f"metrics has {len(metrics)} entries but runs has {len(runs)}")
    from matplotlib.figure import Figure

    n = len(runs)
    fig = Figure(figsize=(3.6 * n + 0.6, 5.2), layout="constrained")
    axes = fig.subplots(2, n, sharex="col", sharey=True, squeeze=False)
    for j, (label, traj) in enumerate(runs):
        met = None if metrics is None else metrics[j]
        time_space_diagram(traj, params, row, (axes[0, j], axes[1, j]), label, met)
        if j:
            axes[0, j].set_ylabel("")
            axes[1, j].set_ylabel("")
            legend = axes[0, j].get_legend()
            if legend is not None:
                legend.remove()
    if path is not None:
        save_figure(fig, path)
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Write ``fig`` as PNG atomically (temporary file in the same folder, then rename).

    Returns:
        The path written. A failure leaves any earlier file at ``path`` untouched.
    """
    return write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png",
                                                      pil_kwargs={"optimize": True}))
