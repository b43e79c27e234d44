"""Fault injection: training, evaluation, the SUMO study and ``reproduce`` are SIGKILLed at
random points (after the k-th metrics row, inside a checkpoint write between the temporary file
and the rename, before or after the k-th evaluation shard or SUMO row, ...), then resumed until
they finish; the results must equal an uninterrupted run's, with nothing lost or duplicated.

Each attempt runs in a forked child of the test process (torch and the package are already
imported there, so an attempt costs its work only) that kills itself with SIGKILL at the chosen
point: no ``finally`` block, flush or atexit handler runs, as with a real kill. The points come
from a seeded generator (``DQJL_FAULT_SEED`` to vary it; the seed is in every failure message).
Tiny budgets: the four tests take about 20-30 s together on 2 cores.
"""

from __future__ import annotations

import csv
import os
import random
import signal
import sys
import traceback
from collections.abc import Callable
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork (POSIX)")

SEED = int(os.environ.get("DQJL_FAULT_SEED", "14"))
HERE = Path(__file__).parent


def _kill_at(module: object, name: str, k: int, after: bool) -> None:
    """Wrap ``module.name`` so that its ``k``-th call (1-based) SIGKILLs this process, before
    the call or right after it returns."""
    fn = getattr(module, name)
    count = [0]

    def wrapper(*a, **kw):
        count[0] += 1
        if count[0] == k and not after:
            os.kill(os.getpid(), signal.SIGKILL)
        out = fn(*a, **kw)
        if count[0] == k and after:
            os.kill(os.getpid(), signal.SIGKILL)
        return out

    setattr(module, name, wrapper)


def _in_child(work: Callable[[], None], hooks: Callable[[], None]) -> str:
    """Run ``hooks(); work()`` in a forked child; ``"killed"``, ``"done"`` or ``"failed"``."""
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 0
        try:
            hooks()
            work()
        except BaseException:
            traceback.print_exc()
            code = 1
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        assert os.WTERMSIG(status) == signal.SIGKILL
        return "killed"
    return "done" if os.WEXITSTATUS(status) == 0 else "failed"


def _until_done(first: Callable[[], None], again: Callable[[], None],
                points: list[tuple[object, str, int, bool]], what: str) -> int:
    """Attempts with one kill point each, then one without; returns the number killed."""
    killed = 0
    for i, point in enumerate([*points, None]):
        def hooks(point=point):
            if point is not None:
                _kill_at(*point)

        res = _in_child(first if i == 0 else again, hooks)
        msg = f"{what}: attempt {i} ({point and point[1:]}), DQJL_FAULT_SEED={SEED}"
        assert res in ("killed", "done"), msg
        if res == "done":
            return killed
        killed += 1
    raise AssertionError(f"{what} never finished, DQJL_FAULT_SEED={SEED}")


