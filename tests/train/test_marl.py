"""Multi-agent learners (IQL, VDN, QMIX, MAPPO, IPPO) through ``dqjl train``, tiny budgets."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from train_helpers import check_ctrl_c_resume, metric_rows, train_cli

from dqjl_marl import core
from dqjl_marl.train import marl
from dqjl_marl.train.config import load_config
from dqjl_marl.train.marl_config import MarlConfig

LEARNERS = ("iql", "vdn", "qmix", "mappo", "ippo")
TINY_MARL = [
    "episodes=3", "eval_episodes=4", "buffer_size=2000", "batch_size=16", "learning_starts=32",
    "train_every=2", "episodes_per_batch=2", "ppo_epochs=2", "minibatch_size=64",
    "checkpoint_every=2", "loss_log_every=2", "progress=false",
]
# slot 0 sits at the end of the segment: it departs after a few steps while the others stay
SCENARIO = {
    "x": [30.0, 60.0, 149.0, 45.0, 90.0],
    "lane": [0, 0, 0, 1, 1],
    "length": [4.5, 5.0, 4.0, 5.5, 4.2],
    "b_star": [3.0, 3.5, 4.0, 2.5, 3.2],
    "v_b": 5.0,
}


PZ = ["env_backend=pettingzoo", "num_envs=1"]  # the PettingZooWrapper path


def _cfg(learner: str, **kw) -> MarlConfig:
    return load_config(f"marl_{learner}", {"progress": False, **kw})


def _pz_cfg(learner: str, **kw) -> MarlConfig:
    return _cfg(learner, env_backend="pettingzoo", num_envs=1, **kw)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """One finished tiny run per learner (local observations), through the CLI."""
    base = tmp_path_factory.mktemp("marl")
    out = {}
    for learner in LEARNERS:
        run = base / learner
        res = train_cli(["--config", f"marl_{learner}", "--run-dir", str(run), *TINY_MARL])
        assert res.exit_code == 0, res.output
        out[learner] = run
    return out


@pytest.mark.parametrize("learner", LEARNERS)
def test_smoke_every_learner_through_the_cli(runs, learner):
    run = runs[learner]
    for name in ("config.yaml", "metrics.csv", "eval.json", "summary.json",
                 "learning_curve.png", "checkpoints/last.pt", "checkpoints/best.pt"):
        assert (run / name).is_file(), name
    with (run / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    eps = [r for r in rows if r["kind"] == "episode"]
    assert len(eps) == 3 and {r["kind"] for r in rows} == {"episode", "update"}
    walls = [float(r["wall_s"]) for r in rows]
    assert walls == sorted(walls)
    if learner in ("mappo", "ippo"):
        assert all(r["epsilon"] == "" for r in eps)  # NaN: PPO has no epsilon
    else:
        assert all(0.0 <= float(r["epsilon"]) <= 1.0 for r in eps)
    ev = json.loads((run / "eval.json").read_text())
    assert set(ev["policies"]) == {ev["model"], "siren", "none"}
    assert ev["model"].startswith(f"{learner}@") and ev["n"] == 4
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and summary["learner"] == learner and summary["updates"] > 0


@pytest.mark.parametrize("learner", LEARNERS)
def test_smoke_every_learner_on_the_pettingzoo_path(tmp_path, learner):
    run = tmp_path / "run"
    res = train_cli(["--config", f"marl_{learner}", "--run-dir", str(run), *TINY_MARL, *PZ,
                     "episodes=2", "eval_episodes=2"])
    assert res.exit_code == 0, res.output
    assert marl.load_run_config(run).env_backend == "pettingzoo"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["complete"] and summary["episodes"] == 2 and summary["updates"] > 0


def test_batched_path_steps_all_rows_and_logs_every_episode(runs):
    cfg = marl.load_run_config(runs["iql"])
    assert cfg.env_backend == "batched" and cfg.num_envs > 1
    summary = json.loads((runs["iql"] / "summary.json").read_text())
    assert summary["env_steps"] % cfg.num_envs == 0  # every step advances all rows
    eps = [r for r in metric_rows(runs["iql"]) if r[0] == "episode"]
    assert len(eps) == summary["episodes"] >= 3


@pytest.mark.parametrize("learner", ["qmix", "mappo"])
def test_global_observations_train(tmp_path, learner):
    run = tmp_path / "run"
    res = train_cli(["--config", f"marl_{learner}", "--run-dir", str(run), *TINY_MARL,
                     "observation=global", "episodes=2", "eval_episodes=2"])
    assert res.exit_code == 0, res.output
    pol = marl.load_marl_policy(run)
    assert pol.observation == "global"


@pytest.mark.parametrize("observation", ["local", "global"])
def test_wrapped_env_check_env_specs(observation):
    from torchrl.envs.utils import check_env_specs

    cfg = _pz_cfg("iql", observation=observation)
    env = marl.make_env(cfg, core.make_params("paper"))
    env.set_seed(0)
    check_env_specs(env, seed=0)
    td = env.reset()
    D = marl.obs_dim(observation, 20)
    assert td["vehicle", "observation"].shape == (20, D)
    assert td["vehicle", "mask"].shape == (20,) and td["state"].shape == (20, 6)


def test_wrapped_env_survives_departures_and_resets_only_at_episode_end():
    cfg = _pz_cfg("iql")
    env = marl.make_env(cfg, core.make_params("paper"))
    env.set_seed(3)

    def keep_going(td):  # everybody continues: lane-0 vehicles depart one by one
        td["vehicle", "action"] = torch.zeros(20, dtype=torch.int64)
        return td

    # TorchRL's own auto-reset (rollout without breaking on done) over several episodes
    roll = env.rollout(700, keep_going, break_when_any_done=False)
    done = roll["next", "done"].squeeze(-1)
    ends = torch.nonzero(done).squeeze(-1).tolist()
    assert len(ends) >= 2
    mask, nmask = roll["vehicle", "mask"], roll["next", "vehicle", "mask"]
    agent_done = roll["next", "vehicle", "done"].squeeze(-1)
    t = roll["vehicle", "info", "t"].amax(-1)  # the live agents' step counter
    start = 0
    for end in ends:
        ep = slice(start, end + 1)
        # mid-episode departures: an acting agent leaves (done, then masked) before the end,
        # while others keep acting, and the root done stays False
        left = mask[ep] & ~nmask[ep] & agent_done[ep]
        steps_with_departure = torch.nonzero(left.any(-1)).squeeze(-1)
        assert steps_with_departure.numel() and steps_with_departure[0] < end - start
        assert nmask[ep][steps_with_departure[0]].any()
        assert not done[start:end].any()
        # the env reset exactly after the end: the next step starts at t = 0
        assert t[start] == 0 and (t[start + 1:end + 1] > 0).all()
        start = end + 1
    if start < len(t):
        assert t[start] == 0


def test_departure_masks_the_agent_and_ends_its_bootstrap():
    cfg = _pz_cfg("iql")
    env = marl.make_env(cfg, core.make_params("paper"))
    td = env.reset(seed=0, options={"scenario": SCENARIO})
    assert td["vehicle", "mask"][:5].all() and not td["vehicle", "mask"][5:].any()
    for _ in range(100):
        td["vehicle", "action"] = torch.zeros(20, dtype=torch.int64)
        td = env.step(td)
        nxt = td["next"]
        left = td["vehicle", "mask"] & ~nxt["vehicle", "mask"]
        if left.any():
            break
        td = nxt
    # the front lane-0 vehicle departed: terminated in that step (no bootstrap), masked from the
    # next step on, the others still acting, the episode going on
    (i,) = torch.nonzero(left).squeeze(-1).tolist()
    assert nxt["vehicle", "terminated"][i] and not nxt["vehicle", "truncated"][i]
    assert nxt["vehicle", "reward"][i] != 0
    assert not nxt["done"] and nxt["vehicle", "mask"].sum() == 4
    assert not nxt["vehicle", "done"][nxt["vehicle", "mask"]].any()


@pytest.mark.parametrize(("learner", "backend"),
                         [("iql", "batched"), ("mappo", "batched"), ("iql", "pettingzoo")])
def test_resume_after_ctrl_c_gives_identical_metrics(tmp_path, monkeypatch, learner, backend):
    # batched: 8 rows, so the Ctrl-C checkpoint falls mid-episode for most rows
    size = PZ if backend == "pettingzoo" else ["num_envs=8"]
    args = ["--config", f"marl_{learner}", *TINY_MARL, *size, "episodes=12", "eval_episodes=3"]
    full = tmp_path / "full"
    res = train_cli([*args, "--run-dir", str(full)])
    assert res.exit_code == 0, res.output

    name = "_value_episode" if learner == "iql" else "_ppo_batch"
    part = tmp_path / "part"
    check_ctrl_c_resume(monkeypatch, marl.TRAINERS[learner], name, 4, args, full, part)
    res = train_cli(["--resume", str(part), "lr=0.1"])
    assert res.exit_code == 2 and "cannot change on resume" in res.output


class _Shifted(torch.nn.Module):
    """A trained net with its yield output shifted (so that some vehicles yield, some not)."""

    def __init__(self, net: torch.nn.Module, shift: float) -> None:
        super().__init__()
        self.net, self.shift = net, shift

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x) + torch.tensor([0.0, self.shift])


def _env_episode(learner: str, net: torch.nn.Module, seed: int):
    """The greedy trained actor acting in the PettingZoo env: per-step instructions, metrics."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    cfg = _pz_cfg(learner)
    params = core.make_params("paper")
    env = marl.make_env(cfg, params)
    models = marl.build_models(cfg, params, env.full_action_spec["vehicle", "action"], net=net)
    td = env.reset(seed=seed, options={"scenario": SCENARIO})
    instructed = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while True:
            models["policy"](td)
            td = env.step(td)
            instructed.append(td["next", "vehicle", "info", "instructed"].bool().numpy())
            if td["next", "done"]:
                break
            td = td["next"]
    return np.stack(instructed), env._env.episode_metrics


