"""The decentralized learning recipe (best_marl): its ingredients against hand computations,
decentralized execution, smoke runs through the CLI and an exact resume."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from train_helpers import metric_rows, train_cli
from typer.testing import CliRunner

from dqjl_marl import core
from dqjl_marl.policies import SafeSequential
from dqjl_marl.policies.safe_sequential import safe_instructions
from dqjl_marl.train import agent_dqfd, marl_dqfd
from dqjl_marl.train.agent_networks import (
    AgentMLPQNetwork,
    AgentQPolicy,
    AgentRelationQNetwork,
)
from dqjl_marl.train.agent_replay import AgentReplay

TINY = [
    "episodes=6", "num_envs=4", "buffer_size=400", "batch_size=8", "learning_starts=16",
    "demo_transitions=80", "pretrain_updates=3", "eval_episodes=6", "checkpoint_every=3",
    "progress=false", "eps_steps=200", "loss_log_every=5", "embed_dim=8", "val_episodes=4",
]
K = 3  # agents of the hand-made replays


# n-step targets ------------------------------------------------------------------------------
def _replay(rewards, ended, terminated, next_live=None, T=16):
    """One env column of K agents; the matrix at step t is filled with t (next: t + 0.5)."""
    buf = AgentReplay(T, 1, K, seed=0)
    for t, (r, e, term) in enumerate(zip(rewards, ended, terminated, strict=True)):
        nl = np.ones((1, K), bool) if next_live is None else np.asarray(next_live[t])[None]
        buf.add(obs=np.full((1, K, 6), t, np.float32), action=np.zeros((1, K), bool),
                live=np.ones((1, K), bool), can=np.ones((1, K), bool),
                expert=np.zeros((1, K), bool), reward=np.array([r], np.float32),
                terminated=np.array([term]), ended=np.array([e]),
                next_obs=np.full((1, K, 6), t + 0.5, np.float32), next_live=nl,
                next_can=np.ones((1, K), bool))
    return buf


def _all(buf: AgentReplay, n: int, gamma: float):
    out = {}
    for _ in range(50):
        s = buf.sample(64, n, gamma)
        for i in range(64):
            out[int(s["obs"][i, 0, 0])] = {k: v[i] for k, v in s.items()}
    return out


def test_n_step_team_returns_match_a_hand_computation():
    g = 0.9
    got = _all(_replay([-1.0, -2.0, -3.0, -4.0, -5.0, -6.0],
                       [False, False, True, False, False, False],
                       [False, False, True, False, False, False]), n=3, gamma=g)
    assert got[0]["return"] == pytest.approx(-1 + g * -2 + g * g * -3)
    assert got[0]["terminated"] == 1.0 and got[0]["discount"] == pytest.approx(g**3)
    assert got[1]["return"] == pytest.approx(-2 + g * -3)  # cut at the episode's end
    assert got[1]["next_obs"][0, 0] == pytest.approx(2.5)
    assert got[3]["return"] == pytest.approx(-4 + g * -5 + g * g * -6)
    assert got[3]["terminated"] == 0.0 and got[3]["next_obs"][0, 0] == pytest.approx(5.5)
    assert got[5]["return"] == pytest.approx(-6.0) and got[5]["discount"] == pytest.approx(g)
    # Truncation (ended, not terminated) bootstraps from the final matrix.
    got = _all(_replay([-1.0, -1.0, -7.0], [False, True, False], [False] * 3), n=4, gamma=0.5)
    assert got[0]["return"] == pytest.approx(-1.5) and got[0]["terminated"] == 0.0
    assert got[0]["discount"] == pytest.approx(0.25)


def test_per_agent_targets_bootstrap_departed_agents_from_the_team_value():
    # Two samples, K = 3 agents; agent 2 departed before the bootstrap step of sample 0.
    q_on = torch.tensor([[[0.0, 1.0], [2.0, 0.0], [0.0, 0.0]],
                         [[5.0, 0.0], [0.0, 5.0], [1.0, 0.0]]])
    q_tg = torch.tensor([[[-3.0, -1.0], [-2.0, -9.0], [-7.0, -7.0]],
                         [[-4.0, -6.0], [-1.0, -8.0], [-5.0, -5.0]]])
    batch = {
        "return": torch.tensor([-10.0, -20.0]), "discount": torch.tensor([0.81, 0.9]),
        "terminated": torch.tensor([0.0, 1.0]),
        "next_live": torch.tensor([[True, True, False], [True, True, True]]),
        # sample 1: agent 1 may no longer yield, so its greedy action is continue
        "next_can": torch.tensor([[True, True, True], [True, False, True]]),
    }
    y = agent_dqfd.td_targets(q_on, q_tg, batch, reward_scale=0.1)
    # sample 0: greedy a* = (yield, continue, -): values -1 and -2; agent 2 gets their mean.
    team = (-1.0 + -2.0) / 2
    assert y[0].tolist() == pytest.approx([-1 + 0.81 * -1, -1 + 0.81 * -2, -1 + 0.81 * team])
    # sample 1 terminated: no bootstrap.
    assert y[1].tolist() == pytest.approx([-2.0, -2.0, -2.0])


def test_td_loss_counts_only_the_acting_agents():
    p, s = _states(n=4)
    cfg = marl_dqfd.load_marl_dqfd_config(_recipe(), {"embed_dim": 8, "margin_weight": 0.0,
                                                      "dagger_weight": 0.0})
    torch.manual_seed(0)
    net = agent_dqfd.make_network(cfg, p)
    upd = agent_dqfd.AgentDQfDUpdater(net, cfg, p, torch.device("cpu"))
    batch = _batch(s, p)
    with torch.no_grad():
        q = net(batch["obs"])
        y = agent_dqfd.td_targets(q, upd.target(batch["next_obs"]), batch, cfg.reward_scale)
        per = torch.nn.functional.smooth_l1_loss(q[..., 0], y, reduction="none")
        want = per[batch["live"]].mean()
    assert upd.update(batch, 0) == pytest.approx(float(want), rel=1e-5)


# exploration ---------------------------------------------------------------------------------
def _states(model="paper", n=32, seed=0):
    p = core.load_preset(model)
    return p, core.sample(p, core.keys_from_seeds(range(seed, seed + n)))


def _visited_states(model="paper", steps=60):
    p, s = _states(model)
    out, pol = [], SafeSequential()
    for _ in range(steps):
        out.append(s)
        s, _ = core.step(s, pol(s, p), p)
    return p, out


def _batch(s, p):
    can = core.observation.instructable(s)
    obs = torch.from_numpy(core.observation.central(s))
    return {"obs": obs, "next_obs": obs, "action": torch.zeros(can.shape, dtype=torch.bool),
            "live": torch.from_numpy(marl_dqfd.live_agents(s)), "can": torch.from_numpy(can),
            "expert": torch.from_numpy(agent_dqfd.expert_yields(s, p)),
            "return": torch.full((len(can),), -5.0), "discount": torch.full((len(can),), 0.9),
            "terminated": torch.zeros(len(can)), "next_live": torch.from_numpy(can),
            "next_can": torch.from_numpy(can)}


@pytest.mark.parametrize("model", ["paper", "realistic"])
def test_safe_exploration_never_yields_where_safe_sequential_does_not(model):
    p, states = _visited_states(model)
    rng = np.random.default_rng(0)
    n_yields = 0
    for s in states:
        can = core.observation.instructable(s)
        expert = agent_dqfd.expert_yields(s, p)
        assert not (expert & ~safe_instructions(s, p)).any()
        for _ in range(3):
            y = agent_dqfd.exploratory_yields("safe", can, expert, rng)
            assert not (y & ~safe_instructions(s, p)).any() and not (y & ~can).any()
            n_yields += int(y.sum())
            assert not (agent_dqfd.exploratory_yields("valid", can, expert, rng) & ~can).any()
    assert n_yields > 0  # the safe yields are explored


def test_behaviour_policy_with_full_exploration_yields_only_safely(tmp_path):
    """eps = 1: every agent explores; with explore=safe no yield outside safe_instructions."""
    cfg = marl_dqfd.load_marl_dqfd_config(_recipe(), {
        "embed_dim": 8, "num_envs": 8, "eval_episodes": 0, "out_dir": str(tmp_path)})
    tr = marl_dqfd.MarlDQfDTrainer(cfg, tmp_path / "run")
    try:
        p, states = _visited_states(steps=40)
        for s in states[::4]:
            act, expert = tr._actions(s, eps=1.0)
            assert not (act & ~safe_instructions(s, p)).any()
            assert np.array_equal(expert, agent_dqfd.expert_yields(s, p))
    finally:
        tr._lock.release()


# the demonstration (margin) loss ---------------------------------------------------------------
def test_agent_margin_loss_matches_a_hand_computation():
    q = torch.tensor([[[1.0, 2.0], [3.0, 2.95], [0.0, 9.0]]])
    can = torch.tensor([[True, True, False]])
    expert = torch.tensor([[False, False, False]])
    got = agent_dqfd.agent_margin_loss(q, can, expert, margin=0.1)
    # agent 0: max(1, 2 + 0.1) - 1 = 1.1; agent 1: max(3, 2.95 + 0.1) - 3 = 0.05;
    # agent 2 may not yield: only continue is valid, no loss whatever Q(yield) is.
    assert got[0].tolist() == pytest.approx([1.1, 0.05, 0.0])
    got = agent_dqfd.agent_margin_loss(q, can, torch.tensor([[True, True, False]]), 0.1)
    assert got[0].tolist() == pytest.approx([0.0, 3.0 + 0.1 - 2.95, 0.0])


def test_margin_loss_gradient_pulls_the_expert_action_ahead():
    """Where the margin is violated the gradient lowers the other action and raises the
    expert's by the same amount; where it holds (or only continue is valid) there is none."""
    q = torch.tensor([[[1.0, 2.0], [0.0, 5.0], [4.0, 0.0], [0.0, 9.0]]], requires_grad=True)
    can = torch.tensor([[True, True, True, False]])
    expert = torch.tensor([[False, True, False, False]])
    agent_dqfd.agent_margin_loss(q, can, expert, 0.1).sum().backward()
    # agent 0: expert continue violated -> +1 on yield, -1 on continue; agent 1: expert yield
    # leads by 5 > m -> 0; agent 2: continue leads by 4 -> 0; agent 3: cannot yield -> 0.
    assert q.grad[0].tolist() == [[-1.0, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]


def test_agent_ce_loss_matches_a_hand_computation():
    q = torch.tensor([[[1.0, 2.0], [3.0, 2.5], [0.0, 9.0]]])
    can = torch.tensor([[True, True, False]])
    got = agent_dqfd.agent_ce_loss(q, can, torch.tensor([[False, True, False]]))
    # agent 0, expert continue: log(e^1 + e^2) - 1 = log(1 + e); agent 1, expert yield:
    # log(e^3 + e^2.5) - 2.5 = log(1 + e^0.5); agent 2 may not yield: a softmax over continue
    # alone, 0 whatever Q(yield) is.
    want = [np.log(1 + np.e), np.log(1 + np.exp(0.5)), 0.0]
    assert got[0].tolist() == pytest.approx(want, rel=1e-6)
    # the loss by name: margin is the margin loss, a bad name says the valid ones
    assert agent_dqfd.agent_demo_loss("ce", q, can, torch.tensor([[False, True, False]]),
                                      0.1)[0].tolist() == pytest.approx(want, rel=1e-6)
    m = agent_dqfd.agent_demo_loss("margin", q, can, torch.zeros(1, 3, dtype=bool), 0.1)
    assert m.tolist() == agent_dqfd.agent_margin_loss(q, can, torch.zeros(1, 3, dtype=bool),
                                                      0.1).tolist()
    with pytest.raises(ValueError, match="margin, ce"):
        agent_dqfd.agent_demo_loss("hinge", q, can, torch.zeros(1, 3, dtype=bool), 0.1)


def test_ce_loss_gradient_is_softmax_minus_the_label_even_where_the_expert_leads():
    q = torch.tensor([[[1.0, 2.0], [0.0, 5.0], [0.0, 9.0]]], requires_grad=True)
    can = torch.tensor([[True, True, False]])
    agent_dqfd.agent_ce_loss(q, can, torch.tensor([[False, True, False]])).sum().backward()
    p0 = 1 / (1 + np.exp(-1.0))  # softmax(1, 2)[yield]
    p1 = 1 / (1 + np.exp(-5.0))  # softmax(0, 5)[yield]
    assert q.grad[0, 0].tolist() == pytest.approx([-p0, p0], rel=1e-6)
    # the expert's yield leads by 5: the margin loss would be 0, the cross-entropy still pulls
    assert q.grad[0, 1].tolist() == pytest.approx([1 - p1, -(1 - p1)], rel=1e-5)
    assert q.grad[0, 2].tolist() == [0.0, 0.0]


def test_updater_uses_the_recipe_demo_loss():
    """The updater's demonstration term is the chosen per-agent loss, masked by live & can
    and averaged over those agents (a tiny batch against the loss functions)."""
    from dqjl_marl.train.config import load_config

    params = core.make_params("paper")
    torch.manual_seed(0)
    n, k = 4, params.K
    rng = np.random.default_rng(0)
    batch = {
        "obs": torch.from_numpy(core.observation.central(core.sample(
            params, core.keys_from_generator(rng, n)))),
        "action": torch.zeros(n, k, dtype=torch.long), "live": torch.ones(n, k, dtype=bool),
        "can": torch.from_numpy(rng.random((n, k)) < 0.5),
        "expert": torch.from_numpy(rng.random((n, k)) < 0.3),
        "return": torch.zeros(n), "discount": torch.zeros(n), "terminated": torch.ones(n),
        "next_live": torch.zeros(n, k, dtype=bool), "next_can": torch.zeros(n, k, dtype=bool),
    }
    batch["next_obs"] = batch["obs"]
    for kind in ("margin", "ce"):
        cfg = load_config("best_marl", {"demo_loss": kind, "embed_dim": 8})
        net = agent_dqfd.make_network(cfg, params)
        up = agent_dqfd.AgentDQfDUpdater(net, cfg, params, torch.device("cpu"))
        _, _, demo = up.losses(batch, n, 0.0)
        with torch.no_grad():
            per = agent_dqfd.agent_demo_loss(kind, net(batch["obs"]), batch["can"],
                                             batch["expert"], cfg.margin)
        sel = batch["can"]
        assert float(demo.detach()) == pytest.approx(float(per[sel].mean()), rel=1e-5)


# networks and decentralized execution --------------------------------------------------------
@pytest.mark.parametrize("cls", [AgentRelationQNetwork, AgentMLPQNetwork])
def test_each_agent_gets_what_its_own_forward_gives(cls):
    """The batched forward over all agents equals every agent's forward on its own global
    observation (the env's observation='global': matrix + one-hot slot)."""
    p, s = _states(n=4)
    torch.manual_seed(0)
    net = (cls(p, 8) if cls is AgentRelationQNetwork else cls(p, (16,))).eval()
    mat = torch.from_numpy(core.observation.central(s))
    glob = torch.from_numpy(core.observation.global_(s))
    with torch.no_grad():
        q = net(mat)
        own = net.agent_values(glob.reshape(-1, glob.shape[-1])).reshape(q.shape)
    assert q.shape == (4, p.K, 2) and torch.allclose(q, own, atol=1e-6)


def test_relation_agent_network_is_permutation_equivariant_and_handles_an_empty_road():
    p, s = _states(n=4)
    torch.manual_seed(0)
    net = AgentRelationQNetwork(p, 16).eval()
    obs = torch.from_numpy(core.observation.central(s))
    perm = torch.randperm(p.K)
    with torch.no_grad():
        assert torch.allclose(net(obs[:, perm]), net(obs)[:, perm], atol=1e-5)
        assert torch.isfinite(net(torch.zeros((2, p.K, 6)))).all()


def test_evaluation_policy_is_the_network_alone(monkeypatch):
    """No demonstrator at evaluation: safe_instructions is never called, and every agent yields
    iff Q(yield) > Q(continue) where it may yield."""
    p, states = _visited_states(steps=30)
    torch.manual_seed(0)
    net = AgentRelationQNetwork(p, 8)
    with torch.no_grad():  # bias the yield value up so that some agents do yield
        net.agent_head[-1].bias.copy_(torch.tensor([0.0, 0.5]))
    pol = AgentQPolicy(net)

    def forbidden(*a, **k):
        raise AssertionError("the demonstrator was called at evaluation")

    import dqjl_marl.policies.safe_sequential as ss

    monkeypatch.setattr(agent_dqfd, "safe_instructions", forbidden)
    monkeypatch.setattr(ss, "safe_instructions", forbidden)
    n = 0
    for s in states[::6]:
        out = pol(s, p)
        with torch.no_grad():
            q = net(torch.from_numpy(core.observation.central(s)))
        want = (q[..., 1] > q[..., 0]).numpy() & core.observation.instructable(s)
        assert np.array_equal(out, want)
        n += int(out.sum())
    assert n > 0


# recipe, CLI, resume ---------------------------------------------------------------------------
def _recipe():
    from dqjl_marl.train.config import recipe_path

    return recipe_path("best_marl")


def test_shipped_recipe_loads_and_bad_values_name_the_key():
    from dqjl_marl.config import ConfigError
    from dqjl_marl.train.config import load_config, trainer_module

    cfg = load_config("best_marl")
    assert isinstance(cfg, marl_dqfd.MarlDQfDConfig) and cfg.variant == "marl_dqfd"
    assert trainer_module({"algorithm": "marl_dqfd"}) is marl_dqfd
    for bad, key in (({"n_step": 0}, "n_step"), ({"explore": "bogus"}, "explore"),
                     ({"demo_policy": "none", "demo_transitions": 0}, "demo_ratio"),
                     ({"network": "attention"}, "network"), ({"demo_loss": "hinge"}, "demo_loss"),
                     ({"best_by": "heldout"}, "best_by"),
                     ({"best_by": "val", "val_episodes": 0}, "val_episodes")):
        with pytest.raises(ConfigError, match=key):
            load_config("best_marl", bad)


def test_runs_written_before_the_new_keys_load_with_their_old_behaviour(tmp_path):
    """A run folder whose config.yaml predates demo_loss / best_by / val_* (the earlier
    best_marl runs) loads as the margin loss with training-return selection."""
    import yaml

    from dqjl_marl.config import to_dict
    from dqjl_marl.train.config import load_config

    data = to_dict(load_config("best_marl"))
    for k in marl_dqfd.LEGACY_DEFAULTS:
        del data[k]
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(data))
    cfg = marl_dqfd.load_run_config(tmp_path)
    assert (cfg.demo_loss, cfg.best_by) == ("margin", "train")
    assert to_dict(cfg) == to_dict(load_config("best_marl", marl_dqfd.LEGACY_DEFAULTS))


