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
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import multiprocessing as mp
import os
import sys
import time
import traceback
from collections import deque
from dataclasses import asdict, dataclass, field
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.core.metrics import format_mean_ci, mean_ci, paired_reduction
from dqjl_marl.runs import write_atomic

#: The paper's reference cell and its reported reduction (docs/model.md §11).
REFERENCE = {"v_b": 5.0, "spacing": 12.5, "paper_reduction_pct": 14.89}

KEY_COLS = ("index", "cell", "seed", "n", "spacing", "v_b", "system")
METRIC_COLS = (
    "emv_passing_time", "clear_time", "collided", "n_instructed", "vehicle_delay", "length",
    "terminated", "truncated", "n_collisions", "n_emergency_brakes", "n_parked",
)
EXTRA_COLS = (
    "status", "attempts", "error", "mdp_emv_passing_time", "mdp_clear_time", "t_star", "wall_s",
    "sumo_version", "backend", "sumo_seed", "episode_key",
)
COLUMNS = (*KEY_COLS, *METRIC_COLS, *EXTRA_COLS)
FAULTS = ("raise", "kill", "hang")


@dataclass(frozen=True)
class StudySpec:
    """What a study runs (written to ``study.json``; a resumed study must match it)."""

    suite: str
    systems: tuple[str, ...]
    policy: str | None
    backend: str = "libsumo"
    indices: tuple[int, ...] | None = None
    """Scenario indices of the suite to run (None: all)."""
    pullover: str = "park"
    """How EMV-lane yielders leave the lane in SUMO (``SumoConfig.pullover``)."""


@dataclass
class _Task:
    index: int
    system: str
    attempt: int = 1
    errors: list[str] = field(default_factory=list)


def _failed_row(item: dict[str, Any], task: _Task) -> dict[str, Any]:
    """The episodes.csv row of an episode that failed its last attempt (both executors)."""
    row = {c: item[c] for c in KEY_COLS if c != "system"}
    row.update(system=task.system, status="failed", attempts=task.attempt,
               error=" | ".join(task.errors)[:500], emv_passing_time="nan")
    return row


# --------------------------------------------------------------------------------------------
# Worker process
# --------------------------------------------------------------------------------------------


class _EpisodeRunner:
    """One worker's state (suite, policy, SUMO config) and one-episode entry point; shared by the
    process pool's workers and the Ray tasks (one cached runner per worker process)."""

    def __init__(self, spec: dict[str, Any]) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        with contextlib.suppress(Exception):
            import torch

            torch.set_num_threads(1)
        from dqjl_marl.suites import load_suite
        from dqjl_marl.sumo import harness
        from dqjl_marl.train.resolve import resolve_policy

        self.suite = load_suite(spec["suite"])
        self.params = self.suite.params()
        self.items = self.suite.items()
        needs_policy = "rl_closed_loop" in spec["systems"] or (
            "rl_replay" in spec["systems"] and not spec.get("replay_precomputed"))
        self.policy = resolve_policy(spec["policy"]) if needs_policy else None
        if "torch" in sys.modules:  # loading a trained run may have set more threads
            sys.modules["torch"].set_num_threads(1)
        self.cfg = harness.SumoConfig(backend=spec["backend"], pullover=spec["pullover"])

    def run(self, index: int, system: str, attempt: int, extra: dict | None) -> dict[str, Any]:
        """The CSV row of one finished episode (raises on failure)."""
        from dqjl_marl.sumo import harness
        from dqjl_marl.sumo.systems import make_system

        state = self.suite.build([index], params=self.params)
        if system == "rl_replay" and extra:
            ctrl = make_system(system, t_star=np.array(extra["t_star"]))
            ctrl.mdp_metrics = extra["mdp"]
        else:
            ctrl = make_system(system, self.policy)
        res = harness.run_episode(state, self.params, ctrl, self.cfg)
        it = self.items[index]
        row: dict[str, Any] = {c: it[c] for c in KEY_COLS if c != "system"}
        row.update(system=system, **{c: res.metrics[c] for c in METRIC_COLS})
        mdp = getattr(ctrl, "mdp_metrics", {})
        real = state.real[0]
        row.update(
            status="ok", attempts=attempt, error="",
            mdp_emv_passing_time=mdp.get("emv_passing_time", ""),
            mdp_clear_time=mdp.get("clear_time", ""),
            t_star=" ".join(str(int(v)) for v in res.instructed_at[real]),
            wall_s=round(res.wall_s, 5), sumo_version=res.info["sumo_version"],
            backend=res.info["backend"], sumo_seed=res.info["sumo_seed"],
            episode_key=res.info["episode_key"],
        )
        return row


