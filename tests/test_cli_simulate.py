"""``dqjl simulate``: files, metrics.json content, reproducibility and bad-input errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import types
from pathlib import Path

import matplotlib
import pytest
from typer.testing import CliRunner

matplotlib.use("Agg")

from dqjl_marl import core
from dqjl_marl.cli import app
from dqjl_marl.policies import REGISTRY, NonePolicy

runner = CliRunner()

TOP_KEYS = {
    "policy",
    "policy_name",
    "preset",
    "overrides",
    "seed",
    "scenario_source",
    "cell",
    "dt",
    "road_length",
    "metrics",
    "yield_time_indicator",
    "versions",
}


def simulate(*args: str):
    return runner.invoke(app, ["simulate", *args])


def load(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "runs" / "demo"
    res = simulate("--policy", "siren", "--n", "12", "--v-b", "5", "--seed", "0", "--out", str(out))
    assert res.exit_code == 0, res.output
    assert "EMV passing time" in res.output
    return out


def test_files_and_metrics(demo):
    assert sorted(p.name for p in demo.iterdir()) == [
        "metrics.json",
        "scenario.json",
        "time_space.png",
    ]
    data = load(demo)
    assert TOP_KEYS <= set(data)
    assert set(data["metrics"]) == set(core.METRICS)
    assert data["policy"] == "siren" and data["preset"] == "paper" and data["seed"] == 0
    assert data["cell"]["n"] == 12 and data["cell"]["v_b"] == 5.0
    assert data["cell"]["spacing"] == pytest.approx(12.5)
    m = data["metrics"]
    assert m["n_vehicles"] == 12
    for key in ("clear_time", "emv_passing_time", "vehicle_delay"):
        assert m[key] is None or isinstance(m[key], float)
    ti = data["yield_time_indicator"]
    assert len(ti["T_star"]) == 12 == len(ti["vehicles"])
    assert sum(t >= 0 for t in ti["T_star"]) == m["n_instructed"]
    scen = json.loads((demo / "scenario.json").read_text())
    for veh, x, lane in zip(ti["vehicles"], scen["x"], scen["lane"], strict=True):
        assert veh["x"] == x and veh["lane"] == lane
        assert (veh["time_s"] is None) == (veh["T_star"] < 0)
    assert {"dqjl_marl", "numpy", "matplotlib"} <= set(data["versions"])
    assert (demo / "time_space.png").read_bytes()[:4] == b"\x89PNG"


def test_nan_written_as_null(tmp_path):
    # Truncated after one step, lane 0 never clears: clear_time is NaN, written as null.
    out = tmp_path / "none"
    res = simulate(
        "--policy", "none", "--n", "8", "--v-b", "6", "--set", "max_steps=1", "--no-plot",
        "--out", str(out),
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    text = (out / "metrics.json").read_text()
    assert "NaN" not in text
    assert load(out)["metrics"]["clear_time"] is None
    assert load(out)["metrics"]["truncated"] is True
    assert not (out / "time_space.png").exists()


def test_scenario_reload_reproduces(demo, tmp_path):
    out = tmp_path / "again"
    res = simulate("--scenario", str(demo / "scenario.json"), "--seed", "0", "--out", str(out))
    assert res.exit_code == 0, res.output
    a, b = load(demo), load(out)
    assert a["metrics"] == b["metrics"]
    assert a["yield_time_indicator"] == b["yield_time_indicator"]
    assert json.loads((out / "scenario.json").read_text()) == json.loads(
        (demo / "scenario.json").read_text()
    )


def test_scenario_yaml_with_several(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(
        "scenarios:\n"
        "  - {x: [40.0], lane: [0], length: [5.0], b_star: [3.0], v_b: 5.0}\n"
        "  - {x: [40.0, 90.0], lane: [0, 1], length: [5.0, 4.0], b_star: [3.0, 3.0], v_b: 4.0}\n"
    )
    res = simulate("--scenario", str(path), "--index", "1", "--no-plot", "--out", str(tmp_path))
    assert res.exit_code == 0, res.output
    assert load(tmp_path)["cell"] == {"n": 2, "n_lane0": 1, "v_b": 4.0, "spacing": 75.0}
    res = simulate("--scenario", str(path), "--index", "2", "--out", str(tmp_path))
    assert res.exit_code == 2 and "--index" in res.output


def test_out_folder_reused(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    for seed in ("1", "2"):
        res = simulate("--seed", seed, "--n", "6", "--v-b", "4", "--out", str(tmp_path))
        assert res.exit_code == 0, res.output
    assert (tmp_path / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "keep.txt",
        "metrics.json",
        "scenario.json",
        "time_space.png",
    ]
    assert load(tmp_path)["seed"] == 2


def test_spacing_and_training_distribution(tmp_path):
    res = simulate("--spacing", "10", "--v-b", "5", "--no-plot", "--out", str(tmp_path / "a"))
    assert res.exit_code == 0, res.output
    assert load(tmp_path / "a")["cell"]["n"] == 15
    res = simulate("--seed", "7", "--no-plot", "--out", str(tmp_path / "b"))
    assert res.exit_code == 0, res.output
    params = core.make_params("paper")
    cell = load(tmp_path / "b")["cell"]
    assert params.n_min <= cell["n"] <= params.n_max
    assert params.speed_min <= cell["v_b"] <= params.speed_max
    assert "training distribution" in load(tmp_path / "b")["scenario_source"]


def test_overrides_and_preset(tmp_path):
    res = simulate(
        "--preset", "realistic", "--set", "siren_range=40", "--set", "emv_max_speed=12",
        "--n", "10", "--v-b", "5", "--no-plot", "--out", str(tmp_path),
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    data = load(tmp_path)
    assert data["preset"] == "realistic"
    assert data["overrides"] == {"siren_range": 40, "emv_max_speed": 12}


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_every_registered_policy(name, tmp_path):
    res = simulate("--policy", name, "--n", "6", "--v-b", "5", "--no-plot", "--out", str(tmp_path))
    assert res.exit_code == 0, res.output
    assert load(tmp_path)["policy"] == name


BAD = [
    (["--policy", "bogus"], "unknown policy 'bogus'"),
    (["--n", "0"], "--n 0"),
    (["--n", "21"], "K = 20"),
    (["--n", "12", "--spacing", "10"], "not both"),
    (["--spacing", "0"], "--spacing"),
    (["--v-b", "-1"], "--v-b"),
    (["--seed", "-3"], "--seed"),
    (["--set", "nonsense=1"], "nonsense"),
    (["--set", "road_length"], "key=value"),
    (["--set", "dt=-1"], "'dt'"),
    (["--preset", "nope"], "unknown scenario preset 'nope'"),
    (["--scenario", "missing.json"], "not found"),
    (["--scenario", "x.json", "--n", "3"], "--scenario"),
    (["--n", "20", "--set", "road_length=50"], "infeasible"),
]


@pytest.mark.parametrize(("args", "message"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = simulate(*args, "--out", "out")
    assert res.exit_code == 2, res.output
    assert message in res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "out").exists()  # nothing written


def test_bad_scenario_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"x": [10.0], "lane": [0], "length": [5.0], "b_star": [3.0]}))
    res = simulate("--scenario", str(path), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and "missing scenario key" in res.output
    path.write_text("{not json")
    res = simulate("--scenario", str(path), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2 and "cannot be parsed" in res.output


def test_out_is_a_file(tmp_path):
    target = tmp_path / "file"
    target.write_text("x")
    res = simulate("--out", str(target))
    assert res.exit_code == 2 and "not a folder" in res.output
    assert target.read_text() == "x"


def test_policy_folder_without_training_module(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "dqjl_marl.train.policy", None)  # import fails
    res = simulate("--policy", str(tmp_path), "--out", str(tmp_path / "o"))
    assert res.exit_code == 2
    assert "training module" in res.output


def test_policy_folder_loaded(tmp_path, monkeypatch):
    fake = types.ModuleType("dqjl_marl.train.policy")
    loaded = []

    def load_policy(run_dir):
        loaded.append(Path(run_dir))
        return NonePolicy()

    fake.load_policy = load_policy
    monkeypatch.setitem(sys.modules, "dqjl_marl.train.policy", fake)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    res = simulate("--policy", str(run_dir), "--n", "5", "--v-b", "5", "--no-plot",
                   "--out", str(tmp_path / "o"))  # fmt: skip
    assert res.exit_code == 0, res.output
    assert loaded == [run_dir]
    assert load(tmp_path / "o")["policy"] == str(run_dir)
    assert load(tmp_path / "o")["metrics"]["n_instructed"] == 0


def _dqjl() -> list[str]:
    exe = Path(sys.executable).with_name("dqjl")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("dqjl")
    return [found] if found else [sys.executable, "-m", "dqjl_marl.cli"]


def test_console_script(tmp_path):
    out = tmp_path / "demo"
    cmd = [*_dqjl(), "simulate", "--policy", "siren", "--n", "12", "--v-b", "5", "--seed", "0"]
    proc = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "EMV passing time" in proc.stdout
    assert set(load(out)["metrics"]) == set(core.METRICS)
    bad = subprocess.run(
        [*_dqjl(), "simulate", "--n", "99", "--out", str(tmp_path / "bad")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "--n 99" in bad.stderr