@pytest.mark.parametrize("learner", ["iql", "mappo"])
def test_run_as_core_policy_matches_the_env_episode(runs, learner):
    from gymnasium.utils import seeding

    from dqjl_marl.envs.central import initial_state
    from dqjl_marl.train.policy import load_policy

    trained = load_policy(runs[learner])
    assert isinstance(trained, marl.MarlPolicy) and trained.name.startswith(f"{learner}@")
    params = core.make_params("paper")
    # shift the yield output so that two of the five vehicles prefer to yield at the start (the
    # tiny trained nets may never yield): both actions and the yield mask are then exercised
    rng, _ = seeding.np_random(0)
    s0 = initial_state(params, core.keys_from_generator(rng, 1), {"scenario": SCENARIO})
    with torch.no_grad():
        out = trained.net(torch.from_numpy(core.observation.local(s0, params)))[0, :5]
    d = (out[:, 1] - out[:, 0]).sort().values
    net = _Shifted(trained.net, -float(d[2] + d[3]) / 2)
    pol = marl.MarlPolicy(net, "local")
    assert pol.actions(s0, params)[0, :5].sum() == 2
    n_yields = 0
    for seed in range(3):
        env_instr, env_m = _env_episode(learner, net, seed)
        rng, _ = seeding.np_random(seed)
        state = initial_state(params, core.keys_from_generator(rng, 1), {"scenario": SCENARIO})
        core_instr = []
        while not state.done[0]:
            state, res = core.step(state, pol(state, params), params)
            core_instr.append(res.instructed[0])
        np.testing.assert_array_equal(np.stack(core_instr), env_instr)
        assert float(state.ep_return[0]) == pytest.approx(env_m["return"])
        n_yields += int(env_instr.sum())
    assert n_yields > 0