def _worker_main(conn: Any, spec: dict[str, Any], faults: dict[str, str]) -> None:
    """Run tasks sent over ``conn`` until it sends ``None``."""
    if faults.get("startup") == "kill":  # test hook: a worker that dies before it is ready
        os._exit(3)
    try:
        from dqjl_marl.sumo import harness

        runner = _EpisodeRunner(spec)
        conn.send(("ready", os.getpid()))
    except Exception:
        conn.send(("init_error", traceback.format_exc()))
        return
    while True:
        task = conn.recv()
        if task is None:
            harness.close_sessions()
            return
        index, system, attempt, extra = task
        try:
            fault = faults.get(f"{index}:{system}")
            if fault == "raise":
                raise RuntimeError(f"injected failure of episode {index}/{system}")
            if fault == "kill":
                os.kill(os.getpid(), 9)
            if fault == "hang":
                time.sleep(1e6)
            conn.send(("ok", runner.run(index, system, attempt, extra)))
        except Exception as exc:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            # A SUMO that raised may be in a bad state: start afresh next time.
            with contextlib.suppress(Exception):
                harness.close_sessions()


_RUNNERS: dict[str, _EpisodeRunner] = {}


def run_episode_task(spec: dict[str, Any], index: int, system: str, attempt: int,
                     extra: dict | None) -> dict[str, Any]:
    """One SUMO episode as an executor unit (a Ray task): the worker process keeps one runner
    (and its SUMO session) per study spec. Returns the row, or ``{"status": "error", ...}``."""
    key = json.dumps(spec, sort_keys=True)
    try:
        if key not in _RUNNERS:
            _RUNNERS[key] = _EpisodeRunner(spec)
        return _RUNNERS[key].run(index, system, attempt, extra)
    except Exception as exc:
        from dqjl_marl.sumo import harness

        with contextlib.suppress(Exception):
            harness.close_sessions()
        return {"status": "error", "error": f"{type(exc).__name__}: {exc}"}


class _Worker:
    def __init__(self, ctx: Any, spec: dict[str, Any], faults: dict[str, str]) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, spec, faults), daemon=True)
        self.proc.start()
        child.close()
        self.task: _Task | None = None
        self.started = 0.0
        self.ready = False

    def give(self, task: _Task, extra: dict | None = None) -> None:
        self.task, self.started = task, time.monotonic()
        self.conn.send((task.index, task.system, task.attempt, extra))

    def kill(self) -> None:
        with contextlib.suppress(Exception):
            self.proc.kill()
        self.proc.join(5)
        with contextlib.suppress(Exception):
            self.conn.close()

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.send(None)
        self.proc.join(10)
        if self.proc.is_alive():
            self.kill()


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------


def read_rows(path: Path) -> list[dict[str, str]]:
    """Rows of an ``episodes.csv`` (a partial last line from an interrupted write is dropped)."""
    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [r for r in rows if None not in r and r.get("episode_key") is not None
            and len(r) == len(COLUMNS)]


