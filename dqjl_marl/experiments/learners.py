"""Learner comparison: learning curves, final evaluation table, marl-eval JSON, IQM/profiles.

``dqjl learners --runs GLOB...`` reads finished training run folders (``dqjl train`` layout:
``config.yaml``, ``metrics.csv``, ``summary.json``) of any learner, centralized (``variant:``
in the config) or decentralized (``learner:``), and writes into ``--out``::

    learning_curves_steps.png   running-mean training return, clear time and collision rate
                                vs env steps, mean over seeds with a 95% CI band
    learning_curves_wall.png    the same vs wall time
    evals/<run>__<suite>__rho<r>/   one ``dqjl evaluate`` folder per (policy, suite, rho):
                                resumable, ``siren`` and ``none`` as references
    table.md, table.csv         per learner, suite and rho: mean over seeds of each run's mean,
                                95% CI across seeds and the pooled per-scenario CI
    rho_<suite>.png             metrics against rho per learner
    marl_eval.json              InstaDeep marl-eval raw-data format (final evaluation)
    marl_eval_training.json     the same format with the training curve as the steps
    marl_eval_refs.json         the reference rules' per-task scores (used for normalising)
    iqm.png, performance_profile.png, aggregates.json   rliable-style statistics (see below)
    summary.md                  what was done, the table and links to the figures

Learner labels are ``<recipe>/<learner or variant>`` (e.g. ``paper/ddqn``); runs with the same
label are seeds of one learner.

marl-eval format (``id-marl-eval``, ``marl_eval.utils.data_processing_utils``)::

    {env: {task: {algorithm: {"seed_<s>": {"step_0": {"step_count": int,
        "elapsed_time": float, metric: [per-episode values]}, ..., "absolute_metrics":
        {metric: [values]}}}}}}

``data_process_pipeline`` takes the mean of every list and ``create_matrices_for_rliable``
reads the metric names of ``absolute_metrics`` at *every* step, so every step must carry the
same metric keys. The trainers do not log EMV passing time or vehicle delay, so the evaluation
(``marl_eval.json``: one step = the evaluation of the best checkpoint, ``absolute_metrics`` =
the same episodes) and the training curve (``marl_eval_training.json``: steps = equal chunks of
training episodes; metrics ``return``, ``collision_rate``, ``clear_time``; ``absolute_metrics``
= the evaluation of those metrics) are two files, each consistent on its own. Env name
``dqjl``; tasks ``<suite>_rho<r>``; metrics ``return``, ``emv_passing_time``, ``clear_time``,
``collision_rate``, ``vehicle_delay``, ``emv_reduction_vs_siren`` (per-episode percent);
NaN values (clear time of a collided episode) are dropped from the lists.
"""

from __future__ import annotations

import csv
import inspect
import io
import json
import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from glob import glob
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl import runs as run_files
from dqjl_marl.config import ConfigError
from dqjl_marl.core import mean_ci, paired_reduction
from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.runs import write_atomic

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
def _atomic_write(path: Path, text: str) -> None:
    write_atomic(path, text)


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
        return "variant" in self.config and "learner" not in self.config


def run_label(config: dict[str, Any]) -> str:
    """``<recipe>/<learner or variant>[-global][-key=value]`` of a run's config (``learner`` wins
    over ``variant``; runs with the same label are seeds of one learner)."""
    name = config.get("learner") or config.get("variant")
    if not name:
        raise ConfigError("config.yaml has neither 'learner' nor 'variant'; valid: a dqjl run")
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

    ``train.plots.running_mean`` is the NaN-free version; clear time is NaN for collided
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


def _t975(df: np.ndarray) -> np.ndarray:
    from dqjl_marl.core import metrics as _m

    return np.array([_m._t975(int(d)) for d in np.ravel(df)]).reshape(np.shape(df))


def curve_band(curves: Sequence[tuple[np.ndarray, np.ndarray]], points: int = 200
               ) -> dict[str, np.ndarray] | None:
    """Mean over seeds and 95% t CI half-width of curves ``(x, y)`` interpolated on a common
    grid from the largest first x to the smallest last x (the range every seed covers)."""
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
    n = np.isfinite(y).sum(0)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: NaN is the answer
        mean = np.nanmean(y, 0)
        sd = np.nanstd(y, 0, ddof=1) if y.shape[0] > 1 else np.full(points, np.nan)
        ci = np.where(n > 1, _t975(np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1)),
                      np.nan)
    return {"x": grid, "mean": mean, "ci": ci, "n": n}


