"""The learner comparison's outputs for other tools: InstaDeep marl-eval JSON and the
rliable-style statistics (IQM, stratified bootstrap, performance profiles), in numpy;
split from :mod:`dqjl_marl.experiments.learners`, which re-exports every name."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dqjl_marl.core import mean_ci
from dqjl_marl.experiments.learner_runs import (  # noqa: F401
    ENV_NAME,
    EVAL_METRICS,
    HIGHER_IS_BETTER,
    TRAINING_JSON_METRICS,
    EvalRecord,
    Run,
    _episode_values,
    _finite,
    _rho_tag,
    task_name,
)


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