def test_marl_config_errors(tmp_path):
    res = train_cli(["--config", "marl_qmix", "learner=dqn"])
    assert res.exit_code == 2 and "learner" in res.output
    res = train_cli(["--config", "marl_qmix", "bogus=1"])
    assert res.exit_code == 2 and "bogus" in res.output
    res = train_cli(["--config", "marl_qmix", "env_overrides=3"])
    assert res.exit_code == 2 and "env_overrides" in res.output
    text = Path("dqjl_marl/configs/train/marl_iql.yaml").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("double_dqn: true", ""))
    res = train_cli(["--config", str(bad)])
    assert res.exit_code == 2 and "missing config key(s) double_dqn" in res.output


def test_env_overrides_reach_the_env_and_the_evaluation(tmp_path):
    run = tmp_path / "run"
    res = train_cli(["--config", "marl_iql", "--run-dir", str(run), *TINY_MARL, "episodes=1",
                     "eval_episodes=2", "env_overrides={rho: 0.5}"])
    assert res.exit_code == 0, res.output
    cfg = marl.load_run_config(run)
    assert cfg.env_overrides == {"rho": 0.5}
    res = train_cli(["--config", "marl_iql", *TINY_MARL, "env_overrides={no_such_param: 1}",
                     f"out_dir={tmp_path}"])
    assert res.exit_code == 2 and "no_such_param" in res.output


