"""The run-folder contract (dqjl_marl/runs.py): the one skip/resume rule, identities read from
config.yaml for every algorithm, and the statistics record, old forms included."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from dqjl_marl import core, runs
from dqjl_marl.experiments.learner_runs import run_label


def _run(tmp_path, name="run", config=None, summary=None, last=False, metrics=True):
    d = tmp_path / name
    d.mkdir()
    (d / "config.yaml").write_text(yaml.safe_dump(config or {"variant": "ddqn", "seed": 0}))
    if metrics:
        (d / "metrics.csv").write_text("kind,episode\n")
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    if last:
        (d / "checkpoints").mkdir()
        (d / "checkpoints" / "last.pt").write_bytes(b"x")
    return d


def test_run_state_is_the_one_rule(tmp_path):
    assert runs.run_state(tmp_path / "nothing") == "new"
    done = _run(tmp_path, "done", summary={"complete": True, "episodes": 8}, last=True)
    assert runs.run_state(done) == runs.run_state(done, 8) == "complete"
    assert runs.run_state(done, 12) == "resumable"  # a larger budget: continue it
    killed = _run(tmp_path, "killed", summary=None, last=True)
    assert runs.run_state(killed, 8) == "resumable"
    diverged = _run(tmp_path, "diverged", summary={"complete": False, "failed": "x"}, last=True)
    assert runs.run_state(diverged, 8) == "resumable"
    started = _run(tmp_path, "started")
    assert runs.run_state(started, 8) == "partial"
    assert set(runs.RUN_STATES) == {"new", "complete", "resumable", "partial"}


@pytest.mark.parametrize("config, algorithm", [
    ({"recipe": "paper", "variant": "ddqn", "seed": 1}, "ddqn"),
    ({"recipe": "marl", "learner": "qmix", "seed": 2}, "qmix"),
    ({"recipe": "best", "algorithm": "dqfd", "scenario": "realistic", "seed": 3}, "dqfd"),
    ({"recipe": "best", "algorithm": "marl_dqfd", "scenario": "paper", "seed": 4}, "marl_dqfd"),
])
def test_identity_names_every_algorithm(tmp_path, config, algorithm):
    run = _run(tmp_path, config=config)
    ident = runs.run_identity(run)
    assert ident["algorithm"] == algorithm and ident["seed"] == config["seed"]
    assert run_label(config) == f"{config['recipe']}/{algorithm}"


def test_centralized_flag_of_the_learning_recipes(tmp_path):
    from dqjl_marl.experiments.learner_runs import Run

    def run(cfg):
        return Run(tmp_path, "r", run_label(cfg), 0, cfg, {}, {})

    assert run({"recipe": "best", "algorithm": "dqfd"}).centralized
    assert not run({"recipe": "best", "algorithm": "marl_dqfd"}).centralized
    assert run({"recipe": "paper", "variant": "dqn"}).centralized
    assert not run({"recipe": "marl", "learner": "iql"}).centralized


def test_stat_record_is_core_mean_ci():
    x = np.array([1.0, 2.0, np.nan, 4.0])
    m, ci, n = core.mean_ci(x)
    assert runs.stat_record(x) == {"mean": m, "ci": ci, "n": n}
    b, c = np.array([10.0, 12.0, 8.0]), np.array([9.0, 10.0, 8.0])
    red, rci, rn = core.paired_reduction(b, c)
    assert runs.reduction_record(b, c) == {"mean": red, "ci": rci, "n": rn}


def test_old_result_files_read_as_new():
    """An eval.json and a SUMO summary.json written before the records were unified."""
    old_eval = {"model": "m", "policies": {"m": {
        "return": {"mean": -300.0, "ci95": 12.5, "n": 8},
        "emv_time_reduction_vs_siren_pct": {"mean": 5.0, "ci95": 1.0, "n": 8}}}}
    new = runs.upgrade_keys(old_eval)["policies"]["m"]
    assert new["return"] == {"mean": -300.0, "ci": 12.5, "n": 8}
    assert new[runs.REDUCTION_KEY] == {"mean": 5.0, "ci": 1.0, "n": 8}
    old_sumo = {"reduction_vs_siren": {"rl_replay": {"all": {"reduction_pct": 3.0, "ci95": 2.0,
                                                             "n": 5}}},
                "totals": {"siren": {"emv_passing_time": [20.0, 1.5, 5]}}}
    s = runs.upgrade_keys(old_sumo)
    assert s[runs.REDUCTION_KEY]["rl_replay"]["all"] == {"mean": 3.0, "ci": 2.0, "n": 5}
    assert runs.read_stat(s["totals"]["siren"]["emv_passing_time"]) == (20.0, 1.5, 5)
    assert runs.read_stat({"reduction_pct": 3.0, "ci95": 2.0, "n": 5}) == (3.0, 2.0, 5)
    assert runs.read_stat(None) is None
    st = runs.read_stat({"mean": 1.0, "ci": None, "n": 1})
    assert st.mean == 1.0 and math.isnan(st.ci) and st.n == 1


def test_read_eval_upgrades_an_old_file(tmp_path):
    run = _run(tmp_path)
    (run / "eval.json").write_text(json.dumps(
        {"model": "m", "policies": {"m": {"collided": {"mean": 0.0, "ci95": 0.0, "n": 4}}}}))
    assert runs.read_eval(run)["policies"]["m"]["collided"] == {"mean": 0.0, "ci": 0.0, "n": 4}
