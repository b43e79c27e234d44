"""Compare several evaluation folders of the same suite: one table and one figure set.

All folders must hold evaluations of the same suite under the same preset (``meta.json``);
anything else is refused with a clear error. Statistics are computed on the scenarios that every
folder has finished (paired comparison); the EMV passing time reduction is against the ``siren``
folder among them if there is one (paired on the same scenarios), else against the siren rerun
stored in each folder's own summary.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dqjl_marl.config import ConfigError
from dqjl_marl.experiments.eval_store import read_episodes
from dqjl_marl.experiments.eval_summary import (
    OVERALL_CELL,
    TABLE_HEADER,
    TABLE_SEPARATOR,
    _stats,
    cell_rows_csv,
    table_row,
)
from dqjl_marl.runs import write_atomic
from dqjl_marl.suites import load_suite


def load_evaluation(path: str | Path) -> dict[str, Any]:
    """``meta``, ``rows`` (by index) and ``summary`` of an evaluation folder."""
    path = Path(path)
    meta_p = path / "meta.json"
    if not meta_p.is_file():
        raise ConfigError(f"{path} is not an evaluation folder (no meta.json); run dqjl evaluate")
    meta = json.loads(meta_p.read_text())
    rows = {r["index"]: r for r in read_episodes(path / "episodes.csv")}
    summ_p = path / "summary.json"
    summary = json.loads(summ_p.read_text()) if summ_p.is_file() else None
    return {"path": path, "meta": meta, "rows": rows, "summary": summary}


def compare(
    run_dirs: list[str | Path],
    out: str | Path,
    figures: bool = True,
    time_space_index: int | None = None,
) -> dict[str, Any]:
    """Write ``compare.md``, ``compare.csv``, ``cells.csv`` and the figures into ``out``."""
    if len(run_dirs) < 1:
        raise ConfigError("compare needs at least one evaluation folder (--runs DIR ...)")
    runs = [load_evaluation(p) for p in run_dirs]
    keys = {
        (r["meta"]["suite"], r["meta"]["preset"], json.dumps(r["meta"].get("overrides")))
        for r in runs
    }
    if len(keys) > 1:
        listing = ", ".join(
            f"{r['path']} ({r['meta']['suite']}, preset {r['meta']['preset']}, overrides"
            f" {r['meta'].get('overrides')})"
            for r in runs
        )
        raise ConfigError(
            f"cannot compare evaluations of different suites/presets/overrides: {listing};"
            " compare needs folders of one suite, preset and scenario overrides"
        )
    suite_name = runs[0]["meta"]["suite"]
    suite = load_suite(runs[0]["meta"].get("suite_ref", suite_name))
    labels = []
    for r in runs:
        lab = r["meta"]["policy"]
        while lab in labels:
            lab += "'"
        labels.append(lab)
    common = sorted(set.intersection(*(set(r["rows"]) for r in runs)))
    if not common:
        raise ConfigError("the evaluation folders have no finished scenario in common")
    siren = next((r for r in runs if r["meta"]["policy"] == "siren"), None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = suite.cells()
    result: dict[str, Any] = {"suite": suite_name, "preset": runs[0]["meta"]["preset"],
                              "n_common": len(common), "policies": {}}
    for lab, r in zip(labels, runs, strict=True):
        rows = [r["rows"][i] for i in common]
        if siren is not None:
            base = {i: siren["rows"][i]["emv_passing_time"] for i in common}
        else:
            base = None
        st = _stats(rows, base)
        if base is None and r["summary"]:
            red = r["summary"]["overall"].get("emv_reduction_vs_siren")
            if red and len(common) == len(r["rows"]):
                st["emv_reduction_vs_siren"] = red
        per_cell = []
        for c, cell in enumerate(cells):
            sub = [x for x in rows if x["cell"] == c]
            if sub:
                per_cell.append({"cell": c, "n_vehicles": cell["n"], "spacing": cell["spacing"],
                                 "v_b": cell["v_b"], **_stats(sub, base)})
        result["policies"][lab] = {"overall": st, "cells": per_cell, "path": str(r["path"])}

    lines = [
        f"# Comparison on {suite_name} (preset {result['preset']})",
        "",
        f"{len(common)} scenarios finished by every policy; means with 95% CI half-widths.",
        "",
        TABLE_HEADER,
        TABLE_SEPARATOR,
    ]
    lines += [table_row(lab, result["policies"][lab]["overall"]) for lab in labels]
    write_atomic(out / "compare.md", "\n".join(lines) + "\n", fsync=True)
    write_atomic(out / "compare.csv", _table_csv(result, labels, overall=True), fsync=True)
    write_atomic(out / "cells.csv", _table_csv(result, labels, overall=False), fsync=True)
    write_atomic(out / "compare.json", json.dumps(result, indent=2, default=float), fsync=True)
    if figures:
        _figures(result, labels, runs, common, suite, out, time_space_index)
    return result


def _table_csv(result, labels, overall: bool) -> str:
    pols = result["policies"]
    return cell_rows_csv(
        (lab, [{**OVERALL_CELL, **pols[lab]["overall"]}] if overall else pols[lab]["cells"])
        for lab in labels
    )


def _figures(result, labels, runs, common, suite, out: Path, ts_index: int | None) -> None:
    from dqjl_marl.report import plots

    cells = {lab: result["policies"][lab]["cells"] for lab in labels}
    if suite.is_grid:
        plots.heatmaps(cells, "emv_passing_time", out / "heatmap_emv_passing_time.png")
        if any(c.get("emv_reduction_vs_siren") for v in cells.values() for c in v):
            red = {k: v for k, v in cells.items() if k != "siren"}
            if red:
                plots.heatmaps(red, "emv_reduction_vs_siren", out / "heatmap_reduction.png",
                               center=0.0)
        plots.heatmaps(cells, "collided", out / "heatmap_collision.png", cmap="Reds")
    rows = {lab: [r["rows"][i] for i in common] for lab, r in zip(labels, runs, strict=True)}
    plots.distributions(rows, out / "passing_time_distribution.png")
    # Time-space diagrams: rerun one scenario (default: the first common one) under each policy.
    index = common[0] if ts_index is None else ts_index
    try:
        traj = time_space_runs(runs, labels, suite, index)
    except Exception as exc:  # a policy that cannot be rebuilt here (e.g. missing run folder)
        (out / "time_space_skipped.txt").write_text(f"time-space diagrams skipped: {exc}\n")
        return
    plots.time_space([(lab, t) for lab, t, _ in traj], traj[0][2], out / "time_space.png")


def time_space_runs(runs, labels, suite, index: int):
    """``(label, Trajectory.arrays(), params)`` of scenario ``index`` under each run's policy.

    A rule's episode is the one of the evaluation; a randomised policy (the planner, a shield)
    draws its own numbers per batch, so its rerun of one scenario can differ from the batch run.
    """
    from dqjl_marl.core import make_params
    from dqjl_marl.experiments.evaluate import build_policy
    from dqjl_marl.policies import rollout

    out = []
    for lab, r in zip(labels, runs, strict=True):
        meta = r["meta"]
        params = make_params(meta["preset"], **(meta.get("overrides") or {}))
        state = suite.build([index], params=params)
        policy = build_policy(meta["policy_spec"], meta.get("shield"))
        start = (index // meta["shard_size"]) * meta["shard_size"]
        _, _, traj = rollout(params, policy, state, seed=meta["seed"] + start, record=True)
        out.append((lab, traj.arrays(), params))
    return out


def overall_table(result: dict[str, Any]) -> str:
    """The overall comparison table (markdown)."""
    lines = [TABLE_HEADER, TABLE_SEPARATOR]
    lines += [table_row(k, v["overall"]) for k, v in result["policies"].items()]
    return "\n".join(lines)


__all__ = ["compare", "load_evaluation", "overall_table", "time_space_runs"]
