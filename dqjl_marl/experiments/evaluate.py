"""Evaluate any policy on a scenario suite: per-episode CSV, summaries with 95% CIs, resumable.

Layout of an evaluation folder ``OUT``::

    meta.json        policy spec, suite, preset, overrides, shield, shard size and, for a
                     trained run, the sha256 of its checkpoint (a rerun must match)
    .lock            held while a process writes here: a second one stops with an error
    episodes.csv     one row per finished scenario, appended shard by shard (whole rows)
    summary.json     per cell and overall: mean, 95% CI half-width, n of every metric,
                     and the paired EMV passing time reduction against ``siren``
    summary.md       the same as markdown tables
    cells.csv        the per-cell summary as CSV

Shards are fixed ranges of the suite's scenario indices (``shard_size``), each run in a worker
process (``spawn``-safe: workers receive only strings, integers and the
scenario overrides dict). After each finished shard
its rows are appended to ``episodes.csv`` in one write and flushed, so an interrupted evaluation
resumes with the shards still missing; a torn last line (a crash inside the write) is dropped on
resume. The policy of shard ``j`` is reset with ``seed + first index of the shard``, so results
do not depend on the number of workers or on resuming.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.config import ConfigError
from dqjl_marl.core import METRICS, make_params, mean_ci, paired_reduction
from dqjl_marl.core.metrics import format_mean_ci
from dqjl_marl.experiments.executor import Executor, ProcessExecutor, make_executor
from dqjl_marl.folder_lock import lock_folder
from dqjl_marl.runs import write_atomic
from dqjl_marl.suites import Suite, load_suite

ID_COLUMNS = ("index", "cell", "seed", "cell_n", "cell_spacing", "cell_v_b", "policy")
COLUMNS = (*ID_COLUMNS, *METRICS)
SUMMARY_METRICS = (
    "emv_passing_time",
    "clear_time",
    "collided",
    "vehicle_delay",
    "return",
    "n_instructed",
)
BOOL_METRICS = ("collided", "terminated", "truncated")


# Policies from specs ------------------------------------------------------------------------
def parse_policy_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``"planner:n_samples=4"`` -> ``("planner", {"n_samples": 4})``; see
    :func:`dqjl_marl.train.resolve.parse_policy_spec`."""
    from dqjl_marl.train.resolve import parse_policy_spec as parse

    return parse(spec)


def build_policy(spec: str, shield: str | None = None):
    """The :class:`~dqjl_marl.policies.Policy` of ``spec`` (a registry name with options, or a
    trained run directory), shielded when ``shield`` is given: the package's one resolver,
    :func:`dqjl_marl.train.resolve.resolve_policy`."""
    from dqjl_marl.train.resolve import resolve_policy

    return resolve_policy(spec, shield)


def checkpoint_path(spec: str) -> Path | None:
    """The checkpoint file a trained-run policy spec loads (``<run>/checkpoints/best.pt``), or
    ``None`` for a registry policy."""
    from dqjl_marl.policies import REGISTRY

    name, _ = parse_policy_spec(spec)
    if spec in REGISTRY or not Path(name).is_dir():
        return None
    return Path(name) / "checkpoints" / "best.pt"


def checkpoint_fingerprint(spec: str) -> str | None:
    """sha256 of the checkpoint a trained-run policy spec loads (``None`` for a registry
    policy): recorded in ``meta.json``, so a resumed evaluation refuses a changed model."""
    path = checkpoint_path(spec)
    if path is None or not path.is_file():
        return None
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def policy_label(spec: str, shield: str | None = None) -> str:
    name, _ = parse_policy_spec(spec)
    label = Path(name).name if Path(name).is_dir() else spec
    return f"{label}+shield({shield})" if shield else label


