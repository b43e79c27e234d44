"""How the episodes of a SUMO study run: one worker entry point (:class:`_EpisodeRunner`)
shared by this module's pool of spawned SUMO processes (:func:`run_with_pool`, which kills
and retries hung episodes) and the common executor
(:func:`dqjl_marl.experiments.sensitivity.run_with_executor`, Ray tasks)."""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import sys
import time
import traceback
from collections import deque
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.experiments.sensitivity_store import (
    KEY_COLS,
    METRIC_COLS,
    _Appender,
    _failed_row,
    _Task,
)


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


def run_with_pool(wspec: dict[str, Any], queue: deque, replay: dict, csv_path: Path,
                  items: list[dict], workers: int, timeout_s: float, retries: int,
                  faults: dict[str, str], bar: Any) -> None:
    """Run the queued episodes on this module's own pool of ``workers`` spawned SUMO processes.

    Why not :mod:`dqjl_marl.experiments.executor`: its local process pool cannot stop a unit
    that hangs (a ``concurrent.futures`` worker cannot be killed without breaking the pool),
    and a SUMO episode can hang. Here a worker past ``timeout_s`` is killed and replaced, its
    episode retried (``retries`` times) and then recorded as failed, and the other workers keep
    their loaded SUMO. The Ray executor can cancel a task, so ``--executor ray`` goes through
    the common executor (``sensitivity.run_with_executor``).
    """
    writer = _Appender(csv_path)
    ctx = mp.get_context("spawn")
    pool: list[_Worker] = []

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
                pool.append(_Worker(ctx, wspec, faults))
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