def learning_curves(groups: dict[str, list[Run]], window: int = 100, points: int = 200
                    ) -> dict[str, dict[str, dict[str, dict[str, np.ndarray] | None]]]:
    """``{axis: {label: {metric: band}}}`` for axis ``env_steps`` and ``wall_s``."""
    from dqjl_marl.train.plots import running_mean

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


# Evaluation ---------------------------------------------------------------------------------
def _rho_tag(rho: float) -> str:
    return f"rho{float(rho)!r}"


def task_name(suite: str, rho: float) -> str:
    """marl-eval task of a suite at a rho: ``heldout_rho0.25``, ``heldout_rho1.0``."""
    return f"{Path(suite).stem}_{_rho_tag(rho)}"


def supports_overrides(evaluate_fn: Callable[..., Any]) -> bool:
    """Whether ``evaluate_fn`` takes ``overrides=`` (scenario parameter overrides such as rho)."""
    try:
        return "overrides" in inspect.signature(evaluate_fn).parameters
    except (TypeError, ValueError):
        return False


def parse_rhos(text: str | Sequence[float]) -> list[float]:
    """``"0.25,0.5,1"`` -> ``[0.25, 0.5, 1.0]`` (each in (0, 1])."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out = []
    for it in items:
        if isinstance(it, str) and not it.strip():
            continue
        try:
            r = float(it)
        except ValueError:
            raise ValueError(f"--rho {text!r}: {it!r} is not a number; valid: e.g. "
                             "0.25,0.5,0.75,1.0") from None
        if not 0.0 < r <= 1.0:
            raise ValueError(f"--rho {text!r}: {r} is out of range; valid: 0 < rho <= 1")
        out.append(r)
    if not out:
        raise ValueError(f"--rho {text!r} is empty; valid: e.g. 0.25,0.5,0.75,1.0")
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


def evaluate_all(
    runs: Sequence[Run],
    suites: Sequence[str],
    rhos: Sequence[float],
    out: Path,
    episodes: int | None = 200,
    workers: int = 1,
    evaluate_fn: Callable[..., Any] | None = None,
    progress: bool = False,
) -> list[EvalRecord]:
    """Evaluate the references and every run (best checkpoint) on the first ``episodes``
    scenarios of each suite at each rho, into ``out/evals/<policy>__<suite>__rho<r>/``
    (resumable: ``evaluate`` skips finished shards). ``evaluate_fn`` replaces
    :func:`dqjl_marl.experiments.evaluate.evaluate` (tests)."""
    from dqjl_marl.experiments.evaluate import evaluate
    from dqjl_marl.suites import load_suite

    fn = evaluate_fn or evaluate
    can_override = supports_overrides(fn)
    records: list[EvalRecord] = []
    for suite in suites:
        n_suite = len(load_suite(suite))
        if episodes is not None and episodes < 1:
            raise ValueError(f"--episodes {episodes} is invalid; valid: >= 1")
        n = n_suite if episodes is None else min(episodes, n_suite)
        indices = list(range(n))
        sname = Path(suite).stem
        for rho in rhos:
            kw: dict[str, Any] = {}
            if float(rho) != 1.0:
                if not can_override:
                    raise ConfigError(
                        f"rho = {rho}: this version's evaluate() takes no overrides=; valid "
                        "rho here: 1.0")
                kw["overrides"] = {"rho": float(rho)}
            siren_dir = out / "evals" / f"siren__{sname}__{_rho_tag(rho)}"
            jobs: list[tuple[str, str, str, int | None, Path]] = [
                ("siren", "siren", "siren", None, siren_dir),
                ("none", "none", "none", None, out / "evals" / f"none__{sname}__{_rho_tag(rho)}"),
            ]
            jobs += [(str(r.path), r.name, r.label, r.seed,
                      out / "evals" / f"{r.name}__{sname}__{_rho_tag(rho)}") for r in runs]
            siren_idx: dict[int, float] = {}
            for spec, name, label, seed, folder in jobs:
                res = fn(spec, suite, out=folder, workers=workers, indices=indices,
                         progress=progress, baseline=None if name == "siren" else siren_dir,
                         **kw)
                rows = list(res.rows)
                if name == "siren":
                    siren_idx = {r["index"]: r["emv_passing_time"] for r in rows}
                records.append(EvalRecord(name, label, seed, sname, float(rho), Path(folder),
                                          rows, res.summary["overall"], siren_idx))
    return records


def _episode_values(rec: EvalRecord, key: str) -> np.ndarray:
    """Per-episode values of a metric (``emv_reduction_vs_siren`` in percent per episode)."""
    if key == "emv_reduction_vs_siren":
        return np.array([
            100.0 * (rec.siren_by_index[r["index"]] - r["emv_passing_time"])
            / rec.siren_by_index[r["index"]]
            if rec.siren_by_index.get(r["index"]) else math.nan for r in rec.rows], dtype=float)
    return np.array([math.nan if r[key] is None else float(r[key]) for r in rec.rows],
                    dtype=float)


def _run_mean(rec: EvalRecord, key: str) -> float:
    st = rec.overall.get(key)
    if st is not None and st.get("mean") is not None:
        return float(st["mean"])
    return mean_ci(_episode_values(rec, key))[0]


def final_table(records: Sequence[EvalRecord]) -> list[dict[str, Any]]:
    """One row per (label, suite, rho): per metric the mean over seeds of each run's mean, the
    95% CI across seeds, and the pooled per-scenario mean and CI (all seeds' episodes; the
    reduction pooled as a paired reduction against siren)."""
    keys: dict[tuple[str, str, float], list[EvalRecord]] = {}
    for rec in records:
        keys.setdefault((rec.label, rec.suite, rec.rho), []).append(rec)
    rows = []
    for (label, suite, rho), recs in keys.items():
        row: dict[str, Any] = {"learner": label, "suite": suite, "rho": rho,
                               "seeds": len(recs) if recs[0].seed is not None else 0,
                               "episodes": sum(len(r.rows) for r in recs)}
        for key, name, _, _ in EVAL_METRICS:
            means = [_run_mean(r, key) for r in recs]
            m, ci, _ = mean_ci(np.asarray(means, dtype=float))
            if key == "emv_reduction_vs_siren":
                base = np.concatenate([[rec.siren_by_index.get(e["index"], math.nan)
                                        for e in rec.rows] for rec in recs]).astype(float)
                cand = np.concatenate([_episode_values(rec, "emv_passing_time")
                                       for rec in recs])
                pm, pci, _ = paired_reduction(base, cand)
            else:
                pm, pci, _ = mean_ci(np.concatenate([_episode_values(r, key) for r in recs]))
            row[name] = {"mean": m, "ci_seeds": ci, "pooled_mean": pm, "ci_pooled": pci,
                         "per_seed": means}
        rows.append(row)
    return rows


def _fmt(m: float, ci: float, d: int, scale: float = 1.0) -> str:
    return format_mean_ci(m, ci, d, scale, missing="n/a")


TABLE_COLUMNS = (("emv_passing_time", 2, 1.0), ("clear_time", 2, 1.0),
                 ("collision_rate", 1, 100.0), ("vehicle_delay", 2, 1.0), ("return", 0, 1.0),
                 ("emv_reduction_vs_siren", 1, 1.0))


def table_markdown(rows: Sequence[dict[str, Any]]) -> str:
    head = ("| learner | suite | rho | seeds | EMV passing time [s] | clear time [s] | "
            "collision rate [%] | vehicle delay [s] | return | reduction vs siren [%] |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        cells = []
        for name, d, scale in TABLE_COLUMNS:
            s = r[name]
            if r["seeds"] > 1:
                txt = _fmt(s["mean"], s["ci_seeds"], d, scale)
                if math.isfinite(s["ci_pooled"] if s["ci_pooled"] is not None else math.nan):
                    txt += f" ({s['ci_pooled'] * scale:.{d}f})"
            else:
                txt = _fmt(s["pooled_mean"], s["ci_pooled"], d, scale)
            cells.append(txt)
        seeds = str(r["seeds"]) if r["seeds"] else "rule"
        lines.append(f"| {r['learner']} | {r['suite']} | {r['rho']:g} | {seeds} | "
                     + " | ".join(cells) + " |")
    note = ("Learners with several seeds: mean over seeds of each seed's mean ± 95% CI across "
            "seeds (Student t), then in brackets the 95% CI over all seeds' scenarios pooled; "
            "one seed and the rules (siren, none): mean ± 95% CI over scenarios. Reduction vs "
            "siren: percent reduction of the mean EMV passing time against siren on the same "
            "scenarios (pooled: paired, delta-method CI). Clear time over the episodes without "
            "a collision.")
    return "\n".join([*lines, "", note])


def table_csv(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["learner", "suite", "rho", "seeds", "episodes"]
    for name, _, _ in TABLE_COLUMNS:
        head += [f"{name}_mean", f"{name}_ci_seeds", f"{name}_pooled_mean", f"{name}_ci_pooled"]
    w.writerow(head)
    for r in rows:
        rec = [r["learner"], r["suite"], r["rho"], r["seeds"], r["episodes"]]
        for name, _, _ in TABLE_COLUMNS:
            s = r[name]
            rec += [s["mean"], s["ci_seeds"], s["pooled_mean"], s["ci_pooled"]]
        w.writerow(["" if isinstance(v, float) and not math.isfinite(v) else v for v in rec])
    return buf.getvalue()


# marl-eval JSON -----------------------------------------------------------------------------
def _list(values: np.ndarray) -> list[float]:
    return [float(v) for v in values if math.isfinite(v)]


def _absolute(rec: EvalRecord, metrics: Sequence[str] | None = None) -> dict[str, list[float]]:
    out = {}
    for key, name, _, _ in EVAL_METRICS:
        if metrics is None or name in metrics:
            out[name] = _list(_episode_values(rec, key))
    return out


def marl_eval_data(records: Sequence[EvalRecord], runs: Sequence[Run]) -> dict[str, Any]:
    """marl-eval raw data of the learners' final evaluations (see the module docstring)."""
    by_name = {r.name: r for r in runs}
    data: dict[str, Any] = {ENV_NAME: {}}
    for rec in records:
        if rec.seed is None:
            continue
        run = by_name[rec.policy]
        task = data[ENV_NAME].setdefault(task_name(rec.suite, rec.rho), {})
        metrics = _absolute(rec)
        step = {"step_count": int(run.summary.get("env_steps") or run.episodes["env_step"][-1]),
                "elapsed_time": float(run.summary.get("wall_s") or run.episodes["wall_s"][-1]),
                **metrics}
        task.setdefault(rec.label, {})[f"seed_{rec.seed}"] = {
            "step_0": step, "absolute_metrics": dict(metrics)}
    return data