def test_validation_inputs_are_checked_before_training(tmp_path):
    from dqjl_marl.config import ConfigError
    from dqjl_marl.train.config import load_config

    for bad, msg in (({"val_suite": "nope"}, "val_suite"),
                     ({"val_episodes": 2001},
                      r"val_episodes' = 2001 is invalid; valid: 1 \.\. 2000")):
        cfg = load_config("best_marl", {"best_by": "val", **bad})
        with pytest.raises(ConfigError, match=msg):
            marl_dqfd.MarlDQfDTrainer(cfg, tmp_path / "run")
    assert not (tmp_path / "run" / "metrics.csv").exists()


def test_best_by_val_keeps_the_checkpoint_with_the_best_validation_return(tmp_path):
    import csv

    from dqjl_marl.policies import rollout
    from dqjl_marl.suites import load_suite
    from dqjl_marl.train.policy import load_policy

    run = tmp_path / "run"
    tiny = [x for x in TINY if not x.startswith(("eval_episodes=", "episodes="))]
    res = train_cli(["--config", "best_marl", "--run-dir", str(run), *tiny, "episodes=12",
                     "eval_episodes=0", "best_by=val", "val_episodes=5", "demo_loss=ce"])
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader((run / "validation.csv").open()))
    assert len(rows) >= 2 and [int(r["episodes"]) for r in rows] == sorted(
        int(r["episodes"]) for r in rows)
    rets = [float(r["val_return"]) for r in rows]
    # "best" marks each new maximum; the best checkpoint replays the best validation return
    running = -np.inf
    for r, v in zip(rows, rets, strict=True):
        assert (r["best"] == "True") == (v > running)
        running = max(running, v)
    params = core.make_params("paper")
    scen = load_suite("train_dist").build(np.arange(5), params=params)
    _, m, _ = rollout(params, load_policy(run, "best"), scen)
    assert float(m["return"].mean()) == pytest.approx(max(rets), rel=1e-6)
    _, m, _ = rollout(params, load_policy(run, "last"), scen)
    assert float(m["return"].mean()) == pytest.approx(rets[-1], rel=1e-6)