# One shard ----------------------------------------------------------------------------------
def run_shard(
    suite_ref: str,
    preset: str | None,
    spec: str,
    shield: str | None,
    indices: list[int],
    seed: int,
    overrides: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Evaluate the scenarios ``indices`` of a suite; one dict per episode (worker entry).

    ``overrides``: scenario parameters set on top of the preset (``{"rho": 0.5}``)."""
    from dqjl_marl.policies import rollout

    suite = load_suite(suite_ref)
    params = make_params(preset or suite.preset, **(overrides or {}))
    items = suite.items()
    state = suite.build(indices, params=params)
    policy = build_policy(spec, shield)
    _, metrics, _ = rollout(params, policy, state, seed=seed)
    label = policy_label(spec, shield)
    rows = []
    for j, i in enumerate(indices):
        it = items[i]
        row: dict[str, Any] = {
            "index": i,
            "cell": it["cell"],
            "seed": it["seed"],
            "cell_n": it["n"],
            "cell_spacing": it["spacing"],
            "cell_v_b": it["v_b"],
            "policy": label,
        }
        for m in METRICS:
            row[m] = metrics[m][j].item()
        rows.append(row)
    return rows


# Files --------------------------------------------------------------------------------------
def _atomic_write(path: Path, text: str) -> None:
    write_atomic(path, text, fsync=True, mkdir=False)


def _format(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return str(int(v))
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _rows_text(rows: list[dict[str, Any]], header: bool) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    if header:
        w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_format(r[c]) for c in COLUMNS])
    return buf.getvalue()


def read_episodes(path: str | Path) -> list[dict[str, Any]]:
    """The rows of an ``episodes.csv`` (numbers parsed; a torn or malformed line is dropped)."""
    path = Path(path)
    if not path.is_file():
        return []
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    if lines and lines[-1] != "":
        lines = lines[:-1]  # torn last line: no newline after it
    rows = []
    reader = csv.reader(lines)
    header = next(reader, None)
    if header is None:
        return []
    if tuple(header) != COLUMNS:
        raise ConfigError(
            f"{path}: columns {header} differ from this version's {list(COLUMNS)}; use a new --out"
        )
    for rec in reader:
        if len(rec) != len(COLUMNS):
            continue
        try:
            rows.append({c: _parse(c, v) for c, v in zip(COLUMNS, rec, strict=True)})
        except ValueError:
            continue
    return rows


def _parse(col: str, v: str) -> Any:
    if col == "policy":
        return v
    if v == "":
        return None
    if col in BOOL_METRICS:
        return bool(int(v))
    if col in ("index", "cell", "seed", "cell_n", "n_instructed", "length", "n_vehicles"):
        return int(v)
    return float(v)


@dataclass
class EvalResult:
    out: Path
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    computed_shards: int


def normalize_overrides(overrides: dict[str, Any] | None) -> dict[str, Any] | None:
    """Scenario overrides as stored in ``meta.json`` (keys sorted, JSON values; ``None`` when
    empty, as in evaluations from before overrides existed)."""
    if not overrides:
        return None
    return json.loads(json.dumps(dict(sorted(overrides.items()))))


def _meta(
    suite: Suite, suite_ref: str, spec: str, shield, preset, shard_size, seed, overrides=None
) -> dict:
    return {
        "suite": suite.name,
        "suite_ref": suite_ref,
        "n_scenarios": len(suite),
        "policy": policy_label(spec, shield),
        "policy_spec": spec,
        "shield": shield,
        "preset": preset or suite.preset,
        "shard_size": shard_size,
        "seed": seed,
        "overrides": normalize_overrides(overrides),
    }


def evaluate(
    spec: str,
    suite_ref: str = "paper_grid",
    out: str | Path | None = None,
    workers: int | None = None,
    shield: str | None = None,
    preset: str | None = None,
    overrides: dict[str, Any] | None = None,
    shard_size: int = 30,
    seed: int = 0,
    indices: list[int] | None = None,
    progress: bool = True,
    baseline: str | Path | None = None,
    shard_runner: Callable[..., list[dict[str, Any]]] | None = None,
    executor: Executor | str | None = None,
) -> EvalResult:
    """Evaluate ``spec`` on a suite (see the module docstring for the outputs).

    Args:
        spec: policy spec (:func:`build_policy`).
        suite_ref: a suite name or YAML path.
        out: output folder (default ``runs/eval/<suite>/<policy>``).
        workers: processes (default ``os.cpu_count()``); 1 runs in this process.
        shield: shield spec or None.
        preset: run the suite's scenarios under another preset (``realistic``).
        overrides: scenario parameters set on top of the suite's preset (or ``preset``), e.g.
            ``{"rho": 0.5}``; recorded in ``meta.json`` (a resume must match) and in the
            default output folder name, and used for the ``siren`` baseline too.
        shard_size: scenarios per shard (the unit of parallel work and of resuming).
        seed: base seed of the policy's own randomness.
        indices: evaluate only these scenario indices (default: the whole suite).
        progress: show a tqdm bar.
        baseline: an evaluation folder of ``siren`` on the same suite for the reduction; default:
            ``siren`` is run here (a cheap rule) on the evaluated scenarios.
        shard_runner: replaces :func:`run_shard` (tests count calls with it; in-process only).
        executor: runs the shards: ``process`` (default, a pool of ``workers`` processes) or
            ``ray``, or an :class:`~dqjl_marl.experiments.executor.Executor`; same results.
    """
    suite = load_suite(suite_ref)
    overrides = normalize_overrides(overrides)
    make_params(preset or suite.preset, **(overrides or {}))  # fail early on a bad override
    build_policy(spec, shield)  # fail early on an unknown policy or bad options
    if shard_size < 1:
        raise ConfigError(f"shard_size = {shard_size} is invalid; valid: >= 1")
    workers = os.cpu_count() or 1 if workers is None else workers
    if workers < 1:
        raise ConfigError(f"workers = {workers} is invalid; valid: >= 1")
    label = policy_label(spec, shield)
    safe_label = "".join(ch if ch.isalnum() or ch in "-_.+=" else "_" for ch in label)
    if overrides:  # a separate default folder per setting (e.g. siren__rho=0.5)
        tag = ",".join(f"{k}={v}" for k, v in overrides.items())
        safe_label += "__" + "".join(ch if ch.isalnum() or ch in "-_.+=" else "_" for ch in tag)
    out = Path(out) if out else Path("runs") / "eval" / suite.name / safe_label
    # One writer per folder (a second `dqjl evaluate --out` on it stops here); held until
    # this function returns.
    lock = lock_folder(out, "evaluation folder")
    meta = _meta(suite, str(suite_ref), spec, shield, preset, shard_size, seed, overrides)
    fingerprint = checkpoint_fingerprint(spec)
    if fingerprint is not None:
        meta["policy_checkpoint_sha256"] = fingerprint
    meta_path = out / "meta.json"
    if meta_path.is_file():
        old = json.loads(meta_path.read_text())
        if fingerprint is not None and old.get("policy_checkpoint_sha256") not in (
            None, fingerprint
        ):
            raise ConfigError(
                f"the policy's checkpoint {checkpoint_path(spec)} changed since the evaluation in"
                f" {out} started (sha256 {old['policy_checkpoint_sha256'][:12]}... then,"
                f" {fingerprint[:12]}... now); resuming would mix two models in one table: use"
                " another --out or delete it"
            )
        # (an evaluation written before fingerprints has none: not compared)
        old.setdefault("policy_checkpoint_sha256", meta.get("policy_checkpoint_sha256"))
        diff = {k: (old.get(k), v) for k, v in meta.items() if old.get(k) != v and k != "suite_ref"}
        if diff:
            raise ConfigError(
                f"{out} holds an evaluation with other settings {diff} (old, new); use another"
                " --out or delete it"
            )
    else:
        _atomic_write(meta_path, json.dumps(meta, indent=2))

    ep_path = out / "episodes.csv"
    done_rows = read_episodes(ep_path)
    # Rewrite the file if it had a torn line or duplicates (atomic), so appends stay clean.
    by_index = {r["index"]: r for r in done_rows}
    if ep_path.is_file() and (
        len(by_index) != len(done_rows)
        or not ep_path.read_bytes().endswith(b"\n")
        or not done_rows
    ):
        clean = sorted(by_index.values(), key=lambda r: r["index"])
        _atomic_write(ep_path, _rows_text(clean, True))
    if not ep_path.is_file():
        _atomic_write(ep_path, _rows_text([], True))

    wanted = list(range(len(suite))) if indices is None else sorted(set(int(i) for i in indices))
    shards: list[list[int]] = []
    for start in range(0, len(suite), shard_size):
        sh = [i for i in wanted if start <= i < start + shard_size]
        if sh and not all(i in by_index for i in sh):
            shards.append(sh)

    def append(rows: list[dict[str, Any]]) -> None:
        with open(ep_path, "a", encoding="utf-8") as fh:
            fh.write(_rows_text(rows, False))
            fh.flush()
            os.fsync(fh.fileno())
        for r in rows:
            by_index[r["index"]] = r

    bar = None
    if progress and shards:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(len(s) for s in shards), desc=f"{label} on {suite.name}", unit="ep")
    runner = shard_runner or run_shard
    args = [(str(suite_ref), preset, spec, shield, sh, seed + sh[0], overrides) for sh in shards]
    if shard_runner is not None:
        ex: Executor = ProcessExecutor(1)  # in-process: the test hook is not picklable
    else:
        ex = make_executor(executor, workers=workers)
    try:
        for j, res in ex.map(runner, args):
            append(res)
            if bar is not None:
                bar.update(len(args[j][4]))
    finally:
        if bar is not None:
            bar.close()
        if not isinstance(executor, Executor):
            ex.close()  # an executor made here (a caller's own is left open)

    rows = sorted((by_index[i] for i in wanted if i in by_index), key=lambda r: r["index"])
    base = _baseline(suite, suite_ref, preset, rows, baseline, label, overrides)
    summary = summarize(rows, suite, base, meta)
    write_summary(out, summary)
    lock.release()
    return EvalResult(out, rows, summary, len(shards))


def _baseline(
    suite, suite_ref, preset, rows, baseline, label, overrides=None
) -> dict[int, float] | None:
    """Siren EMV passing times by scenario index (None if this *is* siren)."""
    if label == "siren":
        return {r["index"]: r["emv_passing_time"] for r in rows}
    if baseline:
        b = read_episodes(Path(baseline) / "episodes.csv")
        meta = json.loads((Path(baseline) / "meta.json").read_text())
        if meta.get("suite") != suite.name:
            raise ConfigError(
                f"baseline {baseline} is on suite {meta.get('suite')!r}, not {suite.name!r}"
            )
        if meta.get("overrides") != normalize_overrides(overrides):
            raise ConfigError(
                f"baseline {baseline} has scenario overrides {meta.get('overrides')!r}, this"
                f" evaluation {normalize_overrides(overrides)!r}; they must match"
            )
        return {r["index"]: r["emv_passing_time"] for r in b}
    idx = [r["index"] for r in rows]
    if not idx:
        return None
    res = run_shard(str(suite_ref), preset, "siren", None, idx, 0, overrides)
    return {r["index"]: r["emv_passing_time"] for r in res}


# Summaries ----------------------------------------------------------------------------------
def _stats(rows: list[dict[str, Any]], base: dict[int, float] | None) -> dict[str, Any]:
    out: dict[str, Any] = {"n": len(rows)}
    for m in SUMMARY_METRICS:
        vals = np.array([np.nan if r[m] is None else float(r[m]) for r in rows])
        mean, ci, n = mean_ci(vals)
        out[m] = {"mean": mean, "ci": ci, "n": n}
    if base is not None:
        pairs = [(base.get(r["index"]), r["emv_passing_time"]) for r in rows]
        pairs = [(b, c) for b, c in pairs if b is not None]
        b = np.array([p[0] for p in pairs], dtype=float)
        c = np.array([p[1] for p in pairs], dtype=float)
        red, ci, n = paired_reduction(b, c)
        out["emv_reduction_vs_siren"] = {"mean": red, "ci": ci, "n": n}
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
    red = st.get("emv_reduction_vs_siren")
    return (
        f"| {label} | {st['n']} | {_fmt(st['emv_passing_time'])} | {passes_pct(st)} | "
        f"{_fmt(red, 1) if red else '-'} | {_fmt(st['clear_time'])} | "
        f"{_fmt(st['collided'], 1, 100.0)} | {_fmt(st['vehicle_delay'])} | "
        f"{_fmt(st['return'], 0)} |"
    )


def write_summary(out: Path, summary: dict[str, Any]) -> None:
    meta = summary["meta"]
    _atomic_write(out / "summary.json", json.dumps(summary, indent=2, default=float))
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
    _atomic_write(out / "summary.md", "\n".join(lines) + "\n")
    _atomic_write(out / "cells.csv", cells_csv(summary))


OVERALL_CELL = {"cell": "overall", "n_vehicles": None, "spacing": None, "v_b": None}


def cell_rows_csv(groups: Iterable[tuple[str, Iterable[dict[str, Any]]]]) -> str:
    """CSV of per-cell statistics: one row per ``(policy label, cell entry)`` in ``groups``,
    with the mean and CI of every summary metric (shared by evaluate and compare)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    keys = [*SUMMARY_METRICS, "emv_reduction_vs_siren"]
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

