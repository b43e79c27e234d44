"""The learner comparison's inputs: its constants, run folders read as :class:`Run`
(through :mod:`dqjl_marl.runs`), learning curves over seeds and the evaluation record;
split from :mod:`dqjl_marl.experiments.learners`, which re-exports every name."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from glob import glob
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl import runs as run_files
from dqjl_marl.config import ConfigError
from dqjl_marl.core import mean_ci

REFERENCES = ("siren", "none")
CURVE_METRICS = ("return", "clear_time", "collided")
# (key in evaluate's episodes, marl-eval metric name, label, higher is better)
EVAL_METRICS: tuple[tuple[str, str, str, bool], ...] = (
    ("emv_passing_time", "emv_passing_time", "EMV passing time [s]", False),
    ("clear_time", "clear_time", "clear time [s]", False),
    ("collided", "collision_rate", "collision rate", False),
    ("vehicle_delay", "vehicle_delay", "vehicle delay [s]", False),
    ("return", "return", "return", True),
    ("emv_reduction_vs_siren", "emv_reduction_vs_siren", "EMV time reduction vs siren [%]",
     True),
)
HIGHER_IS_BETTER = {m: hb for _, m, _, hb in EVAL_METRICS}
TRAINING_JSON_METRICS = ("return", "collision_rate", "clear_time")
ENV_NAME = "dqjl"


# Files --------------------------------------------------------------------------------------
def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


# Runs ---------------------------------------------------------------------------------------
@dataclass
class Run:
    """One training run folder."""

    path: Path
    name: str
    label: str
    seed: int
    config: dict[str, Any]
    summary: dict[str, Any]
    episodes: dict[str, np.ndarray] = field(repr=False)
    wall_estimated: bool = False

    @property
    def centralized(self) -> bool:
        """One central controller (the DQN family, ``dqfd``), not one policy per vehicle."""
        from dqjl_marl.train.registry import algorithm_of

        return not algorithm_of(self.config, str(self.path / "config.yaml")).multi_agent


def run_label(config: dict[str, Any]) -> str:
    """``<recipe>/<algorithm>[-global][-key=value]`` of a run's config (the algorithm:
    :func:`dqjl_marl.runs.algorithm_name`, e.g. ``dqfd``, ``iql``, ``ddqn``; runs with the same
    label are seeds of one learner)."""
    name = run_files.algorithm_name(config)
    if not name:
        raise ConfigError(f"config.yaml names no algorithm (none of the keys "
                          f"{', '.join(run_files.ALGORITHM_KEYS)}); valid: a dqjl run")
    # Settings that make a different learner, not another seed: global observations (the
    # decentralized default is local) and training-time scenario overrides such as rho.
    if config.get("observation", "local") != "local":
        name = f"{name}-{config['observation']}"
    for k, v in sorted((config.get("env_overrides") or {}).items()):
        name = f"{name}-{k}={v}"
    recipe = config.get("recipe")
    return f"{recipe}/{name}" if recipe else str(name)


def _is_run_dir(p: Path) -> bool:
    return (p.is_dir() and ".partial-" not in p.name and (p / "config.yaml").is_file()
            and (p / "metrics.csv").is_file())


def expand_runs(patterns: Sequence[str | Path]) -> list[Path]:
    """Run folders matching ``patterns`` (globs, run folders, or folders holding run folders)."""
    found: dict[Path, None] = {}
    for pat in patterns:
        hits = sorted(glob(str(pat))) or ([str(pat)] if Path(pat).exists() else [])
        if not hits:
            raise FileNotFoundError(f"--runs {pat!r} matches nothing; valid: run folders or globs")
        for h in hits:
            p = Path(h)
            if _is_run_dir(p):
                found[p] = None
            elif p.is_dir():
                for sub in sorted(p.iterdir()):
                    if _is_run_dir(sub):
                        found[sub] = None
    if not found:
        raise FileNotFoundError(
            f"--runs {list(map(str, patterns))} holds no run folder (config.yaml + metrics.csv)")
    return list(found)


def read_metrics(metrics_csv: Path) -> dict[str, np.ndarray]:
    """Episode rows of a metrics.csv (:func:`dqjl_marl.runs.read_episodes`) plus ``wall_s`` if
    logged (NaN where missing)."""
    return run_files.read_episodes(metrics_csv, (*run_files.EPISODE_COLUMNS, "wall_s"))


def load_run(path: Path) -> Run:
    """Read one run folder; wall time per row is logged, or estimated (see ``wall_estimated``):
    ``summary.json``'s ``wall_s`` scaled by the fraction of env steps done at that row."""
    path = Path(path)
    config = run_files.read_run_mapping(path) or {}
    summary = run_files.read_summary(path) or {}
    ep = read_metrics(path / "metrics.csv")
    estimated = False
    if ep["wall_s"].size and not np.isfinite(ep["wall_s"]).all():
        total = summary.get("wall_s")
        steps = float(summary.get("env_steps") or (ep["env_step"][-1] if ep["env_step"].size
                                                   else 0))
        if total is not None and steps > 0:
            est = float(total) * ep["env_step"] / steps
            ep["wall_s"] = np.where(np.isfinite(ep["wall_s"]), ep["wall_s"], est)
            estimated = True
    return Run(path=path, name=path.name, label=run_label(config), seed=int(config.get("seed", 0)),
               config=config, summary=summary, episodes=ep, wall_estimated=estimated)


