"""Bad inputs, as a new user would try them (issue 14): every one gets a clear error naming the
field, the value and what is valid, or a documented behaviour tested here. Tiny budgets."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from dqjl_marl import core
from dqjl_marl.cli import app
from dqjl_marl.config import ConfigError, read_yaml
from dqjl_marl.train import central_dqn
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.config import load_config

ROOT = Path(__file__).resolve().parents[2]
TINY = {"episodes": 6, "buffer_size": 256, "batch_size": 16, "learning_starts": 16,
        "eval_episodes": 4, "checkpoint_every": 3, "progress": False, "eps_steps": 200,
        "loss_log_every": 5, "threads": 1}


def cli(*args: str):
    return CliRunner().invoke(app, list(args), catch_exceptions=False)


def tiny(**kw):
    return load_config("paper_ddqn", {**TINY, **kw})


@pytest.fixture(scope="module")
def done_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("bad") / "run"
    central_dqn.train(tiny(), run)
    return run


def fresh_copy(run: Path, dst: Path) -> Path:
    shutil.copytree(run, dst, ignore=shutil.ignore_patterns(".lock"))
    return dst


# 1. Non-finite config values; the divergence guard ------------------------------------------
@pytest.mark.parametrize("value", ["inf", "-inf", ".inf", "nan", "1e999"])
def test_non_finite_float_config_values_are_refused(value):
    with pytest.raises(ConfigError, match=r"'lr'.*(NaN|infinite)"):
        load_config("paper_ddqn", {"lr": value} if value != ".inf" else {"lr": float("inf")})
    res = cli("train", "-c", "paper_ddqn", f"lr={value}")
    assert res.exit_code == 2 and "'lr'" in res.output and "Traceback" not in res.output


def test_non_finite_loss_stops_training_and_the_run_is_not_complete(tmp_path, monkeypatch):
    from dqjl_marl.train import updaters

    real = updaters.FastUpdater.update

    def nan_after_20(self, b):
        loss = real(self, b)
        return float("nan") if self.n_updates > 20 else loss

    monkeypatch.setattr(updaters.FastUpdater, "update", nan_after_20)
    with pytest.raises(central_dqn.TrainingDiverged, match=r"non-finite loss.*not complete"):
        central_dqn.train(tiny(), tmp_path / "run")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["complete"] is False and "diverged" in summary["failed"]
    assert not central_dqn.is_complete(tmp_path / "run")
    assert not (tmp_path / "run" / "eval.json").exists()
    res = cli("train", "--resume", str(tmp_path / "run"))  # diverges again: a one-line error
    assert res.exit_code == 2 and "diverged" in res.output


def test_exploding_weights_stop_training(tmp_path, monkeypatch):
    from dqjl_marl.train import updaters

    real = updaters.FastUpdater.update

    def explode(self, b):
        loss = real(self, b)
        with torch.no_grad():
            next(self.model.parameters()).mul_(1e9)
        return loss

    monkeypatch.setattr(updaters.FastUpdater, "update", explode)
    with pytest.raises(central_dqn.TrainingDiverged, match="weight"):
        central_dqn.train(tiny(), tmp_path / "run")
    assert not central_dqn.is_complete(tmp_path / "run")


def test_marl_non_finite_loss_stops_training(tmp_path, monkeypatch):
    from dqjl_marl.train import marl

    monkeypatch.setattr(marl.MarlTrainer, "_grad_step", lambda self, loss: float("nan"))
    cfg = load_config("marl_iql", {"episodes": 3, "learning_starts": 16, "batch_size": 8,
                                   "eval_episodes": 0, "progress": False})
    with pytest.raises(central_dqn.TrainingDiverged):
        marl.train(cfg, tmp_path / "run")
    assert not central_dqn.is_complete(tmp_path / "run")


# 2. Resume honours what it can, refuses the rest, records truthfully -----------------------
@pytest.mark.parametrize("key, value", [("gamma", 0.5), ("scenario", "realistic"),
                                        ("lr", 0.01), ("seed", 7)])
def test_resume_refuses_an_edited_config_yaml(done_run, tmp_path, key, value):
    run = fresh_copy(done_run, tmp_path / "run")
    data = read_yaml(run / "config.yaml")
    data[key] = value
    (run / "config.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    res = cli("train", "--resume", str(run), "episodes=8")
    assert res.exit_code == 2 and key in res.output and "cannot change on resume" in res.output
    assert "config.yaml" in res.output


def test_resume_refuses_an_override_it_cannot_honour(done_run, tmp_path):
    run = fresh_copy(done_run, tmp_path / "run")
    res = cli("train", "--resume", str(run), "seed=3")
    assert res.exit_code == 2 and "seed" in res.output and "command line" in res.output


def test_resume_with_fewer_episodes_than_done_is_refused_and_config_kept(done_run, tmp_path):
    run = fresh_copy(done_run, tmp_path / "run")
    res = cli("train", "--resume", str(run), "episodes=2")
    assert res.exit_code == 2 and "already trained 6 episodes" in res.output
    assert read_yaml(run / "config.yaml")["episodes"] == 6


def test_resume_applies_and_records_an_allowed_override(done_run, tmp_path):
    run = fresh_copy(done_run, tmp_path / "run")
    res = cli("train", "--resume", str(run), "episodes=8")
    assert res.exit_code == 0, res.output
    assert read_yaml(run / "config.yaml")["episodes"] == 8
    assert json.loads((run / "summary.json").read_text())["episodes"] == 8
    log = json.loads((run / central_dqn.RESUME_LOG).read_text())
    assert log == [{"episode": 6, "changed": {"episodes": [6, 8]}}]


def test_resume_of_a_run_killed_before_its_first_checkpoint_starts_it_again(done_run, tmp_path):
    run = fresh_copy(done_run, tmp_path / "run")
    shutil.rmtree(run / "checkpoints")
    for f in ("summary.json", "eval.json"):
        (run / f).unlink()
    res = cli("train", "--resume", str(run))
    assert res.exit_code == 0, res.output
    rows = lambda p: [r.rsplit(",", 1)[0] for r in (p / "metrics.csv").read_text().splitlines()]  # noqa: E731
    assert rows(run) == rows(done_run)


# 3. Every config value is checked before the first step --------------------------------------
@pytest.mark.parametrize("override, match", [
    ("eval_suite=bogus", "eval_suite"),
    ("eval_episodes=100000", "eval_episodes.*500"),
    ("seed=-1", "'seed'"),
])
def test_bad_run_inputs_fail_before_training(tmp_path, override, match):
    res = cli("train", "-c", "paper_ddqn", "--run-dir", str(tmp_path / "run"),
              *[f"{k}={v}" for k, v in TINY.items()], override)  # the last value wins
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert __import__("re").search(match, res.output), res.output
    assert not (tmp_path / "run" / "metrics.csv").exists()


def test_run_dir_or_out_dir_that_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    for args in (["--run-dir", str(f)], ["--run-dir", str(f / "run")], [f"out_dir={f}"]):
        res = cli("train", "-c", "paper_ddqn", *args, "episodes=2")
        assert res.exit_code == 2 and "file" in res.output and "Traceback" not in res.output


def test_duplicate_yaml_keys_are_refused(tmp_path):
    text = (Path(load_config.__globals__["recipe_path"]("paper_ddqn"))).read_text()
    path = tmp_path / "dup.yaml"
    path.write_text(text + "\nlr: 0.1\n")
    with pytest.raises(ConfigError, match="duplicate key 'lr'"):
        load_config(str(path))
    res = cli("train", "-c", str(path))
    assert res.exit_code == 2 and "duplicate key" in res.output


# 5. SUMO --------------------------------------------------------------------------------------
def test_dqjl_sumo_on_an_uninsertable_scenario_is_one_line(tmp_path):
    res = cli("sumo", "--v-b", "30", "--out", str(tmp_path))
    assert res.exit_code == 2 and "speed limit" in res.output and "Traceback" not in res.output


def test_a_sumo_insertion_refusal_is_a_value_error():
    from dqjl_marl.sumo.harness import SumoInsertionError, _add_vehicle

    class Refuses:
        def add(self, *a, **kw):
            raise RuntimeError("Departure speed for vehicle 'v0' is too high")

    with pytest.raises(SumoInsertionError, match=r"cannot insert vehicle 'v0'.*too high"):
        _add_vehicle(Refuses(), "v0", "r", departPos="1.0", departSpeed="30.0")
    assert issubclass(SumoInsertionError, ValueError)


def test_missing_sumo_names_the_extra(monkeypatch):
    from dqjl_marl.sumo import harness, network

    monkeypatch.setitem(sys.modules, "sumo", None)
    monkeypatch.setitem(sys.modules, "libsumo", None)
    with pytest.raises(network.SumoNotAvailable, match=r"dqjl_marl\[sumo\]"):
        network.sumo_home()
    with pytest.raises(network.SumoNotAvailable, match=r"dqjl_marl\[sumo\]"):
        harness._import_backend("libsumo")


# 6. The libraries' own checkers, on the stock envs (tests/envs runs the PettingZoo ones) -----
def test_reset_options_unknown_warns_misspelt_raises():
    from dqjl_marl.envs import dqjl_v0
    from dqjl_marl.envs.central import CentralEnv

    for env in (CentralEnv(), dqjl_v0.parallel_env()):
        with pytest.warns(UserWarning, match="ignoring unknown reset option"):
            env.reset(seed=0, options={"options": 1})
        for bad, good in (("vb", "v_b"), ("V_b", "v_b"), ("scenarios", "scenario"),
                          ("spaceing", "spacing")):
            with pytest.raises(ValueError, match=f"'{bad}'.*did you mean '{good}'"):
                env.reset(seed=0, options={bad: 5})


def test_torchrl_gymenv_constructs_the_registered_env():
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    import dqjl_marl.envs  # noqa: F401 - registers dqjl/Central-v0

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = GymEnv("dqjl/Central-v0")
        check_env_specs(env, seed=0)
    from dqjl_marl.envs.central import CentralEnv, UnknownArgumentError

    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        CentralEnv(frameskip=4)
    with pytest.raises(ValueError, match="did you mean 'rho'"):
        CentralEnv(rhoo=0.5)
    assert issubclass(UnknownArgumentError, ConfigError)


def test_torchrl_pettingzoo_wrapper_constructs_the_stock_env():
    from torchrl.envs import PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    from dqjl_marl.envs import dqjl_v0

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = PettingZooWrapper(dqjl_v0.parallel_env(), use_mask=True, categorical_actions=True,
                                done_on_any=False)
        check_env_specs(env, seed=0)


# 7. Evaluation folders: one writer, one model ---------------------------------------------
def _hold_lock(folder: Path) -> subprocess.Popen:
    code = textwrap.dedent(f"""
        import sys, time
        from dqjl_marl.folder_lock import lock_folder
        lock = lock_folder({str(folder)!r})
        print("locked", flush=True)
        sys.stdin.read()
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_a_second_writer_is_refused(tmp_path):
    from dqjl_marl.experiments.evaluate import evaluate
    from dqjl_marl.folder_lock import FolderLockedError

    p = _hold_lock(tmp_path / "ev")
    try:
        with pytest.raises(FolderLockedError, match=r"in use by another dqjl process \(pid"):
            evaluate("siren", "smoke_grid", out=tmp_path / "ev", indices=[0], workers=1,
                     progress=False)
        res = cli("evaluate", "-p", "siren", "-s", "smoke_grid", "-o", str(tmp_path / "ev"))
        assert res.exit_code == 2 and "in use" in res.output
    finally:
        p.communicate("")
    p = _hold_lock(tmp_path / "run")
    try:
        res = cli("train", "-c", "paper_ddqn", "--run-dir", str(tmp_path / "run"), "episodes=2")
        assert res.exit_code == 2 and "in use" in res.output
    finally:
        p.communicate("")
    assert not (tmp_path / "ev" / "episodes.csv").exists()