@pytest.mark.parametrize("extra", [
    [],
    ["network=mlp", "hidden=[16]", "explore=valid", "demo_policy=none", "demo_transitions=0",
     "demo_ratio=0", "pretrain_updates=0", "dagger_weight=0", "n_step=1",
     "scenario=realistic", "best_by=train"],
    ["demo_loss=margin", "best_by=train"],  # the earlier recipe's loss and selection
])
def test_smoke_run_trains_evaluates_and_loads_as_a_policy(tmp_path, extra):
    from dqjl_marl.cli import app
    from dqjl_marl.train.policy import load_policy

    run = tmp_path / "run"
    res = train_cli(["--config", "best_marl", "--run-dir", str(run), *TINY, *extra])
    assert res.exit_code == 0, res.output
    for f in ("config.yaml", "metrics.csv", "eval.json", "summary.json",
              "checkpoints/best.pt", "checkpoints/last.pt"):
        assert (run / f).is_file(), f
    pol = load_policy(run)
    assert isinstance(pol, AgentQPolicy) and pol.name.startswith("best_marl_dqfd@")
    if not extra:  # dqjl evaluate takes the run folder
        r = CliRunner().invoke(app, ["evaluate", "-p", str(run), "-s", "smoke_grid", "-o",
                                     str(tmp_path / "ev"), "-w", "1", "--no-progress"])
        assert r.exit_code == 0, r.output
        assert (tmp_path / "ev" / "summary.json").is_file()