def _repair_tail(path: Path) -> None:
    """Cut a partial last line (a write interrupted mid-row) so appends start on a new line."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if not data.endswith(b"\n"):
        cut = data.rfind(b"\n") + 1
        with path.open("r+b") as fh:
            fh.truncate(cut)


class _Appender:
    def __init__(self, path: Path) -> None:
        _repair_tail(path)
        new = not path.is_file() or path.stat().st_size == 0
        self.fh = path.open("a", newline="")
        self.writer = csv.DictWriter(self.fh, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            self.writer.writeheader()
            self._flush()

    def _flush(self) -> None:
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def write(self, row: dict[str, Any]) -> None:
        self.writer.writerow({c: row.get(c, "") for c in COLUMNS})
        self._flush()

    def close(self) -> None:
        self.fh.close()


def _atomic_write(path: Path, text: str | bytes) -> None:
    write_atomic(path, text, mkdir=False)


# --------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------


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
        _run_with_executor(executor, wspec, queue, replay, csv_path, suite.items(), workers,
                           timeout_s, retries, bar)
        if summarize_after:
            summarize(out)
        return csv_path
    writer = _Appender(csv_path)
    ctx = mp.get_context("spawn")
    pool: list[_Worker] = []
    items = suite.items()

    def record_failure(task: _Task, why: str) -> None:
        task.errors.append(why)
        if task.attempt <= retries:
            queue.appendleft(_Task(task.index, task.system, task.attempt + 1, task.errors))
            return
        writer.write(_failed_row(items[task.index], task))
        if bar is not None:
            bar.update(1)

    startup_deaths = 0
    try:
        while queue or any(w.task for w in pool):
            while len(pool) < min(workers, len(queue) + sum(bool(w.task) for w in pool)):
                pool.append(_Worker(ctx, wspec, faults or {}))
            for w in pool:
                if w.ready and w.task is None and queue:
                    task = queue.popleft()
                    w.give(task, replay.get(task.index) if task.system == "rl_replay" else None)
            conns = [w.conn for w in pool]
            for conn in wait(conns, timeout=0.5):
                w = next(w for w in pool if w.conn is conn)
                try:
                    kind, payload = conn.recv()
                except (EOFError, OSError):
                    kind, payload = "dead", f"worker {w.proc.pid} died (exit {w.proc.exitcode})"
                if kind == "ready":
                    w.ready = True
                elif kind == "init_error":
                    raise RuntimeError(f"a SUMO worker could not start:\n{payload}")
                elif kind == "ok":
                    writer.write(payload)
                    w.task = None
                    if bar is not None:
                        bar.update(1)
                elif kind == "error":
                    task, w.task = w.task, None
                    if task is not None:
                        record_failure(task, payload)
                if kind == "dead":
                    task, w.task = w.task, None
                    w.kill()
                    pool.remove(w)
                    startup_deaths = _check_startup(w, startup_deaths)
                    if task is not None:
                        w.proc.join(1)
                        record_failure(task, f"worker died (exit code {w.proc.exitcode})")
            now = time.monotonic()
            for w in list(pool):
                if w.task is not None and now - w.started > timeout_s:
                    task, w.task = w.task, None
                    w.kill()
                    pool.remove(w)
                    record_failure(task, f"timeout after {timeout_s:g} s (worker killed)")
                elif not w.proc.is_alive() and not w.conn.poll():
                    task, w.task = w.task, None
                    w.kill()
                    pool.remove(w)
                    startup_deaths = _check_startup(w, startup_deaths)
                    if task is not None:
                        record_failure(task, f"worker died (exit code {w.proc.exitcode})")
    finally:
        for w in pool:
            w.stop()
        writer.close()
        if bar is not None:
            bar.close()
    if summarize_after:
        summarize(out)
    return csv_path


def _run_with_executor(executor: Any, wspec: dict[str, Any], queue: deque, replay: dict,
                       csv_path: Path, items: list[dict], workers: int, timeout_s: float,
                       retries: int, bar: Any) -> None:
    """Run the queued episodes as executor units (Ray tasks), in rounds: the failures of one
    round (an exception, a crashed worker, a timeout) are retried in the next, ``retries``
    times, then recorded with ``status = failed``."""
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


def _check_startup(w: _Worker, deaths: int, limit: int = 3) -> int:
    """Count workers that died before they were ready; past ``limit`` the study cannot run."""
    if w.ready:
        return 0
    deaths += 1
    if deaths >= limit:
        raise RuntimeError(
            f"{deaths} SUMO worker processes died while starting (last exit code "
            f"{w.proc.exitcode}); run from an importable script or the dqjl command"
        )
    return deaths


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


def _check_study_file(out: Path, spec: StudySpec) -> None:
    path = out / "study.json"
    from dqjl_marl.sumo.network import sumo_version

    want = {**asdict(spec), "systems": list(spec.systems), "sumo_version": sumo_version()}
    if want["indices"] is not None:
        want["indices"] = list(want["indices"])
    from dqjl_marl.sumo.systems import RL_SYSTEMS

    if not any(s in RL_SYSTEMS for s in spec.systems):
        want["policy"] = None  # the results do not depend on a policy
    if path.is_file():
        have = json.loads(path.read_text())
        if want["policy"] is None:
            want["policy"] = have.get("policy")
        elif have.get("policy") is None and not any(
            s in RL_SYSTEMS for s in have.get("systems", [])
        ):
            have["policy"] = want["policy"]  # RL systems added to a policy-free study
        have.setdefault("pullover", "park")
        for key in ("suite", "policy", "backend", "sumo_version", "pullover"):
            if have.get(key) != want[key]:
                raise ValueError(
                    f"{out} holds a study with {key} = {have.get(key)!r}, not {want[key]!r}; "
                    "use another --out folder"
                )
        from dqjl_marl.sumo.systems import SYSTEMS

        union = set(have.get("systems", [])) | set(spec.systems)
        want["systems"] = [s for s in SYSTEMS if s in union]
    _atomic_write(path, json.dumps(want, indent=2) + "\n")


# --------------------------------------------------------------------------------------------
# Summary, figures, MDP against SUMO
# --------------------------------------------------------------------------------------------


def _num(v: str) -> float:
    try:
        if v in ("True", "False"):
            return float(v == "True")
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _table(rows: list[dict[str, str]]) -> dict[str, Any]:
    """Per system: index -> row (status ok)."""
    out: dict[str, dict[int, dict[str, str]]] = {}
    for r in rows:
        out.setdefault(r["system"], {})[int(r["index"])] = r
    return out


def mdp_metrics(suite_name: str, policy: str | None, indices: list[int]) -> dict[str, dict]:
    """Core (MDP) metrics of ``none``, ``siren`` and the policy on the suite's scenarios."""
    from dqjl_marl.policies import make_policy, rollout
    from dqjl_marl.suites import load_suite
    from dqjl_marl.train.resolve import resolve_policy

    suite = load_suite(suite_name)
    params = suite.params()
    state = suite.build(indices, params=params)
    pols: dict[str, Any] = {"none": make_policy("none"), "siren": make_policy("siren")}
    if policy:
        pols["rl"] = resolve_policy(policy)
    out = {}
    for name, pol in pols.items():
        _final, m, _ = rollout(params, pol, state)
        out[name] = {int(i): {k: float(m[k][j]) for k in ("emv_passing_time", "clear_time",
                                                         "collided", "n_instructed")}
                     for j, i in enumerate(indices)}
    return out