def test_a_resumed_evaluation_refuses_a_changed_checkpoint(done_run, tmp_path):
    from dqjl_marl.experiments.evaluate import evaluate

    run = fresh_copy(done_run, tmp_path / "run")
    kw = dict(suite_ref="smoke_grid", out=tmp_path / "ev", workers=1, progress=False)
    evaluate(str(run), indices=[0], **kw)
    meta = json.loads((tmp_path / "ev" / "meta.json").read_text())
    assert len(meta["policy_checkpoint_sha256"]) == 64
    evaluate(str(run), indices=[0, 1], **kw)  # same model: resumes
    data = ckpt.load(run / "checkpoints" / "best.pt")
    next(iter(data["model"].values())).add_(1.0)
    torch.save(data, run / "checkpoints" / "best.pt")
    with pytest.raises(ConfigError, match="changed since the evaluation"):
        evaluate(str(run), indices=[0, 1, 2], **kw)


# 8. The smaller ones ------------------------------------------------------------------------
def test_v_b_has_an_upper_bound():
    p = core.make_params("paper")
    with pytest.raises(core.ScenarioError, match="0 < v_b <= 40"):
        core.sample(p, core.keys_from_seeds([0]), v_b=1e9)
    from dqjl_marl.envs.central import CentralEnv

    with pytest.raises(ValueError, match="v_b"):
        CentralEnv().reset(seed=0, options={"v_b": 1e9})
    with pytest.raises(ConfigError, match="speed_max"):
        core.make_params("paper", speed_max=100.0)