def marl_eval_training_data(records: Sequence[EvalRecord], runs: Sequence[Run],
                            steps: int = 20) -> dict[str, Any]:
    """marl-eval raw data whose steps are equal chunks of training episodes (the same number
    of chunks for every run: ``min(steps, fewest episodes)``), ``absolute_metrics`` the final
    evaluation of the same metrics (:data:`TRAINING_JSON_METRICS`)."""
    by_name = {r.name: r for r in runs}
    learned = [r for r in records if r.seed is not None]
    if not learned:
        return {ENV_NAME: {}}
    k = max(1, min(steps, *(by_name[r.policy].episodes["return"].size for r in learned)))
    data: dict[str, Any] = {ENV_NAME: {}}
    for rec in learned:
        ep = by_name[rec.policy].episodes
        entry: dict[str, Any] = {}
        for i, chunk in enumerate(np.array_split(np.arange(ep["return"].size), k)):
            last = chunk[-1]
            entry[f"step_{i}"] = {
                "step_count": int(ep["env_step"][last]),
                "elapsed_time": float(ep["wall_s"][last]) if math.isfinite(ep["wall_s"][last])
                else 0.0,
                "return": _list(ep["return"][chunk]),
                "collision_rate": _list(ep["collided"][chunk]),
                "clear_time": _list(ep["clear_time"][chunk]),
            }
        entry["absolute_metrics"] = _absolute(rec, TRAINING_JSON_METRICS)
        task = data[ENV_NAME].setdefault(task_name(rec.suite, rec.rho), {})
        task.setdefault(rec.label, {})[f"seed_{rec.seed}"] = entry
    return data