def summarize(out: str | Path, with_mdp: bool = True) -> dict[str, Any]:
    """Write ``summary.json``, ``summary.md``, the figures and ``mdp_vs_sumo.csv`` into ``out``."""
    out = Path(out)
    study = json.loads((out / "study.json").read_text())
    rows = read_rows(out / "episodes.csv")
    ok = [r for r in rows if r["status"] == "ok"]
    failed = [r for r in rows if r["status"] != "ok"]
    by = _table(ok)
    from dqjl_marl.sumo.systems import SYSTEMS

    systems = [s for s in SYSTEMS if s in by]
    cells = sorted({(_num(r["spacing"]), _num(r["v_b"])) for r in rows})
    per_cell: dict[str, dict[str, Any]] = {}
    for s in systems:
        per_cell[s] = {}
        for sp, vb in cells:
            vals = [_num(r["emv_passing_time"]) for r in by[s].values()
                    if _num(r["spacing"]) == sp and _num(r["v_b"]) == vb]
            m, h, n = mean_ci(np.array(vals))
            per_cell[s][f"{sp:g}/{vb:g}"] = {"spacing": sp, "v_b": vb, "mean": m, "ci95": h,
                                            "n": n}
    reductions: dict[str, dict[str, Any]] = {}
    if "siren" in by:
        base = by["siren"]
        for s in systems:
            if s == "siren":
                continue
            reductions[s] = {}
            for sp, vb in cells:
                idx = [i for i, r in base.items() if _num(r["spacing"]) == sp
                       and _num(r["v_b"]) == vb and i in by[s]]
                b = np.array([_num(base[i]["emv_passing_time"]) for i in idx])
                c = np.array([_num(by[s][i]["emv_passing_time"]) for i in idx])
                red, h, n = paired_reduction(b, c)
                reductions[s][f"{sp:g}/{vb:g}"] = {"spacing": sp, "v_b": vb, "reduction_pct": red,
                                                  "ci95": h, "n": n}
            allidx = [i for i in base if i in by[s]]
            red, h, n = paired_reduction(
                np.array([_num(base[i]["emv_passing_time"]) for i in allidx]),
                np.array([_num(by[s][i]["emv_passing_time"]) for i in allidx]))
            reductions[s]["all"] = {"reduction_pct": red, "ci95": h, "n": n}
    ref_key = f"{REFERENCE['spacing']:g}/{REFERENCE['v_b']:g}"
    reference = {
        "cell": REFERENCE,
        "passing_time": {s: per_cell[s].get(ref_key) for s in systems},
        "reduction_vs_siren": {s: reductions.get(s, {}).get(ref_key) for s in reductions},
    }
    totals = {}
    for s in systems:
        r_s = list(by[s].values())
        totals[s] = {
            "episodes": len(r_s),
            "emv_passing_time": mean_ci(np.array([_num(r["emv_passing_time"]) for r in r_s])),
            "clear_time": mean_ci(np.array([_num(r["clear_time"]) for r in r_s])),
            "collision_rate": float(np.mean([_num(r["collided"]) for r in r_s])) if r_s else 0,
            "blocked_rate": float(np.mean([not np.isfinite(_num(r["emv_passing_time"]))
                                           for r in r_s])) if r_s else 0,
            "emergency_brake_rate": float(np.mean([_num(r["n_emergency_brakes"]) > 0
                                                   for r in r_s])) if r_s else 0,
            "n_instructed": mean_ci(np.array([_num(r["n_instructed"]) for r in r_s])),
            "wall_s_median": float(np.median([_num(r["wall_s"]) for r in r_s])) if r_s else 0,
        }
    seeds = sorted({int(r["seed"]) for r in rows})
    summary = {
        "study": study,
        "sumo_version": sorted({r["sumo_version"] for r in ok}) or [study.get("sumo_version")],
        "backend": sorted({r["backend"] for r in ok}),
        "seeds": {"first": seeds[0] if seeds else None, "last": seeds[-1] if seeds else None,
                  "count": len(seeds), "rule": "scenario i of the suite has seed suite.seed + i;"
                  " SUMO --seed = episode_key mod (2^31 - 1)"},
        "policy": study.get("policy"),
        "episodes_ok": len(ok),
        "episodes_failed": len(failed),
        "failed": [{"index": r["index"], "system": r["system"], "error": r["error"]}
                   for r in failed],
        "totals": totals,
        "passing_time_per_cell": per_cell,
        "reduction_vs_siren": reductions,
        "reference_cell": reference,
    }
    if with_mdp:
        idx = sorted({int(r["index"]) for r in ok})
        if idx:
            summary["mdp_vs_sumo"] = _mdp_vs_sumo(out, study, by, idx)
    _atomic_write(out / "summary.json", json.dumps(summary, indent=2, default=_json) + "\n")
    _atomic_write(out / "summary.md", _markdown(summary))
    _atomic_write(out / "cells.csv", _cells_csv(per_cell, reductions))
    with contextlib.suppress(ImportError):
        plot_sensitivity(per_cell, out / "sensitivity.png")
        if reductions:
            plot_heatmap(reductions, out / "heatmap.png")
    return summary


