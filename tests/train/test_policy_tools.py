"""load_policy, yield-indicator and the variant comparison on tiny smoke runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dqjl_marl import core
from dqjl_marl.cli import app
from dqjl_marl.policies import Policy, rollout
from dqjl_marl.train.policy import load_policy


def test_load_policy(smoke_run):
    pol = load_policy(smoke_run)
    assert isinstance(pol, Policy)
    assert pol.name == f"ddqn@{smoke_run.name}"
    params = core.make_params("paper")
    state = core.sample(params, core.keys_from_seeds(np.arange(16)))
    for _ in range(30):
        instr = pol(state, params)
        assert instr.shape == state.x.shape and instr.dtype == bool
        assert (instr.sum(axis=1) <= 1).all()
        assert not (instr & ~core.observation.action_mask(state)[:, :-1]).any()
        state, _ = core.step(state, instr, params)
    _, m, _ = rollout(params, load_policy(smoke_run, "last"), state)
    assert m["return"].shape == (16,)


def test_load_policy_errors(tmp_path, smoke_run):
    with pytest.raises(ValueError, match="not a training run folder"):
        load_policy(tmp_path)
    with pytest.raises(ValueError, match="run folder not found"):
        load_policy(tmp_path / "nope")
    with pytest.raises(ValueError, match="valid: best, last"):
        load_policy(smoke_run, "worst")


def test_yield_indicator_cli(smoke_run, tmp_path):
    out = tmp_path / "tstar.json"
    res = CliRunner().invoke(app, ["yield-indicator", "--run", str(smoke_run), "--n", "12",
                                   "--v-b", "5", "--seed", "0", "--out", str(out)])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert len(data["T_star"]) == 12 == len(data["vehicles"])
    for v, t in zip(data["vehicles"], data["T_star"], strict=True):
        assert v["instruction_step"] == t
        assert v["instruction_time_s"] == (-1 if t < 0 else pytest.approx(t * data["dt"]))
        assert {"slot", "lane", "x", "length"} <= set(v)
    assert "emv_passing_time" in data["metrics"]
    # an exact scenario file
    scen = tmp_path / "scen.json"
    scen.write_text(json.dumps(data["scenario"]))
    res = CliRunner().invoke(app, ["yield-indicator", "--run", str(smoke_run),
                                   "--scenario", str(scen)])
    assert res.exit_code == 0, res.output
    assert len(json.loads(res.output)["T_star"]) == 12
    res = CliRunner().invoke(app, ["yield-indicator", "--run", str(tmp_path)])
    assert res.exit_code == 2


def test_variants_command_skips_finished_runs(tmp_path):
    out = tmp_path / "cmp"
    args = ["variants", "--recipe", "paper", "--seeds", "0", "--variants", "dqn,dueling",
            "--episodes", "3", "--out", str(out), "--set", "eval_episodes=4",
            "--set", "buffer_size=256", "--set", "batch_size=16", "--set", "learning_starts=16"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert (out / "comparison.png").is_file() and (out / "table.md").is_file()
    assert "Dueling DQN" in (out / "table.md").read_text()
    stamp = (out / "paper__dqn__s0" / "summary.json").stat().st_mtime_ns
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert (out / "paper__dqn__s0" / "summary.json").stat().st_mtime_ns == stamp
    (out / "table.md").unlink()
    res = CliRunner().invoke(app, ["variants", "--summarize-only", "--seeds", "0", "--out",
                                   str(out)])
    assert res.exit_code == 0, res.output
    assert "DQN" in (out / "table.md").read_text()


def test_a_policy_spec_picks_the_runs_last_checkpoint(smoke_run, tmp_path):
    """``RUN:checkpoint=last`` resolves, fingerprints and labels the run's ``last.pt``: with
    ``best.pt`` broken, the plain folder fails and the spec with ``last`` evaluates."""
    import hashlib
    import shutil

    from dqjl_marl.config import ConfigError
    from dqjl_marl.experiments.evaluate import checkpoint_path, policy_label
    from dqjl_marl.train.resolve import check_policy_spec, resolve_policy

    run = tmp_path / "run"
    shutil.copytree(smoke_run, run)
    (run / "checkpoints" / "best.pt").write_bytes(b"\x00garbage" * 100)
    spec = f"{run}:checkpoint=last"
    check_policy_spec(spec)
    assert checkpoint_path(spec) == run / "checkpoints" / "last.pt"
    assert checkpoint_path(str(run)) == run / "checkpoints" / "best.pt"
    assert policy_label(spec) == "run:checkpoint=last" and policy_label(str(run)) == "run"
    assert isinstance(resolve_policy(spec), Policy)
    res = CliRunner().invoke(app, ["evaluate", "-p", spec, "-s", "smoke_grid", "-w", "1",
                                   "--no-progress", "-o", str(tmp_path / "ev")])
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "ev" / "summary.json").read_text())["meta"]
    assert meta["policy"] == "run:checkpoint=last"
    last = (run / "checkpoints" / "last.pt").read_bytes()
    assert meta["policy_checkpoint_sha256"] == hashlib.sha256(last).hexdigest()
    res = CliRunner().invoke(app, ["evaluate", "-p", str(run), "-s", "smoke_grid", "-w", "1",
                                   "--no-progress", "-o", str(tmp_path / "ev_best")])
    assert res.exit_code != 0 and "best.pt" in res.output
    with pytest.raises(ConfigError, match=r"'worst'.*valid: best, last"):
        check_policy_spec(f"{run}:checkpoint=worst")
    with pytest.raises(ConfigError, match=r"'n_samples'.*only checkpoint=best\|last"):
        resolve_policy(f"{run}:n_samples=4")


def test_a_registry_name_with_options_wins_over_a_folder_of_that_name(tmp_path, monkeypatch):
    from dqjl_marl.policies.planner import Planner
    from dqjl_marl.train.resolve import resolve_policy, run_spec

    monkeypatch.chdir(tmp_path)
    (tmp_path / "planner").mkdir()
    assert run_spec("planner") is None and run_spec("planner:n_samples=2") is None
    pol = resolve_policy("planner:n_samples=2")
    assert isinstance(pol, Planner) and pol.n_samples == 2