def reference_scores(records: Sequence[EvalRecord]) -> dict[str, Any]:
    """``{task: {rule: {metric: mean}}}`` of the reference rules."""
    out: dict[str, Any] = {}
    for rec in records:
        if rec.seed is None:
            out.setdefault(task_name(rec.suite, rec.rho), {})[rec.policy] = {
                name: _finite(mean_ci(_episode_values(rec, key))[0])
                for key, name, _, _ in EVAL_METRICS}
    return out


def check_marl_eval(data: dict[str, Any]) -> list[str]:
    """Problems that would break marl-eval's ``data_process_pipeline`` /
    ``create_matrices_for_rliable`` (empty list: none): the same run keys per algorithm and
    the same step keys and metric keys in every run and step, ``absolute_metrics`` last."""
    problems: list[str] = []
    for env, tasks in data.items():
        ref_runs = ref_steps = ref_metrics = None
        for task, algos in tasks.items():
            for algo, runs in algos.items():
                keys = sorted(runs)
                if ref_runs is None:
                    ref_runs = keys
                elif keys != ref_runs:
                    problems.append(f"{env}/{task}/{algo}: runs {keys} differ from {ref_runs}")
                for run, steps in runs.items():
                    skeys = list(steps)
                    if not skeys or skeys[-1] != "absolute_metrics":
                        problems.append(f"{env}/{task}/{algo}/{run}: absolute_metrics not last")
                    if ref_steps is None:
                        ref_steps = skeys
                    elif skeys != ref_steps:
                        problems.append(f"{env}/{task}/{algo}/{run}: steps differ")
                    mets = set(steps.get("absolute_metrics", {}))
                    if ref_metrics is None:
                        ref_metrics = mets
                    for s, vals in steps.items():
                        have = set(vals) - {"step_count", "elapsed_time"}
                        if have != ref_metrics:
                            problems.append(f"{env}/{task}/{algo}/{run}/{s}: metrics {sorted(have)}"
                                            f" differ from {sorted(ref_metrics)}")
                        if s != "absolute_metrics" and "step_count" not in vals:
                            problems.append(f"{env}/{task}/{algo}/{run}/{s}: no step_count")
    return problems