def _cells_csv(per_cell: dict[str, dict], reductions: dict[str, dict]) -> str:
    """One row per (system, cell): mean passing time with CI, reduction against siren with CI."""
    lines = ["system,spacing,v_b,n,emv_passing_time_mean,emv_passing_time_ci95,"
             "reduction_vs_siren_pct,reduction_ci95"]
    for s, cells in per_cell.items():
        for key, c in sorted(cells.items(), key=lambda kv: (kv[1]["spacing"], kv[1]["v_b"])):
            r = reductions.get(s, {}).get(key, {})
            lines.append(
                f"{s},{c['spacing']:g},{c['v_b']:g},{c['n']},{c['mean']:.4f},{c['ci95']:.4f},"
                f"{r.get('reduction_pct', math.nan):.4f},{r.get('ci95', math.nan):.4f}")
    return "\n".join(lines) + "\n"


def _json(o: Any) -> Any:
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _mdp_vs_sumo(out: Path, study: dict, by: dict, idx: list[int]) -> list[dict[str, Any]]:
    core = mdp_metrics(study["suite"], study.get("policy"), idx)
    pairs = [("none", "none"), ("siren", "siren"), ("rl", "rl_replay"), ("rl", "rl_closed_loop")]
    table = []
    lines = ["index,mdp_policy,sumo_system,mdp_emv_passing_time,sumo_emv_passing_time,"
             "mdp_clear_time,sumo_clear_time,mdp_collided,sumo_collided"]
    for core_name, sys_name in pairs:
        if core_name not in core or sys_name not in by:
            continue
        common = [i for i in idx if i in by[sys_name]]
        mp_ = np.array([core[core_name][i]["emv_passing_time"] for i in common])
        sp_ = np.array([_num(by[sys_name][i]["emv_passing_time"]) for i in common])
        mc = np.array([core[core_name][i]["clear_time"] for i in common])
        sc = np.array([_num(by[sys_name][i]["clear_time"]) for i in common])
        mcol = np.array([core[core_name][i]["collided"] for i in common])
        scol = np.array([_num(by[sys_name][i]["collided"]) for i in common])
        for j, i in enumerate(common):
            lines.append(f"{i},{core_name},{sys_name},{mp_[j]:.4f},{sp_[j]:.4f},{mc[j]:.4f},"
                         f"{sc[j]:.4f},{int(mcol[j])},{int(scol[j])}")
        table.append({
            "mdp_policy": core_name, "sumo_system": sys_name, "n": len(common),
            "mdp_emv_passing_time": mean_ci(mp_), "sumo_emv_passing_time": mean_ci(sp_),
            "mdp_clear_time": mean_ci(mc), "sumo_clear_time": mean_ci(sc),
            "mdp_clear_rate": float(np.isfinite(mc).mean()),
            "sumo_clear_rate": float(np.isfinite(sc).mean()),
            "mdp_collision_rate": float(mcol.mean()), "sumo_collision_rate": float(scol.mean()),
            "passing_time_diff_mean": float(np.nanmean(sp_ - mp_)),
        })
    _atomic_write(out / "mdp_vs_sumo.csv", "\n".join(lines) + "\n")
    return table


