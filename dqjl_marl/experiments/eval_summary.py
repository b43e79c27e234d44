"""An evaluation's summaries: the statistics of its rows overall and per cell
(``summary.json``, one :func:`dqjl_marl.runs.stat_record` per metric and the paired reduction
against siren under :data:`dqjl_marl.runs.REDUCTION_KEY`), its Markdown table rows
(``summary.md``, shared by ``dqjl compare``) and ``cells.csv`` (split from
:mod:`dqjl_marl.experiments.evaluate`, which re-exports every name)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.experiments.eval_store import _format
from dqjl_marl.runs import REDUCTION_KEY, reduction_record, stat_record, write_atomic
from dqjl_marl.suites import Suite

SUMMARY_METRICS = (
    "emv_passing_time",
    "clear_time",
    "collided",
    "vehicle_delay",
    "return",
    "n_instructed",
)


def _stats(rows: list[dict[str, Any]], base: dict[int, float] | None) -> dict[str, Any]:
    out: dict[str, Any] = {"n": len(rows)}
    for m in SUMMARY_METRICS:
        out[m] = stat_record(np.array([np.nan if r[m] is None else float(r[m]) for r in rows]))
    if base is not None:
        pairs = [(base.get(r["index"]), r["emv_passing_time"]) for r in rows]
        pairs = [(b, c) for b, c in pairs if b is not None]
        b = np.array([p[0] for p in pairs], dtype=float)
        c = np.array([p[1] for p in pairs], dtype=float)
        out[REDUCTION_KEY] = reduction_record(b, c)
    return out


def summarize(rows, suite: Suite, base, meta) -> dict[str, Any]:
    """Overall and per-cell statistics of evaluated rows."""
    cells = suite.cells()
    per_cell = []
    for c, cell in enumerate(cells):
        sub = [r for r in rows if r["cell"] == c]
        if sub:
            per_cell.append({
                "cell": c, "n_vehicles": cell["n"], "spacing": cell["spacing"],
                "v_b": cell["v_b"], **_stats(sub, base),
            })
    return {"meta": meta, "overall": _stats(rows, base), "cells": per_cell}


def _fmt(s: dict[str, float], digits: int = 2, scale: float = 1.0) -> str:
    return format_mean_ci(s["mean"], s["ci"], digits, scale)


TABLE_HEADER = (
    "| policy | n | EMV passing time [s] | EMV passes [%] | reduction vs siren [%] |"
    " clear time [s] | collision rate [%] | vehicle delay [s] | return |"
)
TABLE_SEPARATOR = "|" + "---|" * 9


def passes_pct(st: dict[str, Any]) -> str:
    """Share of the episodes in which the EMV gets through. The passing time is NaN where it
    never does (a stopped lane-0 vehicle that finds no gap blocks it for good: docs/model.md
    §15), and its mean covers the other episodes only, so a table shows both."""
    n = st["n"]
    return f"{100.0 * st['emv_passing_time']['n'] / n:.1f}" if n else "-"


def table_row(label: str, st: dict[str, Any]) -> str:
    red = st.get(REDUCTION_KEY)
    return (
        f"| {label} | {st['n']} | {_fmt(st['emv_passing_time'])} | {passes_pct(st)} | "
        f"{_fmt(red, 1) if red else '-'} | {_fmt(st['clear_time'])} | "
        f"{_fmt(st['collided'], 1, 100.0)} | {_fmt(st['vehicle_delay'])} | "
        f"{_fmt(st['return'], 0)} |"
    )


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    meta = summary["meta"]
    write_atomic(out / "summary.json", json.dumps(summary, indent=2, default=float), fsync=True)
    lines = [
        f"# {meta['policy']} on {meta['suite']} ({meta['preset']}"
        + "".join(f", {k}={v}" for k, v in (meta.get("overrides") or {}).items()) + ")",
        "",
        "Means with 95% confidence half-widths over scenarios.",
        "",
        TABLE_HEADER,
        TABLE_SEPARATOR,
        table_row("overall", summary["overall"]),
        "",
        "## Per cell",
        "",
        TABLE_HEADER.replace("| policy |", "| cell (spacing m/veh, v_b m/s) |"),
        TABLE_SEPARATOR,
    ]
    for c in summary["cells"]:
        name = f"{c['cell']} ({c['spacing']}, {c['v_b']})" if c["v_b"] is not None else "all"
        lines.append(table_row(name, c))
    write_atomic(out / "summary.md", "\n".join(lines) + "\n", fsync=True)
    write_atomic(out / "cells.csv", cells_csv(summary), fsync=True)


OVERALL_CELL = {"cell": "overall", "n_vehicles": None, "spacing": None, "v_b": None}


def cell_rows_csv(groups: Iterable[tuple[str, Iterable[dict[str, Any]]]]) -> str:
    """CSV of per-cell statistics: one row per ``(policy label, cell entry)`` in ``groups``,
    with the mean and CI of every summary metric (shared by evaluate and compare)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    keys = [*SUMMARY_METRICS, REDUCTION_KEY]
    head = ["policy", "cell", "n_vehicles", "spacing", "v_b", "n"]
    for k in keys:
        head += [f"{k}_mean", f"{k}_ci"]
    w.writerow(head)
    for lab, entries in groups:
        for c in entries:
            rec = [lab, c["cell"], c["n_vehicles"], c["spacing"], c["v_b"], c["n"]]
            for k in keys:
                s = c.get(k)
                rec += [s["mean"], s["ci"]] if s else ["", ""]
            w.writerow([_format(v) for v in rec])
    return buf.getvalue()


def cells_csv(summary: dict[str, Any], label: str | None = None) -> str:
    lab = label or summary["meta"]["policy"]
    return cell_rows_csv([(lab, [*summary["cells"], {**OVERALL_CELL, **summary["overall"]}])])