# rliable-style statistics -------------------------------------------------------------------
# Hand-written with numpy: rliable (and marl-eval on top of it) pulls arch, scipy, seaborn,
# pandas and absl (`pip download --no-deps rliable==1.2.0`: Requires-Dist arch, scipy, absl-py,
# seaborn, pandas; id-marl-eval 0.0.4 additionally pins pandas==1.4.4 and needs neptune and
# colorcet), none of which this project otherwise needs. The definitions follow rliable
# (Agarwal et al., 2021): IQM = scipy.stats.trim_mean(scores, 0.25) over all runs x tasks;
# stratified bootstrap = resample runs with replacement independently within each task;
# percentile CIs; performance profile = fraction of (run, task) scores above tau.
def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of all entries: drop ``floor(0.25 n)`` from each end of the sorted
    values (``scipy.stats.trim_mean(..., 0.25, axis=None)``) and average the rest."""
    a = np.sort(np.asarray(scores, dtype=float).ravel())
    n = a.size
    if n == 0:
        return math.nan
    cut = int(0.25 * n)
    return float(a[cut:n - cut].mean())


def stratified_bootstrap(scores: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``(reps, runs, tasks)`` resamples: within each task (column), runs drawn with
    replacement."""
    runs, tasks = scores.shape
    idx = rng.integers(0, runs, size=(reps, runs, tasks))
    return np.take_along_axis(np.broadcast_to(scores, (reps, runs, tasks)), idx, axis=1)


def interval_estimate(scores: np.ndarray, func: Callable[[np.ndarray], Any], reps: int = 2000,
                      seed: int = 0, size: float = 0.95) -> tuple[Any, np.ndarray]:
    """Point estimate and percentile CI ``(2, ...)`` of ``func`` under stratified bootstrap."""
    rng = np.random.default_rng(seed)
    point = np.asarray(func(scores))
    boots = np.stack([np.asarray(func(s)) for s in stratified_bootstrap(scores, reps, rng)])
    lo, hi = np.percentile(boots, [100 * (1 - size) / 2, 100 * (1 + size) / 2], axis=0)
    return point, np.stack([lo, hi])


def performance_profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """Fraction of all (run, task) normalised scores strictly above each tau."""
    s = np.asarray(scores, dtype=float).ravel()
    return (s[None, :] > np.asarray(taus, dtype=float)[:, None]).mean(1)