@pytest.mark.parametrize(("learner", "backend"),
                         [("qmix", "pettingzoo"), ("ippo", "pettingzoo"), ("qmix", "batched"),
                          ("ippo", "batched")])
def test_exploration_never_picks_a_masked_action(tmp_path, learner, backend):
    cfg = _cfg(learner, eps_start=1.0, eps_end=1.0, env_backend=backend,
               num_envs=1 if backend == "pettingzoo" else 4)
    tr = marl.make_trainer(cfg, run_dir=tmp_path / "r")
    invalid = 0
    for _ in range(150 if backend == "pettingzoo" else 60):
        trans = tr._env_step()
        acting = trans["vehicle", "mask"]
        yielded = trans["vehicle", "action"] == 1
        invalid += int((yielded & acting & ~trans["vehicle", "action_mask"][..., 1]).sum())
    assert invalid == 0
    assert tr.episodes_done >= 1  # crossed an episode end (a seeded reset) on the way


@pytest.mark.parametrize("backend", ["pettingzoo", "batched"])
def test_truncation_keeps_the_bootstrap_of_the_acting_agents(tmp_path, backend):
    # max_steps = 3: every episode is truncated at t = 3 with its vehicles still on the road
    B = 1 if backend == "pettingzoo" else 3
    tr = marl.make_trainer(_cfg("iql", env_overrides={"max_steps": 3}, eps_start=0.0,
                                eps_end=0.0, env_backend=backend, num_envs=B),
                           run_dir=tmp_path / "r")
    trans = [tr._env_step() for _ in range(3)]
    last = trans[-1]
    assert bool(last["next", "done"].all()) and tr.episodes_done == B
    assert not bool(last["next", "terminated"].any())
    acting = last["vehicle", "mask"]
    # the stored next-step mask keeps the acting agents (the wrapper's own is empty here), so
    # the target bootstraps from their final observation
    assert acting.any() and torch.equal(last["next", "vehicle", "mask"], acting)
    batch = torch.stack(trans).reshape(-1)
    tr.loss(batch)  # the loss runs on these transitions


def test_ppo_actor_starts_mostly_continuing():
    cfg = _pz_cfg("mappo")
    params = core.make_params("paper")
    env = marl.make_env(cfg, params)
    models = marl.build_models(cfg, params, env.full_action_spec["vehicle", "action"])
    td = env.reset(seed=0)
    with torch.no_grad():
        p_yield = models["net"](td["vehicle", "observation"]).softmax(-1)[:, 1]
    assert p_yield.mean() < 0.2  # actor_yield_bias = -3: about 5%, not 50%
