"""Executors: the process pool (default, unchanged results) and Ray give the same evaluations."""

from __future__ import annotations

import sys

import pytest

from dqjl_marl.experiments import evaluate as ev
from dqjl_marl.experiments.executor import (
    ProcessExecutor,
    TaskError,
    import_ray,
    make_executor,
)

SHARD = ("smoke_grid", None, "siren", None)


def _args(shards):
    return [(*SHARD, sh, sh[0]) for sh in shards]


def test_process_executor_inline_equals_pool():
    shards = [[0, 1, 2], [3, 4], [5, 6, 7]]
    inline = dict(ProcessExecutor(1).map(ev.run_shard, _args(shards)))
    pooled = dict(ProcessExecutor(2).map(ev.run_shard, _args(shards)))
    assert sorted(inline) == [0, 1, 2] == sorted(pooled)
    assert repr([inline[i] for i in range(3)]) == repr([pooled[i] for i in range(3)])


def test_process_executor_errors_raise_or_return():
    bad = [("no_such_suite", None, "siren", None, [0], 0)]
    with pytest.raises(Exception, match="unknown suite"):
        list(ProcessExecutor(1).map(ev.run_shard, bad))
    ((i, res),) = list(ProcessExecutor(1).map(ev.run_shard, bad, errors="return"))
    assert i == 0 and isinstance(res, TaskError) and "unknown suite" in res.message


def test_make_executor_validates():
    assert make_executor().name == "process"
    with pytest.raises(ValueError, match="executor 'dask' is invalid; valid: process, ray"):
        make_executor("dask")
    with pytest.raises(ValueError, match="--ray-address needs --executor ray"):
        make_executor("process", address="auto")
    with pytest.raises(ValueError, match="workers = 0 is invalid"):
        make_executor("process", workers=0)


def test_missing_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ImportError, match=r"dqjl_marl\[ray\]"):
        import_ray()


def test_executor_module_does_not_import_ray():
    import subprocess

    code = ("import sys, dqjl_marl.experiments.evaluate, dqjl_marl.experiments.reproduce;"
            "print('ray' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.fixture(scope="module")
def ray_executor():
    try:
        ray = import_ray()
    except ImportError as exc:
        pytest.skip(f"Ray is not installed: {exc}")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as exc:  # e.g. no shared memory in a sandbox
        pytest.skip(f"ray.init could not start a local Ray instance: {exc}")
    ex = make_executor("ray", workers=2)
    yield ex
    ray.shutdown()


def test_ray_evaluation_equals_process_pool(tmp_path, ray_executor):
    kw = {"workers": 2, "shard_size": 4, "progress": False}
    for policy in ("siren", "all_now"):
        a = ev.evaluate(policy, "smoke_grid", out=tmp_path / f"p_{policy}", **kw)
        b = ev.evaluate(policy, "smoke_grid", out=tmp_path / f"r_{policy}",
                        executor=ray_executor, **kw)
        assert b.computed_shards == 3
        assert repr(a.rows) == repr(b.rows)  # (NaN != NaN)
        assert repr(a.summary["overall"]) == repr(b.summary["overall"])
    # A failing unit yields a TaskError with the cause (errors="return").
    bad = [("no_such_suite", None, "siren", None, [0], 0)]
    ((_, res),) = list(ray_executor.map(ev.run_shard, bad, errors="return"))
    assert isinstance(res, TaskError) and "unknown suite" in res.message


def test_ray_small_study_equals_process_pool(tmp_path, ray_executor):
    """Training runs and SUMO episodes as Ray tasks give the process pool's results."""
    from dqjl_marl.experiments.sensitivity import StudySpec, read_rows, run_study
    from dqjl_marl.experiments.variants import run_comparison

    extra = {"num_envs": 4, "learning_starts": 32, "batch_size": 16, "eval_episodes": 4,
             "checkpoint_every": 4, "best_window": 4}
    for name, ex in (("p", "process"), ("r", ray_executor)):
        run_comparison("fast", [0], tmp_path / name / "train", episodes=6, workers=1,
                       variants=["ddqn", "dueling"], extra=extra, executor=ex)
        spec = StudySpec(suite="smoke_grid", systems=("none", "siren"), policy=None,
                         indices=(0, 3))
        run_study(spec, tmp_path / name / "sumo", workers=2, progress=False, executor=ex)
    def curve(name, v):  # metrics.csv without its wall-clock column
        import csv

        path = tmp_path / name / "train" / f"paper__{v}__s0" / "metrics.csv"
        with path.open(newline="") as fh:
            return [{k: x for k, x in r.items() if k != "wall_s"} for r in csv.DictReader(fh)]

    for v in ("ddqn", "dueling"):
        a, b = curve("p", v), curve("r", v)
        assert a == b and len(a) > 3, v

    def rows(name):
        out = read_rows(tmp_path / name / "sumo" / "episodes.csv")
        return sorted(({k: v for k, v in r.items() if k != "wall_s"} for r in out),
                      key=lambda r: (int(r["index"]), r["system"]))

    assert rows("p") == rows("r") and len(rows("r")) == 4
    assert all(r["status"] == "ok" for r in rows("r"))