def test_resume_gives_the_uninterrupted_run(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    tiny = [x for x in TINY if not x.startswith("eval_episodes=")] + ["eval_episodes=0"]
    assert train_cli(["--config", "best_marl", "--run-dir", str(a), *tiny]).exit_code == 0
    short = [x for x in tiny if not x.startswith("episodes=")] + ["episodes=3"]
    assert train_cli(["--config", "best_marl", "--run-dir", str(b), *short]).exit_code == 0
    res = train_cli(["--resume", str(b), "episodes=6"])
    assert res.exit_code == 0, res.output
    assert metric_rows(a) == metric_rows(b)


def test_resume_cuts_a_validation_row_its_checkpoint_never_saw(tmp_path):
    """``best_by: val`` writes a ``validation.csv`` row just before each checkpoint; a kill
    between the two leaves a row the resumed run writes again. The resumed run's file equals
    the uninterrupted run's."""
    a, b = tmp_path / "a", tmp_path / "b"
    tiny = [x for x in TINY if not x.startswith("eval_episodes=")] + [
        "eval_episodes=0", "best_by=val", "demo_loss=ce"]
    assert train_cli(["--config", "best_marl", "--run-dir", str(a), *tiny]).exit_code == 0
    short = [x for x in tiny if not x.startswith("episodes=")] + ["episodes=3"]
    assert train_cli(["--config", "best_marl", "--run-dir", str(b), *short]).exit_code == 0
    val = b / "validation.csv"
    rows = val.read_text().splitlines(keepends=True)
    val.write_text("".join(rows) + rows[-1])  # the row of a checkpoint that was never written
    res = train_cli(["--resume", str(b), "episodes=6"])
    assert res.exit_code == 0, res.output
    assert val.read_text() == (a / "validation.csv").read_text()
    assert metric_rows(a) == metric_rows(b)


def test_a_run_written_before_the_new_keys_resumes_as_trained(tmp_path):
    """`dqjl train --resume` on a run folder (config.yaml and checkpoint) from before
    demo_loss / best_by / val_* existed: it continues with the margin loss and training-return
    selection it was trained with (runs.with_legacy_defaults)."""
    import yaml

    from dqjl_marl.train import checkpoint as ckpt

    legacy = [f"{k}={v}" for k, v in marl_dqfd.LEGACY_DEFAULTS.items()]
    run = tmp_path / "old"
    short = [x for x in TINY if not x.startswith("episodes=")] + ["episodes=3", *legacy]
    assert train_cli(["--config", "best_marl", "--run-dir", str(run), *short]).exit_code == 0
    data = yaml.safe_load((run / "config.yaml").read_text())
    for k in marl_dqfd.LEGACY_DEFAULTS:
        del data[k]
    (run / "config.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    fmt = marl_dqfd.MarlDQfDTrainer.CHECKPOINT_FORMAT
    for name in ("last", "best"):
        path = run / "checkpoints" / f"{name}.pt"
        payload = ckpt.load(path, fmt)
        for k in marl_dqfd.LEGACY_DEFAULTS:
            payload["config"].pop(k, None)
        ckpt.save(path, payload, fmt)
    res = train_cli(["--resume", str(run), "episodes=6"])
    assert res.exit_code == 0, res.output
    cfg = marl_dqfd.load_run_config(run)
    assert cfg.episodes == 6 and (cfg.demo_loss, cfg.best_by) == ("margin", "train")