def load_runs(patterns: Sequence[str | Path]) -> list[Run]:
    """Every run of ``patterns``, with run names made unique (parent prefix when needed)."""
    runs = [load_run(p) for p in expand_runs(patterns)]
    names = [r.name for r in runs]
    for r in runs:
        if names.count(r.name) > 1:
            r.name = f"{r.path.parent.name}_{r.name}"
    return runs


def group_runs(runs: Sequence[Run]) -> dict[str, list[Run]]:
    """Runs by learner label, centralized learners first, then by name; seeds sorted."""
    groups: dict[str, list[Run]] = {}
    for r in sorted(runs, key=lambda r: (not r.centralized, r.label, r.seed)):
        groups.setdefault(r.label, []).append(r)
    return groups


# Curves -------------------------------------------------------------------------------------
def nan_running_mean(x: np.ndarray, window: int) -> np.ndarray:
    """Running mean over the last ``window`` entries ignoring NaN (NaN while none is finite).

    ``report.curves.running_mean`` is the NaN-free version; clear time is NaN for collided
    episodes, so it needs this one."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    c = np.cumsum(np.insert(np.where(ok, x, 0.0), 0, 0.0))
    n = np.cumsum(np.insert(ok.astype(float), 0, 0.0))
    idx = np.arange(1, x.size + 1)
    lo = np.maximum(0, idx - window)
    cnt = n[idx] - n[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, (c[idx] - c[lo]) / np.maximum(cnt, 1), np.nan)


def curve_band(curves: Sequence[tuple[np.ndarray, np.ndarray]], points: int = 200
               ) -> dict[str, np.ndarray] | None:
    """Mean over seeds, 95% t CI half-width and count (:func:`dqjl_marl.core.mean_ci` per grid
    point) of curves ``(x, y)`` interpolated on a common grid from the largest first x to the
    smallest last x (the range every seed covers)."""
    curves = [(x, y) for x, y in curves if x.size and np.isfinite(x).all()]
    if not curves:
        return None
    lo = max(float(x[0]) for x, _ in curves)
    hi = min(float(x[-1]) for x, _ in curves)
    if hi <= lo:
        hi = lo
    grid = np.linspace(lo, hi, points)
    ys = []
    for x, y in curves:
        ok = np.isfinite(y)
        ys.append(np.interp(grid, x[ok], y[ok]) if ok.any() else np.full(points, np.nan))
    y = np.stack(ys)
    mean, ci, n = (np.array(col) for col in zip(*(mean_ci(y[:, k]) for k in range(points)),
                                                strict=True))
    return {"x": grid, "mean": mean, "ci": ci, "n": n}


def learning_curves(groups: dict[str, list[Run]], window: int = 100, points: int = 200
                    ) -> dict[str, dict[str, dict[str, dict[str, np.ndarray] | None]]]:
    """``{axis: {label: {metric: band}}}`` for axis ``env_steps`` and ``wall_s``."""
    from dqjl_marl.report.curves import running_mean

    out: dict[str, dict[str, Any]] = {"env_steps": {}, "wall_s": {}}
    for label, runs in groups.items():
        per_axis: dict[str, dict[str, list]] = {"env_steps": {}, "wall_s": {}}
        for r in runs:
            ep = r.episodes
            ys = {"return": running_mean(ep["return"], window),
                  "clear_time": nan_running_mean(ep["clear_time"], window),
                  "collided": running_mean(ep["collided"], window)}
            for axis, x in (("env_steps", ep["env_step"]), ("wall_s", ep["wall_s"])):
                for m, y in ys.items():
                    per_axis[axis].setdefault(m, []).append((x, y))
        for axis in out:
            out[axis][label] = {m: curve_band(c, points) for m, c in per_axis[axis].items()}
    return out


@dataclass
class EvalRecord:
    """One evaluation of one policy on one (suite, rho)."""

    policy: str          # run name or reference rule
    label: str           # learner label or rule name
    seed: int | None
    suite: str
    rho: float
    out: Path
    rows: list[dict[str, Any]]
    overall: dict[str, Any]
    siren_by_index: dict[int, float]


def _rho_tag(rho: float) -> str:
    return f"rho{float(rho)!r}"


def task_name(suite: str, rho: float) -> str:
    """marl-eval task of a suite at a rho: ``heldout_rho0.25``, ``heldout_rho1.0``."""
    return f"{Path(suite).stem}_{_rho_tag(rho)}"


def _episode_values(rec: EvalRecord, key: str) -> np.ndarray:
    """Per-episode values of a metric (``emv_reduction_vs_siren`` in percent per episode)."""
    if key == "emv_reduction_vs_siren":
        return np.array([
            100.0 * (rec.siren_by_index[r["index"]] - r["emv_passing_time"])
            / rec.siren_by_index[r["index"]]
            if rec.siren_by_index.get(r["index"]) else math.nan for r in rec.rows], dtype=float)
    return np.array([math.nan if r[key] is None else float(r[key]) for r in rec.rows],
                    dtype=float)
