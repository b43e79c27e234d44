"""Variant comparison: train the four DQN variants over several seeds, plot and tabulate.

Layout of ``--out`` (e.g. ``runs/variants-paper``): one run folder per job,
``<scenario>__<variant>__s<seed>/`` (a normal ``dqjl train`` run folder), then
``comparison.png`` (running-mean learning curves, mean over seeds with a min-max band),
``table.md`` / ``table.csv`` and ``summary.json``. Completed runs are skipped and interrupted
ones resumed, so re-running the command finishes the job.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dqjl_marl import core, runs
from dqjl_marl.train.variants import VARIANTS

if TYPE_CHECKING:
    from dqjl_marl.experiments.executor import Executor


def job_config(recipe: str, variant: str, seed: int, episodes: int | None,
               extra: dict[str, Any]):
    from dqjl_marl.train.registry import load_config

    ov = {"seed": seed, "progress": False, **extra}
    if episodes is not None:
        ov["episodes"] = episodes
    return load_config(f"{recipe}_{variant}", ov)


def run_job(recipe: str, variant: str, seed: int, episodes: int | None, out: str,
            extra: dict[str, Any]) -> dict[str, Any]:
    """Train, resume or skip one run (:func:`dqjl_marl.train.registry.train_or_resume`);
    returns its summary. Runs in a worker process."""
    from dqjl_marl.train.registry import train_or_resume

    cfg = job_config(recipe, variant, seed, episodes, extra)
    params = runs.scenario_params(cfg.scenario, cfg.env_overrides)
    return train_or_resume(cfg, Path(out) / f"{params.name}__{variant}__s{seed}")


def run_comparison(
    recipe: str, seeds: list[int], out: Path, episodes: int | None = None, workers: int = 1,
    variants: list[str] | None = None, extra: dict[str, Any] | None = None,
    executor: Executor | str | None = None,
) -> dict[str, Any]:
    """Train every (variant, seed), then write the figure and tables; returns the table rows.

    ``executor`` runs the jobs: ``process`` (default: ``workers`` spawned processes, 1 = inline)
    or ``ray`` (one Ray task per run; ``out`` must be on a filesystem the workers share), or an
    :class:`~dqjl_marl.experiments.executor.Executor`. Each run is seeded by its own config, so
    the runs are the same whichever executor trains them.
    """
    from tqdm import tqdm

    from dqjl_marl.experiments.executor import make_executor

    variants = variants or list(VARIANTS)
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"unknown variant {v!r}; valid: {', '.join(VARIANTS)}")
    extra = dict(extra or {})
    out.mkdir(parents=True, exist_ok=True)
    for v in variants:  # fail early on a bad recipe / override
        job_config(recipe, v, seeds[0], episodes, extra)
    jobs = [(recipe, v, s, episodes, str(out), extra) for s in seeds for v in variants]
    bar = tqdm(total=len(jobs), desc=f"variants ({recipe})", unit="run")
    ex = make_executor(executor, workers=max(1, workers))
    try:
        for _ in ex.map(run_job, jobs):
            bar.update()
    finally:
        bar.close()
        if ex is not executor:
            ex.close()
    return summarize_comparison(out, recipe, variants, seeds)


def _ci(values: list[float]) -> tuple[float, float]:
    m, ci, _ = core.mean_ci(np.asarray(values, dtype=float))
    return m, ci


def _fmt(m: float, ci: float, d: int = 1) -> str:
    return core.format_mean_ci(m, ci, d, missing="n/a")


def summarize_comparison(out: Path, recipe: str, variants: list[str], seeds: list[int],
                         window: int = 100) -> dict[str, Any]:
    """Figure, Markdown/CSV table and summary.json from the finished run folders in ``out``."""
    from dqjl_marl.report.curves import running_mean, variant_curves

    variants = [v for v in VARIANTS if v in variants]  # figure/table order
    rows: list[dict[str, Any]] = []
    baselines: dict[str, dict[str, Any]] = {}
    bands: list[dict[str, Any]] = []
    for k, v in enumerate(variants):
        found = [r for r in runs.find_runs(out) if r.parent == out
                 and (ident := runs.run_identity(r))["algorithm"] == v and ident["seed"] in seeds]
        if not found:
            continue
        curves, evals, train_scores, walls = [], [], [], []
        for r in found:
            ep = runs.read_episodes(r / "metrics.csv")
            curves.append(running_mean(ep["return"], window))
            train_scores.append(float(np.mean(ep["return"][-100:])))
            s = runs.read_summary(r)
            walls.append(s["wall_s"])
            e = runs.read_eval(r)
            if e is not None:
                evals.append(e["policies"][e["model"]])
                for name, stats in e["policies"].items():
                    if name != e["model"]:
                        baselines.setdefault(name, stats)
        seeds_txt = f"{len(found)} seed" + ("s" if len(found) > 1 else "")
        bands.append({"color": f"C{k}", "label": f"{VARIANTS[v].label} ({seeds_txt})",
                      "curves": curves})
        row: dict[str, Any] = {"variant": v, "label": VARIANTS[v].label, "seeds": len(found),
                               "wall_s_mean": float(np.mean(walls))}
        row["train_last100"] = _ci(train_scores)
        for key in ("return", "clear_time", "emv_passing_time", "collided"):
            vals = [e[key]["mean"] for e in evals]
            if len(vals) == 1:  # one seed: the CI over the held-out scenarios
                row[f"eval_{key}"] = (evals[0][key]["mean"], evals[0][key]["ci"])
            else:
                row[f"eval_{key}"] = _ci(vals) if vals else (math.nan, math.nan)
        rows.append(row)
    variant_curves(bands, out / "comparison.png", recipe, window,
                   baselines["none"]["return"]["mean"] if "none" in baselines else None)

    head = ("| variant | seeds | final eval return | clear time [s] | EMV passing time [s] | "
            "collision rate | last-100 training score | wall [s] |")
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['label']} | {r['seeds']} | {_fmt(*r['eval_return'])} | "
            f"{_fmt(*r['eval_clear_time'], 2)} | {_fmt(*r['eval_emv_passing_time'], 2)} | "
            f"{_fmt(*r['eval_collided'], 3)} | {_fmt(*r['train_last100'])} | "
            f"{r['wall_s_mean']:.0f} |"
        )
    for name, st in baselines.items():
        lines.append(
            f"| {name} (rule) | - | {_fmt(st['return']['mean'], st['return']['ci'])} | "
            f"{_fmt(st['clear_time']['mean'], st['clear_time']['ci'], 2)} | "
            f"{_fmt(st['emv_passing_time']['mean'], st['emv_passing_time']['ci'], 2)} | "
            f"{_fmt(st['collided']['mean'], st['collided']['ci'], 3)} | - | - |"
        )
    note = ("Learned rows: mean over seeds ± 95% CI across seeds of each seed's mean on the "
            "held-out suite (with one seed: ± 95% CI over the scenarios); rule rows: mean ± 95% "
            "CI over scenarios. Training score: mean return of the last 100 training episodes.")
    table = "\n".join([*lines, "", note])
    runs.write_atomic(out / "table.md", table + "\n")
    keys = ["variant", "seeds", "eval_return", "eval_clear_time", "eval_emv_passing_time",
            "eval_collided", "train_last100", "wall_s_mean"]
    csv_lines = [",".join(keys)]
    for r in rows:
        csv_lines.append(",".join(f"{r[k][0]}" if isinstance(r[k], tuple) else str(r[k])
                                  for k in keys))
    runs.write_atomic(out / "table.csv", "\n".join(csv_lines) + "\n")
    summary = {"recipe": recipe, "seeds": seeds, "rows": rows, "baselines": baselines,
               "table": table}
    runs.write_atomic(out / "summary.json", json.dumps(summary, indent=2, default=float))
    return summary
