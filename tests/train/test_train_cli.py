"""``dqjl train`` end to end with tiny budgets: every variant and recipe, resume, errors."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from train_helpers import TINY, check_ctrl_c_resume, metric_rows, train_cli

from dqjl_marl.train.variants import VARIANTS


@pytest.mark.parametrize("recipe", ["paper", "fast"])
@pytest.mark.parametrize("variant", list(VARIANTS))
def test_smoke_every_variant_and_recipe(tmp_path, recipe, variant):
    run = tmp_path / "run"
    extra = ["num_envs=4"] if recipe == "fast" else []
    res = train_cli(["--config", f"configs/train/{recipe}_{variant}.yaml", "--run-dir", str(run),
                     *TINY, *extra])
    assert res.exit_code == 0, res.output
    for name in ("config.yaml", "metrics.csv", "eval.json", "summary.json",
                 "learning_curve.png", "checkpoints/last.pt", "checkpoints/best.pt"):
        assert (run / name).is_file(), name
    rows = metric_rows(run, wall=True)
    assert rows[0][:3] == ["kind", "episode", "env_step"] and rows[0][-1] == "wall_s"
    walls = [float(r[-1]) for r in rows[1:]]
    assert walls == sorted(walls) and walls[0] >= 0
    kinds = {r[0] for r in rows[1:]}
    assert kinds == {"episode", "update"}
    ev = json.loads((run / "eval.json").read_text())
    assert set(ev["policies"]) == {ev["model"], "siren", "none"}
    assert ev["model"].startswith(f"{variant}@")
    for stats in ev["policies"].values():
        assert {"return", "clear_time", "emv_passing_time", "collided"} <= set(stats)
    assert "| policy |" in res.output


def test_default_run_folder_name_and_realistic(tmp_path):
    res = train_cli(["--config", "paper_dqn", f"out_dir={tmp_path}", "scenario=realistic",
                     "seed=3", *TINY])
    assert res.exit_code == 0, res.output
    (run,) = tmp_path.iterdir()
    assert run.name.startswith("realistic__dqn__s3__")


def test_tensorboard_logger(tmp_path):
    pytest.importorskip("tensorboard")
    run = tmp_path / "run"
    res = train_cli(["--config", "paper_dqn", "--run-dir", str(run), *TINY, "logger=tensorboard"])
    assert res.exit_code == 0, res.output
    assert any((run / "tb").iterdir())


def test_resume_after_ctrl_c_gives_identical_metrics(tmp_path, monkeypatch):
    args = ["--config", "paper_ddqn", *TINY, "episodes=10", "checkpoint_every=4"]
    full = tmp_path / "full"
    assert train_cli([*args, "--run-dir", str(full)]).exit_code == 0

    from dqjl_marl.train import central_dqn

    check_ctrl_c_resume(monkeypatch, central_dqn.CentralDQNTrainer, "_collect_and_update", 6,
                        args, full, tmp_path / "part")


def test_resume_with_larger_budget_equals_longer_run(tmp_path):
    long = tmp_path / "long"
    assert train_cli(["--config", "paper_dqn", "--run-dir", str(long), *TINY,
                      "episodes=9", "eval_episodes=0"]).exit_code == 0
    short = tmp_path / "short"
    assert train_cli(["--config", "paper_dqn", "--run-dir", str(short), *TINY,
                      "episodes=5", "eval_episodes=0"]).exit_code == 0
    res = train_cli(["--resume", str(short), "episodes=9"])
    assert res.exit_code == 0, res.output
    assert metric_rows(short) == metric_rows(long)
    res = train_cli(["--resume", str(short), "lr=0.1"])
    assert res.exit_code == 2 and "cannot change on resume" in res.output


def _digest(run: Path) -> dict[str, str]:
    return {
        p.relative_to(run).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run.rglob("*")) if p.is_file()
    }


def test_corrupted_checkpoint_is_a_clear_error_and_touches_nothing(tmp_path):
    run = tmp_path / "run"
    assert train_cli(["--config", "paper_dqn", "--run-dir", str(run), *TINY]).exit_code == 0
    (run / "checkpoints" / "last.pt").write_bytes(b"\x00garbage" * 100)
    before = _digest(run)
    res = train_cli(["--resume", str(run), "episodes=12"])
    assert res.exit_code == 2
    assert "corrupted" in res.output and "last.pt" in res.output
    assert _digest(run) == before


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("no_such_key=1", "unknown config key 'no_such_key'"),
        ("batch_size=0", "'batch_size' = 0 is invalid"),
        ("gamma=2.0", "'gamma' = 2.0 is invalid"),
        ("variant=rainbow", "'variant'"),
        ("lr=fast", "'lr'"),
        ("scenario=nowhere", "unknown scenario preset 'nowhere'"),
    ],
)
def test_config_errors(tmp_path, override, message):
    res = train_cli(["--config", "paper_dqn", f"out_dir={tmp_path}", *TINY, override])
    assert res.exit_code == 2
    assert message in res.output
    assert not any(tmp_path.iterdir())


def test_unknown_key_in_file_and_bad_usage(tmp_path):
    bad = tmp_path / "bad.yaml"
    text = Path("dqjl_marl/configs/train/paper_dqn.yaml").read_text()
    bad.write_text(text + "extra_key: 1\n")
    res = train_cli(["--config", str(bad)])
    assert res.exit_code == 2 and "extra_key" in res.output and "bad.yaml" in res.output
    res = train_cli([])
    assert res.exit_code == 2 and "exactly one of" in res.output
    res = train_cli(["--resume", str(tmp_path)])
    assert res.exit_code == 2 and "not a training run folder" in res.output


def test_torchrl_update_path_trains_like_the_fast_one(tmp_path):
    """update_impl=torchrl (DQNLoss + HardUpdate) writes the same metrics as the default."""
    runs = {}
    for impl in ("fast", "torchrl"):
        run = tmp_path / impl
        res = train_cli(["--config", "paper_ddqn", "--run-dir", str(run), *TINY,
                         "eval_episodes=0", f"update_impl={impl}", "target_update=5"])
        assert res.exit_code == 0, res.output
        runs[impl] = [r for r in metric_rows(run) if r[0] == "episode"]
    for a, b in zip(runs["fast"], runs["torchrl"], strict=True):
        assert a[:4] == b[:4]  # same episodes, env steps, updates
        assert float(a[4]) == pytest.approx(float(b[4]))
