"""``dqjl reproduce``'s train stage trains every learner in-process through the registry, with
the one skip/resume rule of the run layer (dqjl_marl.runs.run_state): a finished run is
skipped, a checkpointed one resumed, a started one set aside and trained afresh."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import yaml

from dqjl_marl import runs
from dqjl_marl.experiments import reproduce as rp
from dqjl_marl.train import registry

IQL = {"episodes": 4, "eval_episodes": 4, "learning_starts": 32, "checkpoint_every": 2}


def _no_subprocess(*a, **k):
    raise AssertionError("training started a subprocess")


@pytest.fixture(scope="module")
def iql_run(tmp_path_factory) -> Path:
    """A multi-agent learner trained by the train stage of a profile (no other runs)."""
    base = tmp_path_factory.mktemp("repro_train")
    data = yaml.safe_load(rp.profile_path("tiny").read_text())
    data["centralized"]["variants"] = []
    data["best"] = []
    data["decentralized"] = [{"recipe": "marl_iql", "seeds": [0], "overrides": IQL}]
    path = base / "profile.yaml"
    path.write_text(yaml.safe_dump(data))
    mp = pytest.MonkeyPatch()
    mp.setattr(subprocess.Popen, "__init__", _no_subprocess)  # (subprocess.run, ...)
    try:
        markers = rp.run_reproduce(path, base / "out", workers=1, stages=["train"],
                                   log=lambda m: None)
    finally:
        mp.undo()
    run = Path(markers["train"]["outputs"]["learners"][0])
    assert run == (base / "out" / "train" / "learners" / "marl_iql__s0").resolve()
    return run


def test_reproduce_trains_a_multi_agent_learner_in_process(iql_run: Path):
    assert runs.is_complete(iql_run)
    assert runs.run_identity(iql_run)["algorithm"] == "iql"
    assert runs.read_eval(iql_run)["policies"]  # the final evaluation of every trainer
    assert not list(iql_run.parent.glob("*.done.json"))  # one completeness rule: summary.json
    assert (iql_run.parent / "learning_curves.png").is_file()


def _job(run: Path, **ov):
    return rp.learner_job("marl_iql", 0, {**IQL, **ov}, str(run))


def test_finished_run_is_skipped(iql_run: Path, monkeypatch):
    def no_training(*a, **k):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(registry, "train", no_training)
    monkeypatch.setattr(registry, "resume", no_training)
    summary = _job(iql_run)
    assert summary["skipped"] and summary["episodes"] >= IQL["episodes"]


def test_partial_runs_resume_or_start_afresh(iql_run: Path, tmp_path):
    ref_eval = (iql_run / "eval.json").read_text()
    # Killed after its last checkpoint (no summary yet): resumed, the same final evaluation.
    killed = tmp_path / "killed"
    import shutil

    shutil.copytree(iql_run, killed)
    (killed / "summary.json").unlink()
    (killed / "eval.json").unlink()
    assert runs.run_state(killed, IQL["episodes"]) == "resumable"
    summary = _job(killed)
    assert summary["complete"] and not summary.get("skipped")
    assert (killed / "eval.json").read_text() == ref_eval.replace(iql_run.name, killed.name)
    # A larger budget: the finished run is continued to it.
    budget = summary["episodes"] + 2  # (a batched trainer may end past its budget)
    more = _job(killed, episodes=budget)
    assert more["complete"] and more["episodes"] >= budget
    assert json.loads((killed / "resumes.json").read_text())[-1]["changed"]["episodes"] == [
        IQL["episodes"], budget]
    # Started, never checkpointed: set aside, trained afresh to the same numbers.
    started = tmp_path / "started"
    started.mkdir()
    shutil.copy(iql_run / "config.yaml", started / "config.yaml")
    (started / "metrics.csv").write_text("kind\n")
    assert runs.run_state(started, IQL["episodes"]) == "partial"
    assert _job(started)["complete"]
    assert len(list(tmp_path.glob("started.partial-*"))) == 1
    assert (started / "eval.json").read_text() == ref_eval.replace(iql_run.name, started.name)
