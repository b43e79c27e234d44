"""``dqjl learners`` (issue 6 item 4): curves, final table, marl-eval JSON, IQM and profiles."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from dqjl_marl.cli import app
from dqjl_marl.experiments import learners as L

HEAD = "kind,episode,env_step,update,return,length,clear_time,collided,epsilon,loss"


def fake_run(root: Path, name: str, cfg: dict, episodes: int = 30, wall: bool = True,
             seed_offset: float = 0.0) -> Path:
    """A run folder with config.yaml, metrics.csv (with or without wall_s) and summary.json."""
    run = root / name
    run.mkdir(parents=True)
    (run / "config.yaml").write_text(yaml.safe_dump(cfg))
    lines = [HEAD + (",wall_s" if wall else "")]
    step = 0
    for e in range(1, episodes + 1):
        step += 10 + e % 3
        ret = -2000 + 50 * e + seed_offset
        collided = int(e % 4 == 0)
        clear = "" if collided else f"{20 + e % 5}"
        row = f"episode,{e},{step},{step},{ret},10,{clear},{collided},0.5,"
        lines.append(row + (f",{0.01 * step:.3f}" if wall else ""))
        if e % 5 == 0:
            lines.append(f"update,{e},{step},{step},,,,,0.5,1.5" + ("," if wall else ""))
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    (run / "summary.json").write_text(json.dumps({"env_steps": step, "wall_s": 2.0 * step,
                                                  "episodes": episodes}))
    return run


@pytest.fixture()
def fake_runs(tmp_path) -> Path:
    root = tmp_path / "runs"
    for s in range(3):
        fake_run(root, f"paper__ddqn__s{s}", {"recipe": "paper", "variant": "ddqn", "seed": s},
                 wall=False, seed_offset=10 * s)
        fake_run(root, f"marl__iql__s{s}", {"recipe": "marl", "learner": "iql", "seed": s},
                 wall=True, seed_offset=-10 * s)
    (root / "paper__ddqn__s9.partial-x").mkdir()  # ignored
    return root


def fake_evaluate(calls: list):
    """Stands in for evaluate(): deterministic rows per policy name and rho."""

    def fn(spec, suite, out=None, workers=1, indices=None, progress=False, baseline=None,
           overrides=None):
        calls.append((spec, suite, str(out), overrides, baseline))
        rho = (overrides or {}).get("rho", 1.0)
        name = Path(spec).name
        bias = {"siren": 5.0, "none": 10.0}.get(name, 2.0 + (sum(map(ord, name)) % 7) / 10)
        rows = []
        for i in indices:
            rows.append({"index": i, "emv_passing_time": 20 + bias + i / rho,
                         "clear_time": math.nan if i % 3 == 0 else 25.0 + i,
                         "collided": name != "none" and i % 3 == 0,
                         "vehicle_delay": 1.0 + bias / 10, "return": -500.0 * bias + i})
        summary = {"overall": {}}
        return SimpleNamespace(rows=rows, summary=summary, out=Path(out))

    return fn


def test_load_and_group_runs_estimates_wall(fake_runs):
    runs = L.load_runs([str(fake_runs / "*")])
    groups = L.group_runs(runs)
    assert list(groups) == ["paper/ddqn", "marl/iql"]  # centralized first
    assert [r.seed for r in groups["paper/ddqn"]] == [0, 1, 2]
    est = {r.label: r.wall_estimated for r in runs}
    assert est == {"paper/ddqn": True, "marl/iql": False}
    r = groups["paper/ddqn"][0]
    # summary wall_s * env_step fraction: wall = 2 * env_step
    np.testing.assert_allclose(r.episodes["wall_s"], 2.0 * r.episodes["env_step"])
    with pytest.raises(FileNotFoundError, match="--runs"):
        L.load_runs([str(fake_runs / "nothing*")])


def test_curve_band_mean_and_ci():
    x = np.array([0.0, 10.0])
    band = L.curve_band([(x, np.array([0.0, 1.0])), (x, np.array([2.0, 3.0]))], points=3)
    np.testing.assert_allclose(band["x"], [0, 5, 10])
    np.testing.assert_allclose(band["mean"], [1, 1.5, 2])
    # two seeds: t(1) = 12.706, sd = sqrt(2), n = 2 -> 12.706
    np.testing.assert_allclose(band["ci"], 12.706, rtol=1e-6)
    y = L.nan_running_mean(np.array([1.0, np.nan, 3.0, 5.0]), 2)
    np.testing.assert_allclose(y, [1, 1, 3, 4])


def test_iqm_bootstrap_and_profile():
    a = np.arange(1.0, 9.0).reshape(2, 4)  # 8 values: drop 2 each end -> mean(3..6) = 4.5
    assert L.iqm(a) == pytest.approx(4.5)
    assert L.iqm(np.arange(10.0)) == pytest.approx(np.mean(np.arange(2, 8)))  # floor(2.5)
    point, ci = L.interval_estimate(a, L.iqm, reps=200)
    assert point == pytest.approx(4.5) and ci[0] <= ci[1]
    taus = np.linspace(0, 1, 21)
    prof = L.performance_profile(np.random.default_rng(0).random((5, 3)), taus)
    assert prof[0] <= 1 and np.all(np.diff(prof) <= 0)
    boots = L.stratified_bootstrap(a, 5, np.random.default_rng(1))
    for j in range(a.shape[1]):  # resampling stays inside each task's column
        assert set(boots[:, :, j].ravel()) <= set(a[:, j])


def test_compare_learners_with_fake_eval_and_rho_sweep(fake_runs, tmp_path):
    calls: list = []
    out = tmp_path / "out"
    res = L.compare_learners([fake_runs], out, rhos=[0.25, 1.0], episodes=6, reps=100,
                             evaluate_fn=fake_evaluate(calls))
    for f in ("learning_curves_steps.png", "learning_curves_wall.png", "table.md", "table.csv",
              "rho_heldout.png", "marl_eval.json", "marl_eval_training.json", "iqm.png",
              "performance_profile.png", "summary.md", "aggregates.json"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    # 2 rhos x (siren + none + 6 runs); overrides only where rho != 1; baseline = siren folder
    assert len(calls) == 16
    assert {c[3]["rho"] for c in calls if c[3]} == {0.25} and any(c[3] is None for c in calls)
    for spec, _, folder, ov, base in calls:
        rho = (ov or {}).get("rho", 1.0)
        want = f"siren__heldout__rho{rho}"
        assert (base is None) if spec == "siren" else str(base).endswith(want)
        assert folder.endswith(f"__heldout__rho{rho}")
    assert all("/evals/" in c[2] for c in calls)
    table = (out / "table.md").read_text()
    assert "paper/ddqn" in table and "marl/iql" in table and "siren" in table
    assert len(res.rows) == 8  # (2 learners + 2 rules) x 2 rhos
    row = next(r for r in res.rows if r["learner"] == "paper/ddqn" and r["rho"] == 1.0)
    assert row["seeds"] == 3 and len(row["return"]["per_seed"]) == 3
    assert row["collision_rate"]["mean"] == pytest.approx(2 / 6)
    assert any("wall time estimated" in n for n in res.notes)
    assert "estimated" in (out / "summary.md").read_text()

    for name in ("marl_eval", "marl_eval_training"):
        data = json.loads((out / f"{name}.json").read_text())
        assert L.check_marl_eval(data) == []
        tasks = data["dqjl"]
        assert set(tasks) == {"heldout_rho0.25", "heldout_rho1.0"}
        algos = tasks["heldout_rho1.0"]
        assert set(algos) == {"paper/ddqn", "marl/iql"}  # rules are references, not algorithms
        run = algos["marl/iql"]["seed_1"]
        assert list(run)[-1] == "absolute_metrics"
        assert isinstance(run["step_0"]["step_count"], int)
        assert isinstance(run["step_0"]["elapsed_time"], float)
        assert all(isinstance(v, list) for v in run["absolute_metrics"].values())
    full = json.loads((out / "marl_eval.json").read_text())["dqjl"]["heldout_rho1.0"]
    assert {"return", "emv_passing_time", "collision_rate", "clear_time", "vehicle_delay"} <= set(
        full["paper/ddqn"]["seed_0"]["absolute_metrics"])
    train = json.loads((out / "marl_eval_training.json").read_text())
    assert len(train["dqjl"]["heldout_rho1.0"]["paper/ddqn"]["seed_0"]) == 21  # 20 + absolute
    agg = json.loads((out / "aggregates.json").read_text())
    for m in ("return", "emv_passing_time", "collision_rate"):
        for st in agg["metrics"][m]["algorithms"].values():
            assert 0.0 <= st["iqm"] <= 1.0 and st["runs"] == 3
            assert np.all(np.diff(st["profile"]) <= 1e-12)


def test_check_marl_eval_finds_problems():
    step = {"step_count": 1, "return": [1.0]}
    good = {"e": {"t": {"a": {"seed_0": {"step_0": step, "absolute_metrics": {"return": [1.0]}}},
                        "b": {"seed_0": {"step_0": step, "absolute_metrics": {"return": [2.0]}}}}}}
    assert L.check_marl_eval(good) == []
    bad = json.loads(json.dumps(good))
    bad["e"]["t"]["b"]["seed_0"]["absolute_metrics"]["emv"] = [1.0]
    bad["e"]["t"]["b"]["seed_1"] = bad["e"]["t"]["b"]["seed_0"]
    assert len(L.check_marl_eval(bad)) >= 2


def test_rho_without_overrides_support_is_a_clear_error(fake_runs, tmp_path):
    def old_evaluate(spec, suite, out=None, workers=1, indices=None, progress=False,
                     baseline=None):
        raise AssertionError("not reached")

    assert not L.supports_overrides(old_evaluate)
    runs = L.load_runs([fake_runs])
    with pytest.raises(L.ConfigError, match="rho"):
        L.evaluate_all(runs, ["heldout"], [0.5], tmp_path, episodes=2, evaluate_fn=old_evaluate)
    with pytest.raises(ValueError, match="--rho"):
        L.parse_rhos("0.5,2")
    assert L.parse_rhos("0.25, 0.5,1") == [0.25, 0.5, 1.0]


def test_cli_no_eval_and_errors(fake_runs, tmp_path):
    out = tmp_path / "cli"
    res = CliRunner().invoke(app, ["learners", "--runs", str(fake_runs / "marl__*"), "--out",
                                   str(out), "--no-eval"])
    assert res.exit_code == 0, res.output
    assert (out / "learning_curves_steps.png").is_file() and (out / "summary.md").is_file()
    assert not (out / "table.md").exists()
    bad = CliRunner().invoke(app, ["learners", "--runs", str(tmp_path / "none*"), "--out",
                                   str(out)])
    assert bad.exit_code == 2 and "--runs" in bad.output
    bad = CliRunner().invoke(app, ["learners", "--runs", str(fake_runs), "--rho", "x"])
    assert bad.exit_code == 2 and "--rho" in bad.output


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A real finished tiny centralized run (3 episodes, no final evaluation)."""
    run = tmp_path_factory.mktemp("tiny") / "fast__ddqn__s0"
    res = CliRunner().invoke(app, [
        "train", "--config", "fast_ddqn", "--run-dir", str(run), "episodes=3", "eval_episodes=0",
        "num_envs=2", "buffer_size=512", "batch_size=16", "learning_starts=16",
        "checkpoint_every=3", "progress=false"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return run


def test_real_tiny_run_end_to_end(tiny_run, tmp_path):
    from dqjl_marl.experiments.evaluate import evaluate

    out = tmp_path / "real"
    rho = "0.5,1.0" if L.supports_overrides(evaluate) else "1.0"
    args = ["learners", "--runs", str(tiny_run), "--episodes", "5", "--rho", rho, "--out",
            str(out)]
    res = CliRunner().invoke(app, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert "fast/ddqn" in res.output and "| siren |" in res.output
    ep = (out / "evals" / "fast__ddqn__s0__heldout__rho1.0" / "episodes.csv").read_text()
    assert len(ep.strip().splitlines()) == 6  # header + 5 scenarios
    data = json.loads((out / "marl_eval.json").read_text())
    ab = data["dqjl"]["heldout_rho1.0"]["fast/ddqn"]["seed_0"]["absolute_metrics"]
    assert len(ab["return"]) == 5 and len(ab["emv_passing_time"]) == 5
    if rho != "1.0":
        assert set(data["dqjl"]) == {"heldout_rho0.5", "heldout_rho1.0"}
    for f in ("table.csv", "iqm.png", "performance_profile.png", "rho_heldout.png"):
        assert (out / f).is_file(), f
    # resumable: a rerun reads the finished evaluations and gives the same table
    table = (out / "table.md").read_text()
    again = CliRunner().invoke(app, args, catch_exceptions=False)
    assert again.exit_code == 0, again.output
    assert (out / "table.md").read_text() == table


def test_run_label_separates_observation_and_overrides():
    from dqjl_marl.experiments.learners import run_label

    assert run_label({"recipe": "marl", "learner": "iql", "observation": "local"}) == "marl/iql"
    assert run_label({"recipe": "marl", "learner": "iql", "observation": "global"}) == \
        "marl/iql-global"
    assert run_label({"recipe": "paper", "variant": "ddqn", "env_overrides": {"rho": 0.5}}) == \
        "paper/ddqn-rho=0.5"
