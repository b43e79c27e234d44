"""The paper's SUMO sensitivity study (docs/model.md §11), in parallel, resumable and fault
tolerant.

``run_study`` runs every (scenario, system) pair of a suite in SUMO:

- **Workers.** ``workers`` processes (spawned; libsumo is one simulation per process), each
  starting SUMO once and ``load()``-ing every further episode; torch uses one thread per worker.
- **Incremental.** Every finished episode is appended to ``episodes.csv`` at once (flushed and
  fsynced); a rerun with the same ``out`` folder skips the pairs already there, so an interrupted
  study resumes where it stopped.
- **T*.** For ``rl_replay`` the policy is rolled out once in the MDP over all the scenarios to
  replay (batched, :func:`replay_indicators`); each worker replays its scenario's ``T*``.
- **Faults.** An episode that raises, whose worker dies (crash, kill) or that runs past
  ``timeout_s`` (its worker is killed) is retried once in a fresh worker, then recorded with
  ``status = failed`` and the error; the other episodes are not affected.

``summarize`` turns ``episodes.csv`` into ``summary.json`` / ``summary.md`` (SUMO version, seeds,
policy, the reference cell), ``sensitivity.png`` (EMV passing time against spacing for several
speeds, per system), ``heatmap.png`` (reduction against ``siren`` per cell with 95% CIs) and
``mdp_vs_sumo.csv`` (the same scenarios and policies in the core and in SUMO).

Where the parts live: this module drives a study (:func:`run_study`, the batched ``T*``
:func:`replay_indicators`, the common-executor path :func:`run_with_executor`);
:mod:`.sensitivity_store` holds the files (columns, ``study.json``, the row appender);
:mod:`.sumo_pool` the worker entry point and the own process pool that kills hung episodes
(the common executor's local pool cannot, see :func:`.sumo_pool.run_with_pool`);
:mod:`.sensitivity_summary` the summaries; :mod:`dqjl_marl.report.sensitivity_plots` the figures.
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

from dqjl_marl.experiments.sensitivity_store import (  # noqa: F401 (the study's public names)
    COLUMNS,
    EXTRA_COLS,
    FAULTS,
    KEY_COLS,
    METRIC_COLS,
    REFERENCE,
    StudySpec,
    _Appender,
    _check_study_file,
    _failed_row,
    _Task,
    read_rows,
)
from dqjl_marl.experiments.sensitivity_summary import mdp_metrics, summarize  # noqa: F401
from dqjl_marl.experiments.sumo_pool import run_episode_task, run_with_pool
from dqjl_marl.report.sensitivity_plots import plot_heatmap, plot_sensitivity  # noqa: F401


def run_study(
    spec: StudySpec,
    out: str | Path,
    workers: int = 2,
    timeout_s: float = 60.0,
    retries: int = 1,
    faults: dict[str, str] | None = None,
    progress: bool = True,
    summarize_after: bool = True,
    executor: Any = None,
) -> Path:
    """Run (or resume) ``spec`` into ``out``; returns the path of ``episodes.csv``.

    Args:
        spec: suite, systems, policy, backend, optional scenario subset.
        out: output folder (created; an existing study there is resumed if ``spec`` matches).
        workers: worker processes.
        timeout_s: wall-clock limit of one episode [s]; past it the worker is killed.
        retries: extra attempts of a failed episode before it is recorded as failed.
        faults: test hook ``{"<index>:<system>": "raise" | "kill" | "hang"}``, applied on every
            attempt of that episode (``{"startup": "kill"}``: every worker dies at start).
        progress: show a tqdm bar.
        summarize_after: write the summary, figures and MDP comparison at the end.
        executor: ``None``/``process``: this module's own pool of ``workers`` SUMO processes
            (timeouts kill the worker); ``ray`` (or a
            :class:`~dqjl_marl.experiments.executor.RayExecutor`): every episode is a Ray task
            (a task past ``timeout_s`` is cancelled). Same rows either way (SUMO is seeded per
            episode); the ``faults`` hook applies to the process pool only.
    """
    from dqjl_marl.folder_lock import lock_folder
    from dqjl_marl.suites import load_suite
    from dqjl_marl.sumo.network import NetSpec, build_network
    from dqjl_marl.sumo.systems import RL_SYSTEMS, SYSTEMS

    if workers < 1:
        raise ValueError(f"workers = {workers} is invalid; valid: >= 1")
    if not timeout_s > 0:
        raise ValueError(f"timeout_s = {timeout_s} is invalid; valid: > 0 s")
    bad = [s for s in spec.systems if s not in SYSTEMS]
    if bad or not spec.systems:
        raise ValueError(f"systems {list(spec.systems)} invalid; valid: {', '.join(SYSTEMS)}")
    if any(s in RL_SYSTEMS for s in spec.systems) and not spec.policy:
        raise ValueError("the RL systems need --policy (a registry name or a trained run folder)")
    if any(s in RL_SYSTEMS for s in spec.systems):
        from dqjl_marl.train.resolve import check_policy_spec

        check_policy_spec(spec.policy)  # a bad --policy stops here, before the folder is made
    for key, val in (faults or {}).items():
        if val not in FAULTS:
            raise ValueError(f"fault {key!r}: {val!r} is invalid; valid: {FAULTS}")
    suite = load_suite(spec.suite)
    params = suite.params()
    n_items = len(suite)
    indices = list(range(n_items)) if spec.indices is None else list(spec.indices)
    if any(not 0 <= i < n_items for i in indices):
        raise ValueError(f"scenario indices must lie in [0, {n_items}) for suite {suite.name}")
    out = Path(out)
    # One writer per folder: a second study on it stops here (held until this returns).
    lock = lock_folder(out, "study folder")  # noqa: F841 - released with the frame
    _check_study_file(out, spec)
    build_network(NetSpec(params.road_length))  # once, before the workers race for it

    csv_path = out / "episodes.csv"
    done = {(int(r["index"]), r["system"]) for r in read_rows(csv_path)}
    queue = deque(_Task(i, s) for i in indices for s in spec.systems if (i, s) not in done)
    total = len(queue)
    bar = None
    if progress and total:
        from tqdm import tqdm

        bar = tqdm(total=total, desc="sumo episodes", unit="ep", dynamic_ncols=True)
    replay = {}
    if any(t.system == "rl_replay" for t in queue):
        # The paper's T*: one batched MDP rollout of the policy over the scenarios to replay.
        replay = replay_indicators(spec.suite, spec.policy,
                                   sorted({t.index for t in queue if t.system == "rl_replay"}))
    wspec = {"suite": spec.suite, "systems": list(spec.systems), "policy": spec.policy,
             "backend": spec.backend, "replay_precomputed": True, "pullover": spec.pullover}
    if executor is not None and getattr(executor, "name", executor) != "process":
        run_with_executor(executor, wspec, queue, replay, csv_path, suite.items(), workers,
                           timeout_s, retries, bar)
        if summarize_after:
            summarize(out)
        return csv_path
    run_with_pool(wspec, queue, replay, csv_path, suite.items(), workers, timeout_s, retries,
                  faults or {}, bar)
    if summarize_after:
        summarize(out)
    return csv_path


def replay_indicators(suite_name: str, policy: str | None, indices: list[int]) -> dict[int, dict]:
    """``T*`` (the slots' instruction steps, real slots only) and the MDP metrics of ``policy``
    on the suite's scenarios ``indices``, from one batched core rollout."""
    from dqjl_marl.policies import rollout
    from dqjl_marl.suites import load_suite
    from dqjl_marl.train.resolve import resolve_policy

    suite = load_suite(suite_name)
    params = suite.params()
    pol = resolve_policy(policy)
    out: dict[int, dict] = {}
    for start in range(0, len(indices), 512):
        chunk = indices[start:start + 512]
        state = suite.build(chunk, params=params)
        final, m, _ = rollout(params, pol, state)
        for j, i in enumerate(chunk):
            n = int(state.real[j].sum())
            out[i] = {"t_star": final.instructed_at[j, :n].tolist(),
                      "mdp": {k: float(m[k][j]) for k in ("emv_passing_time", "clear_time")}}
    return out


def run_with_executor(executor: Any, wspec: dict[str, Any], queue: deque, replay: dict,
                       csv_path: Path, items: list[dict], workers: int, timeout_s: float,
                       retries: int, bar: Any) -> None:
    """Run the queued episodes as units of the common executor (Ray tasks), in rounds: the
    failures of one round (an exception, a crashed worker, a timeout) are retried in the next,
    ``retries`` times, then recorded with ``status = failed``."""
    from dqjl_marl.experiments.executor import TaskError, make_executor

    ex = make_executor(executor, workers=workers)
    writer = _Appender(csv_path)
    tasks = list(queue)
    try:
        while tasks:
            args = [(wspec, t.index, t.system, t.attempt,
                     replay.get(t.index) if t.system == "rl_replay" else None) for t in tasks]
            again: list[_Task] = []
            for j, res in ex.map(run_episode_task, args, errors="return", timeout_s=timeout_s):
                task = tasks[j]
                if isinstance(res, TaskError) or res.get("status") != "ok":
                    why = res.message if isinstance(res, TaskError) else res["error"]
                    task.errors.append(why)
                    if task.attempt <= retries:
                        again.append(_Task(task.index, task.system, task.attempt + 1,
                                           task.errors))
                        continue
                    res = _failed_row(items[task.index], task)
                writer.write(res)
                if bar is not None:
                    bar.update(1)
            tasks = again
    finally:
        writer.close()
        if bar is not None:
            bar.close()
        if ex is not executor:
            ex.close()