def score_matrices(data: dict[str, Any], metric: str, refs: dict[str, Any] | None = None
                   ) -> tuple[dict[str, np.ndarray], list[str]]:
    """``{algorithm: (runs, tasks)}`` normalised scores of ``metric`` from marl-eval data.

    Per-run score = mean of the run's ``absolute_metrics`` list. Normalisation per task:
    min-max over every algorithm's per-run scores and the reference rules' scores (``refs``,
    e.g. siren and none), oriented so that 1 = the best and 0 = the worst score observed on
    the task (lower-is-better metrics flipped). A task where all scores are equal gives 1.
    Algorithms missing a task or with fewer runs than others are padded with NaN rows."""
    tasks = sorted({t for env in data.values() for t in env})
    algos: list[str] = []
    for env in data.values():
        for t in env.values():
            for a in t:
                if a not in algos:
                    algos.append(a)
    raw: dict[str, list[list[float]]] = {a: [] for a in algos}
    for a in algos:
        cols = []
        for t in tasks:
            runs = next((env[t][a] for env in data.values() if t in env and a in env[t]), {})
            cols.append([float(np.mean(v["absolute_metrics"][metric]))
                         if v["absolute_metrics"].get(metric) else math.nan
                         for _, v in sorted(runs.items())])
        n = max((len(c) for c in cols), default=0)
        raw[a] = [c + [math.nan] * (n - len(c)) for c in cols]
    higher = HIGHER_IS_BETTER.get(metric, True)
    out = {a: np.asarray(raw[a], dtype=float).T for a in algos}  # (runs, tasks)
    for j, t in enumerate(tasks):
        vals = [out[a][:, j] for a in algos]
        if refs and t in refs:
            vals.append(np.array([v.get(metric) if v.get(metric) is not None else math.nan
                                  for v in refs[t].values()], dtype=float))
        allv = np.concatenate(vals) if vals else np.array([])
        allv = allv[np.isfinite(allv)]
        if not allv.size:
            continue
        lo, hi = float(allv.min()), float(allv.max())
        for a in algos:
            col = out[a][:, j]
            norm = np.ones_like(col) if hi == lo else (col - lo) / (hi - lo)
            out[a][:, j] = norm if higher else 1.0 - norm
            out[a][~np.isfinite(col), j] = math.nan
    return out, tasks


def aggregates(data: dict[str, Any], refs: dict[str, Any], metrics: Sequence[str],
               reps: int = 2000, taus: np.ndarray | None = None) -> dict[str, Any]:
    """IQM with 95% stratified-bootstrap CIs and performance profiles per metric/algorithm."""
    taus = np.linspace(0.0, 1.0, 51) if taus is None else np.asarray(taus)
    out: dict[str, Any] = {"taus": taus.tolist(), "metrics": {}}
    for metric in metrics:
        mats, tasks = score_matrices(data, metric, refs)
        per_algo = {}
        for a, m in mats.items():
            m = m[np.isfinite(m).all(1)]  # runs with every task
            if not m.size:
                continue
            point, ci = interval_estimate(m, iqm, reps=reps)
            prof, pci = interval_estimate(m, lambda s: performance_profile(s, taus), reps=reps)
            per_algo[a] = {"iqm": float(point), "iqm_ci": ci.tolist(), "runs": int(m.shape[0]),
                           "profile": prof.tolist(), "profile_ci": pci.tolist()}
        out["metrics"][metric] = {"tasks": tasks, "algorithms": per_algo}
    return out


# The whole comparison -----------------------------------------------------------------------
@dataclass
class LearnersResult:
    out: Path
    table: str
    rows: list[dict[str, Any]]
    files: dict[str, Path]
    notes: list[str]