def test_numpy_scalars_are_numbers():
    p = core.make_params("paper", rho=np.float32(0.5))
    assert p.rho == 0.5 and type(p.rho) is float
    sc = {"x": [30.0, 60.0], "lane": [0, 1], "length": [4.0, 4.0], "b_star": [3.0, 3.0],
          "v_b": np.float32(5)}
    assert float(core.exact(p, sc).v_b[0]) == 5.0
    from dqjl_marl.envs.central import CentralEnv

    CentralEnv().reset(seed=0, options={"v_b": np.float32(5), "n": np.int64(6)})


def test_nested_scenario_positions_are_refused():
    sc = {"x": [[30.0], [60.0]], "lane": [0, 1], "length": [4.0, 4.0], "b_star": [3.0, 3.0],
          "v_b": 5.0}
    with pytest.raises(core.ScenarioError, match=r"'x'.*flat list"):
        core.exact(core.make_params("paper"), sc)


def test_torchrl_env_refuses_a_float_action():
    from tensordict import TensorDict

    from dqjl_marl.envs.torchrl_env import DQJLTorchEnv

    env = DQJLTorchEnv(batch_size=2, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([3.7, 1.0])
    with pytest.raises(ValueError, match=r"integer tensor.*float32"):
        env.step(td)
    td = TensorDict({"action": torch.tensor([3, 20])}, batch_size=[2])
    env.step(td)


def test_pettingzoo_actions_must_be_a_mapping():
    from dqjl_marl.envs import dqjl_v0

    env = dqjl_v0.parallel_env()
    env.reset(seed=0)
    with pytest.raises(TypeError, match=r"actions must be a dict.*got list"):
        env.step([0] * len(env.agents))


def test_eval_episodes_above_the_suite_is_an_error_not_a_silent_cap():
    with pytest.raises(ConfigError, match=r"eval_episodes.*0 .. 500"):
        central_dqn.check_run_inputs(load_config("paper_ddqn", {"eval_episodes": 100000}))


# Packaging, the fast update, checkpoints, progress, --version ------------------------------
def test_pyproject_ranges_extras_and_license():
    from packaging.requirements import Requirement

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    proj = meta["project"]
    assert proj["license"] == "MIT"
    assert any(r.startswith("setuptools>=77") for r in meta["build-system"]["requires"])
    deps = {Requirement(d).name: Requirement(d) for d in proj["dependencies"]}
    for name in ("eclipse-sumo", "libsumo", "traci", "sumolib"):
        assert name not in deps
        assert any(Requirement(r).name == name for r in proj["optional-dependencies"]["sumo"])
    for name, current in (("torch", "2.15.0"), ("torch", "2.13.1"), ("torchrl", "0.15.0"),
                          ("tensordict", "0.15.7")):
        assert deps[name].specifier.contains(current), (name, current)
    pins = dict(line.split("==") for line in (ROOT / "constraints.txt").read_text().splitlines()
                if "==" in line and not line.startswith("#"))
    assert pins["torch"] == "2.13.0"
    for name in ("torch", "torchrl", "tensordict"):
        assert deps[name].specifier.contains(pins[name])
    assert "sumo" in (ROOT / "scripts" / "setup.sh").read_text().split("-e")[-1]


def test_fast_update_falls_back_without_the_private_fused_kernel(monkeypatch):
    from dqjl_marl.train.buffer import ReplayBuffer
    from dqjl_marl.train.updaters import FastUpdater
    from dqjl_marl.train.variants import get_variant

    cfg = tiny()
    params = core.make_params("paper")

    def run():
        torch.manual_seed(0)
        model = get_variant(cfg.variant).network(params, cfg.hidden)
        up = FastUpdater(model, cfg)
        buf = ReplayBuffer(64, (params.K, 6), params.n_actions, seed=0)
        rng = np.random.default_rng(0)
        for _ in range(64):
            buf.add(rng.random((1, params.K, 6), dtype=np.float32), np.array([1]),
                    np.array([-1.0]), rng.random((1, params.K, 6), dtype=np.float32),
                    np.ones((1, params.n_actions), bool), np.array([False]))
        for _ in range(5):
            up.update(buf.sample(16))
        return [p.detach().clone() for p in model.parameters()]

    with_kernel = run()
    # torch resolves it lazily (module __getattr__): shadow it with None, as a build without it
    monkeypatch.setattr(torch, "_fused_adam_", None, raising=False)
    without = run()
    for a, b in zip(with_kernel, without, strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_fast_update_restores_the_callers_subnormal_setting(done_run):
    from dqjl_marl.train.updaters import flushes_denormals

    assert torch.set_flush_denormal(True)
    try:
        central_dqn.resume(fresh_copy(done_run, done_run.parent / "denormal"), {"episodes": 7})
        assert flushes_denormals()
    finally:
        torch.set_flush_denormal(False)
    assert not flushes_denormals()


def test_checkpoints_load_with_weights_only_and_old_ones_get_a_clear_error(done_run, tmp_path):
    data = torch.load(done_run / "checkpoints" / "last.pt", weights_only=True)
    assert isinstance(data["env_state"]["x"], torch.Tensor)
    old = {**data, "env_state": {k: v.numpy() for k, v in data["env_state"].items()}}
    torch.save(old, tmp_path / "old.pt")
    with pytest.raises(ckpt.CheckpointError, match="convert"):
        ckpt.load(tmp_path / "old.pt")
    ckpt.convert_legacy(tmp_path / "old.pt")
    assert isinstance(ckpt.load(tmp_path / "old.pt")["env_state"]["x"], torch.Tensor)


def test_progress_default_follows_the_terminal(monkeypatch):
    from dqjl_marl.commands._common import default_progress

    assert default_progress(True) and not default_progress(False)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert default_progress(None)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    assert not default_progress(None)
    for cmd in ("evaluate", "learners", "reproduce", "sensitivity"):
        text = " ".join(cli(cmd, "--help").output.replace("│", " ").split())
        assert "on when stderr is a terminal" in text, cmd


def test_version():
    from dqjl_marl import __version__

    res = cli("--version")
    assert res.exit_code == 0 and res.output.strip() == f"dqjl_marl {__version__}"


def test_sensitivity_without_sumo_is_one_line_naming_the_extra(monkeypatch, tmp_path):
    from dqjl_marl.sumo import network

    def missing(*a, **kw):
        raise network.SumoNotAvailable(f"SUMO is not installed: {network.SUMO_EXTRA}")

    monkeypatch.setattr(network, "build_network", missing)
    res = cli("sensitivity", "--systems", "siren", "--limit", "1", "--suite", "smoke_grid",
              "--out", str(tmp_path), "--no-progress")
    assert res.exit_code == 2 and "dqjl_marl[sumo]" in res.output
