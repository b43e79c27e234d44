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

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqjl_marl.config import ConfigError
from dqjl_marl.core import METRICS, make_params
from dqjl_marl.experiments.eval_store import (  # noqa: F401 (re-exported)
    BOOL_METRICS,
    COLUMNS,
    ID_COLUMNS,
    _format,
    _parse,
    _rows_text,
    append_rows,
    open_episodes,
    read_episodes,
)
from dqjl_marl.experiments.eval_summary import (  # noqa: F401 (re-exported)
    OVERALL_CELL,
    SUMMARY_METRICS,
    TABLE_HEADER,
    TABLE_SEPARATOR,
    _fmt,
    _stats,
    cell_rows_csv,
    cells_csv,
    passes_pct,
    summarize,
    table_row,
    write_summary,
)
from dqjl_marl.experiments.executor import Executor, ProcessExecutor, make_executor
from dqjl_marl.folder_lock import lock_folder
from dqjl_marl.runs import safe_name, write_atomic
from dqjl_marl.suites import Suite, load_suite


# Policies from specs ------------------------------------------------------------------------
def build_policy(spec: str, shield: str | None = None):
    """The :class:`~dqjl_marl.policies.Policy` of ``spec`` (a registry name with options, or a
    trained run directory), shielded when ``shield`` is given: the package's one resolver,
    :func:`dqjl_marl.train.resolve.resolve_policy`."""
    from dqjl_marl.train.resolve import resolve_policy

    return resolve_policy(spec, shield)


def checkpoint_path(spec: str) -> Path | None:
    """The checkpoint file a trained-run policy spec loads (``<run>/checkpoints/best.pt``, or
    ``last.pt`` for ``RUN:checkpoint=last``), or ``None`` for a registry policy."""
    from dqjl_marl.train.resolve import run_spec

    run = run_spec(spec)
    if run is None:
        return None
    return Path(run[0]) / "checkpoints" / f"{run[1] or 'best'}.pt"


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
    """The name a table shows: a run folder's own name (``name:checkpoint=last`` for its
    ``last``), else the spec as given."""
    from dqjl_marl.train.resolve import run_spec

    run = run_spec(spec)
    if run is None:
        label = spec
    else:
        label = Path(run[0]).name + (f":checkpoint={run[1]}" if run[1] else "")
    return f"{label}+shield({shield})" if shield else label


def suite_scenarios(
    suite_ref: str, preset: str | None, indices, overrides: dict[str, Any] | None = None
):
    """``(suite, params, state)``: the scenarios ``indices`` of a suite under ``preset`` (default
    the suite's) with ``overrides``, as an evaluation builds them (its meta.json records the
    three)."""
    suite = load_suite(suite_ref)
    params = make_params(preset or suite.preset, **(overrides or {}))
    return suite, params, suite.build(indices, params=params)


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

    suite, params, state = suite_scenarios(suite_ref, preset, indices, overrides)
    items = suite.items()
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


def _open_meta(out: Path, spec: str, meta: dict[str, Any]) -> dict[str, Any]:
    """``meta`` (with the checkpoint's fingerprint for a trained run) written to a new folder's
    ``meta.json``, or checked against an existing one: a resume must evaluate the same model
    with the same settings (a ConfigError names what changed)."""
    fingerprint = checkpoint_fingerprint(spec)
    if fingerprint is not None:
        meta["policy_checkpoint_sha256"] = fingerprint
    meta_path = out / "meta.json"
    if not meta_path.is_file():
        write_atomic(meta_path, json.dumps(meta, indent=2), fsync=True)
        return meta
    old = json.loads(meta_path.read_text())
    if fingerprint is not None and old.get("policy_checkpoint_sha256") not in (None, fingerprint):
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
    return meta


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
    safe_label = safe_name(label)
    if overrides:  # a separate default folder per setting (e.g. siren__rho=0.5)
        safe_label += "__" + safe_name(",".join(f"{k}={v}" for k, v in overrides.items()))
    out = Path(out) if out else Path("runs") / "eval" / suite.name / safe_label
    # One writer per folder (a second `dqjl evaluate --out` on it stops here); held until
    # this function returns.
    lock = lock_folder(out, "evaluation folder")
    meta = _open_meta(out, spec, _meta(suite, str(suite_ref), spec, shield, preset, shard_size,
                                       seed, overrides))
    ep_path = out / "episodes.csv"
    by_index = open_episodes(ep_path)

    wanted = list(range(len(suite))) if indices is None else sorted(set(int(i) for i in indices))
    shards = [sh for start in range(0, len(suite), shard_size)
              if (sh := [i for i in wanted if start <= i < start + shard_size])
              and not all(i in by_index for i in sh)]
    args = [(str(suite_ref), preset, spec, shield, sh, seed + sh[0], overrides) for sh in shards]
    _run_shards(args, ep_path, by_index, shard_runner, executor, workers,
                f"{label} on {suite.name}" if progress else None)
    rows = sorted((by_index[i] for i in wanted if i in by_index), key=lambda r: r["index"])
    base = _baseline(suite, suite_ref, preset, rows, baseline, label, overrides)
    summary = summarize(rows, suite, base, meta)
    write_summary(out, summary)
    lock.release()
    return EvalResult(out, rows, summary, len(args))


def _run_shards(args: list[tuple], ep_path: Path, by_index: dict[int, dict[str, Any]],
                shard_runner: Callable[..., list[dict[str, Any]]] | None,
                executor: Executor | str | None, workers: int, desc: str | None) -> None:
    """Run the shards ``args`` (:func:`run_shard`'s arguments) and append each one's rows to
    ``episodes.csv`` (and ``by_index``) as it finishes; a tqdm bar titled ``desc`` if given."""
    bar = None
    if desc is not None and args:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(len(a[4]) for a in args), desc=desc, unit="ep")
    if shard_runner is not None:
        ex: Executor = ProcessExecutor(1)  # in-process: the test hook is not picklable
    else:
        ex = make_executor(executor, workers=workers)
    try:
        for j, res in ex.map(shard_runner or run_shard, args):
            append_rows(ep_path, res)
            by_index.update((r["index"], r) for r in res)
            if bar is not None:
                bar.update(len(args[j][4]))
    finally:
        if bar is not None:
            bar.close()
        if not isinstance(executor, Executor):
            ex.close()  # an executor made here (a caller's own is left open)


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