def _fmt(mci: Any) -> str:
    if mci is None:
        return "-"
    m, h, n = (mci["mean"], mci["ci95"], mci["n"]) if isinstance(mci, dict) else mci
    return format_mean_ci(m, h, 2, n=n)


def _markdown(s: dict[str, Any]) -> str:
    st = s["study"]
    lines = [
        f"# SUMO sensitivity study: suite `{st['suite']}`", "",
        f"- SUMO {', '.join(map(str, s['sumo_version']))}, backend {', '.join(s['backend'])}",
        f"- policy for the RL systems: `{s['policy']}`",
        f"- seeds: {s['seeds']['count']} scenarios, seeds {s['seeds']['first']}.."
        f"{s['seeds']['last']} ({s['seeds']['rule']})",
        f"- episodes: {s['episodes_ok']} ok, {s['episodes_failed']} failed", "",
        "## All scenarios", "",
        "| system | EMV passing time [s] | clear time [s] | collision rate | "
        "emergency-brake rate | EMV blocked | vehicles instructed |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, t in s["totals"].items():
        lines.append(f"| {name} | {_fmt(t['emv_passing_time'])} | {_fmt(t['clear_time'])} | "
                     f"{t['collision_rate']:.3f} | {t['emergency_brake_rate']:.3f} | "
                     f"{t['blocked_rate']:.3f} | "
                     f"{_fmt(t['n_instructed'])} |")
    lines += ["", "## Reduction of EMV passing time against siren (all scenarios)", "",
              "| system | reduction [%] |", "|---|---|"]
    for name, r in s["reduction_vs_siren"].items():
        a = r["all"]
        lines.append(f"| {name} | {a['reduction_pct']:.2f} ± {a['ci95']:.2f} (n={a['n']}) |")
    ref = s["reference_cell"]
    lines += ["", f"## Reference cell: v_b = {ref['cell']['v_b']} m/s, "
              f"{ref['cell']['spacing']} m/veh (the paper: {ref['cell']['paper_reduction_pct']}%"
              " for its RL system against siren)", "",
              "| system | EMV passing time [s] | reduction vs siren [%] |", "|---|---|---|"]
    for name, pt in ref["passing_time"].items():
        red = ref["reduction_vs_siren"].get(name)
        red_s = (f"{red['reduction_pct']:.2f} ± {red['ci95']:.2f}" if red and
                 np.isfinite(red["reduction_pct"]) else "-")
        lines.append(f"| {name} | {_fmt(pt)} | {red_s} |")
    if s.get("mdp_vs_sumo"):
        lines += ["", "## MDP (core) against SUMO on the same scenarios", "",
                  "| MDP policy | SUMO system | n | EMV passing MDP [s] | EMV passing SUMO [s] | "
                  "clear MDP [s] | clear SUMO [s] | cleared MDP/SUMO | collisions MDP/SUMO |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in s["mdp_vs_sumo"]:
            lines.append(
                f"| {r['mdp_policy']} | {r['sumo_system']} | {r['n']} | "
                f"{_fmt(r['mdp_emv_passing_time'])} | {_fmt(r['sumo_emv_passing_time'])} | "
                f"{_fmt(r['mdp_clear_time'])} | {_fmt(r['sumo_clear_time'])} | "
                f"{r['mdp_clear_rate']:.2f}/{r['sumo_clear_rate']:.2f} | "
                f"{r['mdp_collision_rate']:.3f}/{r['sumo_collision_rate']:.3f} |")
    if s["failed"]:
        lines += ["", "## Failed episodes", ""]
        lines += [f"- {f['index']} / {f['system']}: {f['error']}" for f in s["failed"][:50]]
    return "\n".join(lines) + "\n"


def plot_sensitivity(per_cell: dict[str, dict[str, Any]], path: Path) -> None:
    """EMV passing time against spacing, one line per background speed, one panel per system."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    systems = list(per_cell)
    if not systems:
        return
    fig, axes = plt.subplots(1, len(systems), figsize=(3.6 * len(systems), 3.4), sharey=True,
                             squeeze=False)
    speeds = sorted({c["v_b"] for s in systems for c in per_cell[s].values()})
    cmap = plt.get_cmap("viridis")
    for ax, s in zip(axes[0], systems, strict=True):
        for j, vb in enumerate(speeds):
            cs = sorted((c for c in per_cell[s].values() if c["v_b"] == vb),
                        key=lambda c: c["spacing"])
            x = [c["spacing"] for c in cs]
            y = np.array([c["mean"] for c in cs])
            e = np.nan_to_num(np.array([c["ci95"] for c in cs]))
            col = cmap(j / max(len(speeds) - 1, 1))
            ax.plot(x, y, "o-", ms=3, color=col, label=f"{vb:g} m/s")
            ax.fill_between(x, y - e, y + e, color=col, alpha=0.15)
        ax.set_title(s)
        ax.set_xlabel("spacing [m/veh]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("EMV passing time [s]")
    axes[0][-1].legend(title="v_b", fontsize=7, title_fontsize=7)
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=120), mkdir=False)
    plt.close(fig)


def plot_heatmap(reductions: dict[str, dict[str, Any]], path: Path) -> None:
    """Reduction [%] of EMV passing time against siren per (spacing, v_b) cell, with 95% CIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # "none" (nobody yields) dwarfs every other colour scale; show it only when it is alone.
    systems = [s for s in reductions if s != "none"] or list(reductions)
    cells = [c for c in reductions[systems[0]].values() if "spacing" in c]
    sps = sorted({c["spacing"] for c in cells})
    vbs = sorted({c["v_b"] for c in cells})
    fig, axes = plt.subplots(1, len(systems), figsize=(4.6 * len(systems), 4.0), squeeze=False)
    for ax, s in zip(axes[0], systems, strict=True):
        lim = max([abs(c["reduction_pct"]) for c in reductions[s].values()
                   if "spacing" in c and np.isfinite(c["reduction_pct"])] or [1.0])
        grid = np.full((len(vbs), len(sps)), np.nan)
        ci = np.full_like(grid, np.nan)
        for c in reductions[s].values():
            if "spacing" in c:
                grid[vbs.index(c["v_b"]), sps.index(c["spacing"])] = c["reduction_pct"]
                ci[vbs.index(c["v_b"]), sps.index(c["spacing"])] = c["ci95"]
        im = ax.imshow(grid, origin="lower", cmap="RdBu", vmin=-lim, vmax=lim, aspect="auto")
        for i in range(len(vbs)):
            for j in range(len(sps)):
                if np.isfinite(grid[i, j]):
                    ax.text(j, i, f"{grid[i, j]:.0f}\n±{ci[i, j]:.0f}", ha="center",
                            va="center", fontsize=6)
        ax.set_xticks(range(len(sps)), [f"{v:g}" for v in sps], fontsize=7)
        ax.set_yticks(range(len(vbs)), [f"{v:g}" for v in vbs], fontsize=7)
        ax.set_xlabel("spacing [m/veh]")
        ax.set_ylabel("v_b [m/s]")
        ax.set_title(f"{s}: reduction vs siren [%]", fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    write_atomic(path, lambda tmp: fig.savefig(tmp, dpi=120), mkdir=False)
    plt.close(fig)