def compare_learners(
    patterns: Sequence[str | Path],
    out: Path,
    suites: Sequence[str] = ("heldout",),
    rhos: Sequence[float] = (1.0,),
    episodes: int | None = 200,
    workers: int = 1,
    evaluate: bool = True,
    window: int = 100,
    reps: int = 2000,
    evaluate_fn: Callable[..., Any] | None = None,
    progress: bool = False,
) -> LearnersResult:
    """Curves, evaluations, table, marl-eval JSON and aggregate figures (module docstring)."""
    from dqjl_marl.report import learner_plots as lp

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = load_runs(patterns)
    groups = group_runs(runs)
    notes: list[str] = []
    est = sorted(r.name for r in runs if r.wall_estimated)
    if est:
        notes.append(f"wall time estimated for {len(est)} run(s) without a wall_s column "
                     "(summary.json wall_s scaled by the env-step fraction): " + ", ".join(est))
    few = [f"{k} ({len(v)})" for k, v in groups.items() if len(v) < 3]
    if few:
        notes.append("fewer than 3 seeds: " + ", ".join(few))
    curves = learning_curves(groups, window=window)
    files: dict[str, Path] = {}
    files["learning_curves_steps"] = lp.learning_curves_figure(
        curves["env_steps"], "env steps", out / "learning_curves_steps.png", window,
        note="wall-time estimates do not affect this figure")
    files["learning_curves_wall"] = lp.learning_curves_figure(
        curves["wall_s"], "wall time [s]", out / "learning_curves_wall.png", window,
        note="wall time partly estimated (summary wall_s x env-step fraction)" if est else "")
    rows: list[dict[str, Any]] = []
    table = ""
    if evaluate:
        records = evaluate_all(runs, suites, rhos, out, episodes=episodes, workers=workers,
                               evaluate_fn=evaluate_fn, progress=progress)
        rows = final_table(records)
        order = {k: i for i, k in enumerate([*groups, *REFERENCES])}
        rows.sort(key=lambda r: (r["suite"], order.get(r["learner"], 99), r["rho"]))
        table = table_markdown(rows)
        _atomic_write(out / "table.md", table + "\n")
        _atomic_write(out / "table.csv", table_csv(rows))
        files["table"] = out / "table.md"
        for suite in dict.fromkeys(r["suite"] for r in rows):
            files[f"rho_{suite}"] = lp.rho_figure([r for r in rows if r["suite"] == suite],
                                                  out / f"rho_{suite}.png", title=suite)
        data = marl_eval_data(records, runs)
        train_data = marl_eval_training_data(records, runs)
        refs = reference_scores(records)
        for name, d in (("marl_eval", data), ("marl_eval_training", train_data)):
            problems = check_marl_eval(d)
            if problems:
                notes.append(f"{name}.json is not marl-eval consistent: " + "; ".join(problems[:5]))
            _atomic_write(out / f"{name}.json", json.dumps(d, default=_json_default))
            files[name] = out / f"{name}.json"
        _atomic_write(out / "marl_eval_refs.json", json.dumps(refs, indent=1))
        agg = aggregates(data, refs, ["return", "emv_passing_time", "collision_rate"], reps=reps)
        _atomic_write(out / "aggregates.json", json.dumps(agg, indent=1, default=_json_default))
        files["iqm"] = lp.iqm_figure(agg, out / "iqm.png")
        files["performance_profile"] = lp.profile_figure(agg, out / "performance_profile.png")
    _atomic_write(out / "summary.md", summary_markdown(runs, groups, suites, rhos, episodes,
                                                      table, files, notes, out))
    files["summary"] = out / "summary.md"
    return LearnersResult(out, table, rows, files, notes)


def summary_markdown(runs, groups, suites, rhos, episodes, table, files, notes, out) -> str:
    lines = ["# Learner comparison", "",
             f"{len(runs)} run(s), {len(groups)} learner(s): "
             + ", ".join(f"`{k}` ({len(v)} seed{'s' if len(v) > 1 else ''})"
                         for k, v in groups.items()), ""]
    if table:
        lines += [f"Evaluation: suites {', '.join(suites)}, first {episodes} scenarios each, "
                  f"rho in {', '.join(f'{r:g}' for r in rhos)}; best checkpoint of each run; "
                  "siren and none on the same scenarios. Folders: `evals/`.", "", table, ""]
    lines += ["## Figures", ""]
    for key, p in files.items():
        if p.suffix == ".png":
            lines.append(f"- [{key}]({Path(p).relative_to(out)})")
    if "marl_eval" in files:
        lines += ["", "## marl-eval data", "",
                  "`marl_eval.json` (final evaluation, all metrics) and `marl_eval_training.json` "
                  "(training episodes in chunks as the steps; return, collision_rate, "
                  "clear_time) follow marl-eval's raw-data format: env `dqjl`, tasks "
                  "`<suite>_rho<r>`, runs `seed_<s>`. IQM and performance profiles "
                  "(`aggregates.json`, `iqm.png`, `performance_profile.png`) use scores "
                  "min-max normalised per task over all learners' runs and the rules siren and "
                  "none (1 = best, lower-is-better metrics flipped), 95% stratified-bootstrap "
                  "percentile CIs."]
    if notes:
        lines += ["", "## Notes", "", *[f"- {n}" for n in notes]]
    return "\n".join(lines) + "\n"