def _rows(path: Path, drop: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    with path.open() as f:
        rows = list(csv.reader(f))
    keep = [j for j, c in enumerate(rows[0]) if not any(d in c for d in drop)]
    return [tuple(r[j] for j in keep) for r in rows]


# Training ---------------------------------------------------------------------------------
def test_training_killed_at_random_points_resumes_identically(tmp_path):
    import torch

    from dqjl_marl.train import central_dqn, updaters
    from dqjl_marl.train import checkpoint as ckpt
    from dqjl_marl.train.config import load_config

    cfg = load_config("paper_ddqn", {
        "episodes": 8, "buffer_size": 256, "batch_size": 16, "learning_starts": 16,
        "eval_episodes": 4, "checkpoint_every": 1, "progress": False, "eps_steps": 200,
        "loss_log_every": 5, "threads": 1,
    })
    ref, run = tmp_path / "ref" / "run", tmp_path / "killed" / "run"  # same name: same labels
    central_dqn.train(cfg, ref)

    rng = random.Random(SEED)
    points = [
        (central_dqn.MetricsLog, "episode", rng.randint(1, 3), True),  # before any checkpoint
        (ckpt.os, "replace", rng.randint(1, 4), False),  # mid-checkpoint: tmp written, no rename
        (updaters.FastUpdater, "update", rng.randint(20, 200), True),
        (central_dqn.MetricsLog, "loss", rng.randint(1, 10), True),
    ]
    rng.shuffle(points)

    def first():
        central_dqn.train(cfg, run)

    def again():
        if (run / "config.yaml").is_file():
            central_dqn.resume(run)
        else:  # killed before the folder held a run
            central_dqn.train(cfg, run)

    killed = _until_done(first, again, points, "training")
    assert killed >= 2, "the kill points should interrupt the run"
    assert _rows(run / "metrics.csv", ("wall_s",)) == _rows(ref / "metrics.csv", ("wall_s",))
    a, b = ckpt.load(run / "checkpoints" / "last.pt"), ckpt.load(ref / "checkpoints" / "last.pt")
    for k, v in b["model"].items():
        assert torch.equal(a["model"][k], v), k
    assert (run / "eval.json").read_text() == (ref / "eval.json").read_text()
    assert central_dqn.is_complete(run)


# Evaluation -------------------------------------------------------------------------------
def test_evaluation_killed_at_random_points_resumes_identically(tmp_path):
    from dqjl_marl.experiments import evaluate as ev

    kw = dict(suite_ref="smoke_grid", indices=list(range(8)), shard_size=1,
              workers=1, progress=False)
    ref = ev.evaluate("siren", out=tmp_path / "ref", **kw)
    rng = random.Random(SEED + 1)
    points = [
        (ev, "run_shard", rng.randint(1, 4), False),  # a shard computed, not written
        (ev.os, "fsync", rng.randint(2, 6), False),  # rows written, not yet synced
        (ev, "_rows_text", rng.randint(2, 8), True),  # between formatting and the write
    ]

    def work():
        ev.evaluate("siren", out=tmp_path / "run", **kw)

    assert _until_done(work, work, points, "evaluation") >= 2
    got = ev.read_episodes(tmp_path / "run" / "episodes.csv")
    assert sorted(r["index"] for r in got) == kw["indices"]  # nothing lost or duplicated
    key = lambda r: int(r[0])  # noqa: E731 - by scenario index
    assert sorted(_rows(tmp_path / "run" / "episodes.csv")[1:], key=key) == \
        sorted(_rows(tmp_path / "ref" / "episodes.csv")[1:], key=key)
    assert len(ref.rows) == len(got)
    assert ev.evaluate("siren", out=tmp_path / "run", **kw).computed_shards == 0


# The SUMO study ---------------------------------------------------------------------------
def test_sumo_study_killed_at_random_points_resumes_identically(tmp_path):
    pytest.importorskip("libsumo")
    from dqjl_marl.experiments import sensitivity as sens
    from dqjl_marl.experiments.executor import ProcessExecutor

    try:  # where the episode task and the row writer live
        from dqjl_marl.experiments import sumo_pool as pool
    except ImportError:  # pragma: no cover - before the study's split
        pool = sens

    class Inline(ProcessExecutor):  # the executor path, in this process (no SUMO workers)
        name = "inline"

    spec = sens.StudySpec(suite="smoke_grid", systems=("none", "siren"), policy=None,
                          backend="libsumo", indices=(0, 3, 6))

    def study(out):
        sens.run_study(spec, out, workers=1, progress=False, summarize_after=False,
                       executor=Inline(1))

    study(tmp_path / "ref")
    rng = random.Random(SEED + 2)
    points = [
        (pool._Appender, "write", rng.randint(1, 3), True),  # a row written
        # an episode done, not written (patched where the study's executor path looks it up)
        (sens if hasattr(sens, "run_episode_task") else pool, "run_episode_task",
         rng.randint(1, 3), True),
    ]
    assert _until_done(lambda: study(tmp_path / "run"), lambda: study(tmp_path / "run"),
                       points, "SUMO study") >= 2
    drop = ("wall", "time_s", "attempt")
    key = lambda r: r  # noqa: E731 - rows compare whole (sorted: completion order may differ)
    got = sorted(_rows(tmp_path / "run" / "episodes.csv", drop)[1:], key=key)
    want = sorted(_rows(tmp_path / "ref" / "episodes.csv", drop)[1:], key=key)
    assert got == want and len(got) == 6


# reproduce --------------------------------------------------------------------------------
def test_reproduce_killed_at_random_points_resumes_identically(tmp_path):
    from dqjl_marl.experiments import evaluate as ev
    from dqjl_marl.experiments import reproduce as rp
    from dqjl_marl.train import checkpoint as ckpt

    prof = rp.load_profile(HERE / "micro.yaml")

    def repro(out):
        rp.run_reproduce(prof, out, workers=1, stages=["train", "evaluate"], log=lambda m: None)

    repro(tmp_path / "ref")
    rng = random.Random(SEED + 3)
    points = [
        (ckpt, "save", rng.randint(1, 4), True),  # inside the train stage
        (ev, "run_shard", rng.randint(1, 8), False),  # inside the evaluate stage
    ]
    assert _until_done(lambda: repro(tmp_path / "run"), lambda: repro(tmp_path / "run"),
                       points, "reproduce") >= 2
    for f in sorted((tmp_path / "ref").rglob("*.csv")):
        g = tmp_path / "run" / f.relative_to(tmp_path / "ref")
        if f.name == "table.csv":  # wall times of the runs
            continue
        assert _rows(g, ("wall",)) == _rows(f, ("wall",)), f.relative_to(tmp_path / "ref")
