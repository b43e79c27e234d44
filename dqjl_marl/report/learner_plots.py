"""Figures of the learner comparison (``dqjl learners``): learning curves, rho sweep, IQM and
performance profiles.

matplotlib is imported inside the functions (``matplotlib.figure.Figure``, no pyplot state, so
no backend is switched); every figure is written atomically.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.report.plots import _save  # one atomic PNG writer for every report figure

CURVE_PANELS = (("return", "return"), ("clear_time", "clear time [s]"),
                ("collided", "collision rate"))
RHO_PANELS = (("emv_passing_time", "EMV passing time [s]"),
              ("emv_reduction_vs_siren", "reduction vs siren [%]"),
              ("collision_rate", "collision rate"), ("return", "return"))
REFERENCE_STYLE = {"siren": dict(color="k", ls="--"), "none": dict(color="0.5", ls=":")}


def learning_curves_figure(bands: Mapping[str, Mapping[str, Mapping[str, np.ndarray] | None]],
                           xlabel: str, path: str | Path, window: int, note: str = "") -> Path:
    """Three panels (return, clear time, collision rate): per learner the mean over seeds of the
    running mean with its 95% CI band across seeds."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(13, 4), layout="constrained")
    axes = fig.subplots(1, 3)
    for k, (label, metrics) in enumerate(bands.items()):
        for ax, (m, _) in zip(axes, CURVE_PANELS, strict=True):
            b = metrics.get(m)
            if b is None:
                continue
            n = int(np.max(b["n"])) if b["n"].size else 0
            ax.plot(b["x"], b["mean"], color=f"C{k % 10}", label=f"{label} ({n} seeds)")
            ok = np.isfinite(b["ci"])
            if ok.any():
                ax.fill_between(b["x"], b["mean"] - np.where(ok, b["ci"], 0),
                                b["mean"] + np.where(ok, b["ci"], 0), color=f"C{k % 10}",
                                alpha=0.2, lw=0)
    for ax, (_, ylabel) in zip(axes, CURVE_PANELS, strict=True):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"{ylabel} (running mean of {window})")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    title = "training curves: mean over seeds, band = 95% CI across seeds"
    fig.suptitle(title + (f"\n{note}" if note else ""), fontsize=9)
    return _save(fig, path)


def rho_figure(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str = "") -> Path:
    """Metric vs rho per learner (mean over seeds, error bars = 95% CI across seeds, or over
    scenarios for one seed and the rules; rules dashed)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 3.8), layout="constrained")
    axes = fig.subplots(1, len(RHO_PANELS))
    labels = list(dict.fromkeys(r["learner"] for r in rows))
    for k, lab in enumerate(labels):
        sub = sorted((r for r in rows if r["learner"] == lab), key=lambda r: r["rho"])
        x = np.array([r["rho"] for r in sub], dtype=float)
        for ax, (m, _) in zip(axes, RHO_PANELS, strict=True):
            multi = [r["seeds"] > 1 for r in sub]
            y = np.array([r[m]["mean"] if s else r[m]["pooled_mean"]
                          for r, s in zip(sub, multi, strict=True)], dtype=float)
            e = np.array([r[m]["ci_seeds"] if s else r[m]["ci_pooled"]
                          for r, s in zip(sub, multi, strict=True)], dtype=float)
            e = np.where(np.isfinite(e), e, 0.0)
            style = REFERENCE_STYLE.get(lab, {"color": f"C{k % 10}", "ls": "-"})
            ax.errorbar(x, y, yerr=e, marker="o", ms=3, capsize=2, label=lab, **style)
    for ax, (_, ylabel) in zip(axes, RHO_PANELS, strict=True):
        ax.set_xlabel("rho")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"{title}: metrics against rho (bars: 95% CI)", fontsize=9)
    return _save(fig, path)


def iqm_figure(agg: Mapping[str, Any], path: str | Path) -> Path:
    """One panel per metric: IQM of the normalised score per algorithm with its 95%
    stratified-bootstrap CI."""
    from matplotlib.figure import Figure

    metrics = list(agg["metrics"])
    fig = Figure(figsize=(4.2 * max(1, len(metrics)), 0.5 + 0.45 * _n_algos(agg) + 1.2),
                 layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, max(1, len(metrics))))
    for ax, m in zip(axes, metrics, strict=False):
        algos = agg["metrics"][m]["algorithms"]
        names = list(algos)
        for i, a in enumerate(names):
            lo, hi = algos[a]["iqm_ci"]
            ax.barh(i, hi - lo, left=lo, height=0.6, color=f"C{i % 10}", alpha=0.5)
            ax.plot([algos[a]["iqm"]] * 2, [i - 0.3, i + 0.3], color="k", lw=1.5)
        ax.set_yticks(range(len(names)), labels=names, fontsize=8)
        ax.set_xlim(-0.02, 1.02)
        ax.set_xlabel(f"IQM normalised {m}")
        ax.grid(alpha=0.3, axis="x")
    fig.suptitle("IQM over runs x tasks (min-max normalised per task, 1 = best); "
                 "bars: 95% stratified-bootstrap CI", fontsize=9)
    return _save(fig, path)


def profile_figure(agg: Mapping[str, Any], path: str | Path) -> Path:
    """One panel per metric: fraction of (run, task) normalised scores > tau, with bands."""
    from matplotlib.figure import Figure

    metrics = list(agg["metrics"])
    taus = np.asarray(agg["taus"])
    fig = Figure(figsize=(4.4 * max(1, len(metrics)), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, max(1, len(metrics))))
    for ax, m in zip(axes, metrics, strict=False):
        for i, (a, st) in enumerate(agg["metrics"][m]["algorithms"].items()):
            ax.plot(taus, st["profile"], color=f"C{i % 10}", label=a)
            lo, hi = np.asarray(st["profile_ci"])
            ax.fill_between(taus, lo, hi, color=f"C{i % 10}", alpha=0.2, lw=0)
        ax.set_xlabel(f"normalised {m} (tau)")
        ax.set_ylabel("fraction of runs with score > tau")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("performance profiles (95% stratified-bootstrap bands)", fontsize=9)
    return _save(fig, path)


def _n_algos(agg: Mapping[str, Any]) -> int:
    return max((len(v["algorithms"]) for v in agg["metrics"].values()), default=1)


__all__ = ["iqm_figure", "learning_curves_figure", "profile_figure", "rho_figure"]
