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

Learner labels are ``<recipe>/<algorithm>`` (e.g. ``paper/ddqn``, ``best/dqfd``); runs with
the same label are seeds of one learner.

Why every run is evaluated again rather than read from its ``eval.json``: the table, the pooled
CIs, the paired reduction and the marl-eval lists need the per-scenario rows (``eval.json`` has
only the aggregates), on the suites and rho values asked for here (a run's ``eval.json`` is on
its recipe's ``eval_suite`` and training model, which differ between learners), with ``siren``
and ``none`` on the very same scenarios. The evaluation folders under ``evals/`` are
``dqjl evaluate`` folders (the same code as ``dqjl evaluate``), so a rerun only reads them.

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.config import ConfigError
from dqjl_marl.core import mean_ci, paired_reduction
from dqjl_marl.core.metrics import format_mean_ci

# Every name of the two split-off modules stays importable from here.
from dqjl_marl.experiments.learner_runs import (  # noqa: F401
    CURVE_METRICS,
    ENV_NAME,
    EVAL_METRICS,
    HIGHER_IS_BETTER,
    REFERENCES,
    TRAINING_JSON_METRICS,
    EvalRecord,
    Run,
    _episode_values,
    _finite,
    _is_run_dir,
    _json_default,
    _rho_tag,
    curve_band,
    expand_runs,
    group_runs,
    learning_curves,
    load_run,
    load_runs,
    nan_running_mean,
    read_metrics,
    run_label,
    task_name,
)
from dqjl_marl.experiments.learner_stats import (  # noqa: F401
    _absolute,
    _list,
    aggregates,
    check_marl_eval,
    interval_estimate,
    iqm,
    marl_eval_data,
    marl_eval_training_data,
    performance_profile,
    reference_scores,
    score_matrices,
    stratified_bootstrap,
)
from dqjl_marl.runs import write_atomic


# Evaluation ---------------------------------------------------------------------------------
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
        write_atomic(out / "table.md", table + "\n")
        write_atomic(out / "table.csv", table_csv(rows))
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
            write_atomic(out / f"{name}.json", json.dumps(d, default=_json_default))
            files[name] = out / f"{name}.json"
        write_atomic(out / "marl_eval_refs.json", json.dumps(refs, indent=1))
        agg = aggregates(data, refs, ["return", "emv_passing_time", "collision_rate"], reps=reps)
        write_atomic(out / "aggregates.json", json.dumps(agg, indent=1, default=_json_default))
        files["iqm"] = lp.iqm_figure(agg, out / "iqm.png")
        files["performance_profile"] = lp.profile_figure(agg, out / "performance_profile.png")
    write_atomic(out / "summary.md", summary_markdown(runs, groups, suites, rhos, episodes,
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
