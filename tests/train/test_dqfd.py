"""The learning recipe's ingredients against hand computations, and smoke runs of its CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from train_helpers import metric_rows, train_cli

from dqjl_marl import core
from dqjl_marl.policies import SafeSequential
from dqjl_marl.policies.safe_sequential import safe_instructions
from dqjl_marl.train import dqfd
from dqjl_marl.train.seq_replay import SeqReplay
from dqjl_marl.train.set_networks import AttentionQNetwork, RelationQNetwork

TINY_DQFD = [
    "episodes=6", "num_envs=4", "buffer_size=400", "batch_size=16", "learning_starts=16",
    "demo_transitions=80", "pretrain_updates=3", "eval_episodes=6", "checkpoint_every=3",
    "progress=false", "eps_steps=200", "loss_log_every=5", "embed_dim=8",
]


# n-step targets ------------------------------------------------------------------------------
def _replay(rewards, ended, terminated, B=1, T=16):
    """A replay of one env column whose observation at step t is filled with t (next: t+0.5)."""
    buf = SeqReplay(T, B, (2, 6), 3, seed=0)
    for t, (r, e, term) in enumerate(zip(rewards, ended, terminated, strict=True)):
        obs = np.full((B, 2, 6), t, dtype=np.float32)
        nxt = np.full((B, 2, 6), t + 0.5, dtype=np.float32)
        buf.add(obs, np.zeros(B, dtype=np.int64), np.full(B, r, dtype=np.float32),
                np.full(B, term), np.full(B, e), nxt, np.ones((B, 3), dtype=bool),
                np.zeros(B, dtype=np.int64))
    return buf


def _all(buf: SeqReplay, n: int, gamma: float):
    """Sample until every start step has been seen; a dict start step -> sample."""
    out = {}
    for _ in range(50):
        s = buf.sample(64, n, gamma)
        for i in range(64):
            out[int(s["obs"][i, 0, 0])] = {k: v[i] for k, v in s.items()}
    return out


def test_n_step_returns_match_a_hand_computation():
    g = 0.9
    rewards = [-1.0, -2.0, -3.0, -4.0, -5.0, -6.0]
    ended = [False, False, True, False, False, False]  # episode 1: steps 0-2 (terminated)
    term = [False, False, True, False, False, False]
    got = _all(_replay(rewards, ended, term), n=3, gamma=g)
    # From step 0: the full window 0..2, which ends the episode by termination.
    assert got[0]["return"] == pytest.approx(-1 + g * -2 + g * g * -3)
    assert got[0]["terminated"] == 1.0
    assert got[0]["discount"] == pytest.approx(g**3)
    assert got[0]["next_obs"][0, 0] == pytest.approx(2.5)
    # From step 1: stops at the episode end (window 1..2, L = 2).
    assert got[1]["return"] == pytest.approx(-2 + g * -3)
    assert got[1]["discount"] == pytest.approx(g**2)
    assert got[1]["next_obs"][0, 0] == pytest.approx(2.5)
    # From step 3: a new episode, full window 3..5, bootstraps from step 5's next obs.
    assert got[3]["return"] == pytest.approx(-4 + g * -5 + g * g * -6)
    assert got[3]["terminated"] == 0.0
    assert got[3]["next_obs"][0, 0] == pytest.approx(5.5)
    # From step 5: only one step written after it (the newest): L = 1.
    assert got[5]["return"] == pytest.approx(-6.0)
    assert got[5]["discount"] == pytest.approx(g)


def test_truncated_episode_bootstraps_from_its_final_observation():
    g = 0.5
    # Step 1 ends the episode by truncation (ended, not terminated).
    got = _all(_replay([-1.0, -1.0, -7.0, -7.0], [False, True, False, False],
                       [False, False, False, False]), n=4, gamma=g)
    assert got[0]["return"] == pytest.approx(-1 + g * -1)
    assert got[0]["terminated"] == 0.0
    assert got[0]["discount"] == pytest.approx(g**2)
    assert got[0]["next_obs"][0, 0] == pytest.approx(1.5)


def test_n_step_one_is_the_one_step_target():
    got = _all(_replay([-1.0, -2.0, -3.0], [False] * 3, [False] * 3), n=1, gamma=0.99)
    for t in range(3):
        assert got[t]["return"] == pytest.approx(-(t + 1.0))
        assert got[t]["discount"] == pytest.approx(0.99)
        assert got[t]["next_obs"][0, 0] == pytest.approx(t + 0.5)


def test_ring_overwrite_never_joins_old_and_new_steps():
    # Capacity 4, 6 steps written: the ring holds steps 2..5; a window never wraps past step 5.
    got = _all(_replay([-float(t) for t in range(6)], [False] * 6, [False] * 6, T=4),
               n=4, gamma=1.0)
    assert sorted(got) == [2, 3, 4, 5]
    assert got[2]["return"] == pytest.approx(-(2 + 3 + 4 + 5))
    assert got[4]["return"] == pytest.approx(-(4 + 5))


def test_replay_state_round_trip():
    buf = _replay([-1.0, -2.0, -3.0], [False] * 3, [False] * 3)
    other = SeqReplay(16, 1, (2, 6), 3, seed=5)
    other.load_state_dict(buf.state_dict())
    a, b = buf.sample(8, 2, 0.9), other.sample(8, 2, 0.9)
    for k in a:
        assert torch.equal(a[k], b[k])


# exploration -----------------------------------------------------------------------------
def _states(model="paper", n=64, seed=0):
    p = core.load_preset(model)
    s = core.sample(p, core.keys_from_seeds(range(seed, seed + n)))
    return p, s


def _visited_states(model="paper", steps=60):
    """States along safe_sequential episodes (many of them with an instruction in progress)."""
    p, s = _states(model)
    out = []
    pol = SafeSequential()
    for _ in range(steps):
        out.append(s)
        s, _ = core.step(s, pol(s, p), p)
    return p, out


@pytest.mark.parametrize("model", ["paper", "realistic"])
def test_shield_exploration_never_picks_a_shield_masked_action(model):
    p, states = _visited_states(model)
    rng = np.random.default_rng(0)
    for s in states:
        mask = core.observation.action_mask(s)
        safe = safe_instructions(s, p)
        for _ in range(3):
            a = dqfd.exploratory_actions("shield", s, p, mask, rng)
            assert mask[np.arange(len(a)), a].all()
            K = s.n_slots
            slot = a < K
            # Every instructed slot is one the rule shield passes.
            assert safe[np.nonzero(slot)[0], a[slot]].all()


def test_candidate_and_valid_exploration_pick_valid_actions_only():
    p, states = _visited_states()
    rng = np.random.default_rng(1)
    for s in states[::5]:
        mask = core.observation.action_mask(s)
        nxt = dqfd.next_lane0_actions(s)
        demo = dqfd.demonstrator_actions(s, p)
        for kind in ("valid", "candidates"):
            a = dqfd.exploratory_actions(kind, s, p, mask, rng)
            assert mask[np.arange(len(a)), a].all()
        a = dqfd.exploratory_actions("candidates", s, p, mask, rng)
        assert ((a == s.n_slots) | (a == demo) | (a == nxt)).all()


def test_next_lane0_is_the_rearmost_instructable_lane0_vehicle():
    _p, s = _states(n=8)
    a = dqfd.next_lane0_actions(s)
    for b in range(8):
        lane0 = np.nonzero(s.real[b] & (s.lane[b] == 0))[0]
        assert a[b] == lane0[np.argmin(s.x[b, lane0])]


def test_demonstrator_actions_replay_safe_sequential():
    p, s = _states(n=32)
    pol = SafeSequential()
    while not s.done.all():
        a = dqfd.demonstrator_actions(s, p)
        assert np.array_equal(core.central_instructions(s, a), pol(s, p))
        s, _ = core.step(s, pol(s, p), p)


def test_planner_teacher_is_the_planner_as_one_scalar_action():
    """``demo_policy: planner``: the planner with :data:`dqfd.PLANNER_TEACHER` (candidates that
    instruct at most one vehicle), its rollouts drawn from the teacher stream; the scalar action
    gives back exactly the planner's instructions."""
    from dqjl_marl.policies.planner import Planner

    p, s = _states(n=16)
    teacher = dqfd.make_teacher("planner", np.random.default_rng(7))
    ref = Planner(**dqfd.PLANNER_TEACHER)
    ref.rng = np.random.default_rng(7)
    assert dqfd.make_teacher("safe_sequential", np.random.default_rng(0)) is \
        dqfd.demonstrator_actions
    for _ in range(40):
        a = teacher(s, p)
        want = ref(s, p)
        assert np.array_equal(core.central_instructions(s, a), want & ~s.done[:, None])
        s, _ = core.step(s, want, p)


def test_teacher_options_reach_the_planner():
    """``teacher`` (planner options on top of :data:`dqfd.PLANNER_TEACHER`): the planner built
    from them decides; with ``none`` as its only candidate it never instructs, where the default
    teacher does (``safe_sequential``'s first instruction at t = 0)."""
    from dqjl_marl.policies.planner import Planner

    p, s = _states(n=16)
    default = dqfd.make_teacher("planner", np.random.default_rng(7))
    assert (default(s, p) != p.K).any()
    only_none = dqfd.make_teacher("planner", np.random.default_rng(7), {"candidates": ["none"]})
    assert (only_none(s, p) == p.K).all()
    # an option changes exactly that option: the same decisions as the planner built by hand
    opts = {"collision_cost": 10000.0, "n_samples": 4}
    teacher = dqfd.make_teacher("planner", np.random.default_rng(3), opts)
    ref = Planner(**{**dqfd.PLANNER_TEACHER, **opts})
    ref.rng = np.random.default_rng(3)
    for _ in range(10):
        want = ref(s, p)
        assert np.array_equal(core.central_instructions(s, teacher(s, p)), want & ~s.done[:, None])
        s, _ = core.step(s, want, p)


def test_schedules_reach_zero_guidance():
    assert dqfd.linear(0.5, 0.0, 100, 0) == 0.5
    assert dqfd.linear(0.5, 0.0, 100, 50) == pytest.approx(0.25)
    assert dqfd.linear(0.5, 0.0, 100, 10**6) == 0.0


# demonstration loss ------------------------------------------------------------------------
def test_margin_loss_matches_a_hand_computation():
    q = torch.tensor([[1.0, 2.0, 0.5], [3.0, 0.0, 2.95]])
    mask = torch.tensor([[True, True, True], [True, False, True]])
    expert = torch.tensor([0, 0])
    got = dqfd.margin_loss(q, mask, expert, margin=0.1)
    # row 0: max(1 + 0, 2 + 0.1, 0.5 + 0.1) - 1 = 1.1; row 1: max(3, 2.95 + 0.1) - 3 = 0.05
    assert got.tolist() == pytest.approx([1.1, 0.05])
    # The masked action (row 1, action 1) is ignored even with a huge value.
    q[1, 1] = 100.0
    assert dqfd.margin_loss(q, mask, expert, margin=0.1)[1].item() == pytest.approx(0.05)


def test_margin_loss_pulls_the_expert_action_ahead():
    p, s = _states(n=16)
    net = RelationQNetwork(p, 8)
    obs = torch.from_numpy(core.observation.central(s))
    mask = torch.from_numpy(core.observation.action_mask(s))
    expert = torch.from_numpy(dqfd.demonstrator_actions(s, p))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(150):
        loss = dqfd.margin_loss(net(obs), mask, expert, 0.1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        q = torch.where(mask, net(obs), -torch.inf)
    assert (q.argmax(1) == expert).float().mean() == 1.0


def test_valid_mask_from_observations_equals_the_env_mask():
    _p, states = _visited_states(steps=40)
    for s in states[::7]:
        obs = torch.from_numpy(core.observation.central(s))
        assert torch.equal(dqfd._valid_mask(obs), torch.from_numpy(core.observation.action_mask(s)))


# networks --------------------------------------------------------------------------------
@pytest.mark.parametrize("observation", ["central", "reported"])
@pytest.mark.parametrize("cls", [RelationQNetwork, AttentionQNetwork])
def test_set_networks_are_permutation_equivariant(cls, observation):
    p, s = _states(n=4)
    torch.manual_seed(0)
    net = cls(p, 16, observation=observation).eval()
    obs = torch.from_numpy(core.observation.learner_observation(observation)[0](s))
    perm = torch.randperm(p.K)
    with torch.no_grad():
        q, qp = net(obs), net(obs[:, perm])
    assert torch.allclose(qp[:, :-1], q[:, :-1][:, perm], atol=1e-5)
    assert torch.allclose(qp[:, -1], q[:, -1], atol=1e-5)
    assert q.shape == (4, p.n_actions) and torch.isfinite(q).all()


def test_reported_observation_adds_the_reacted_flag():
    """``observation: reported``: the paper's rows plus 1 for a yielding vehicle whose reaction
    is over (it brakes), 0 otherwise, including a yielding one that still reacts."""
    _p, states = _visited_states(steps=40)
    seen = set()
    for s in states:
        obs = core.observation.central_reported(s)
        assert obs.shape == (*s.x.shape, 7)
        np.testing.assert_array_equal(obs[..., :6], core.observation.central(s))
        want = s.real & s.connected & ~s.departed & s.z & (s.reaction == 0)
        np.testing.assert_array_equal(obs[..., 6], want.astype(np.float32))
        yielding = s.real & ~s.departed & s.z
        seen |= {bool(v) for v in want[yielding]}
    assert seen == {False, True}  # both a reacting and a reacted yield were checked
    s = states[20]
    cut = s.replace(connected=np.zeros_like(s.connected))  # rho < 1: nobody can report
    assert not core.observation.central_reported(cut)[..., 6].any()
    with pytest.raises(ValueError, match="observation 'bogus' is invalid; valid: central"):
        core.observation.learner_observation("bogus")


def test_set_networks_handle_an_empty_road():
    p, _ = _states(n=1)
    obs = torch.zeros((2, p.K, 6))
    for net in (RelationQNetwork(p, 8), AttentionQNetwork(p, 8)):
        assert torch.isfinite(net(obs)).all()


# recipe and CLI ----------------------------------------------------------------------------
def test_shipped_recipe_loads_and_bad_values_name_the_key():
    from dqjl_marl.config import ConfigError
    from dqjl_marl.train.config import load_config

    cfg = load_config("best_central")
    assert isinstance(cfg, dqfd.DQfDConfig) and cfg.variant == "dqfd"
    with pytest.raises(ConfigError, match="n_step"):
        load_config("best_central", {"n_step": 0})
    with pytest.raises(ConfigError, match="explore"):
        load_config("best_central", {"explore": "bogus"})
    with pytest.raises(ConfigError, match="demo_ratio"):
        load_config("best_central", {"demo_policy": "none", "demo_transitions": 0})
    # teacher: planner options, named and checked
    cfg = load_config("distill_central", {"teacher": {"collision_cost": 10000}})
    assert cfg.teacher == {"collision_cost": 10000}
    with pytest.raises(ConfigError, match="'teacher' has unknown planner option 'bogus'; valid: "
                                          "n_samples"):
        load_config("distill_central", {"teacher": {"bogus": 1}})
    with pytest.raises(ConfigError, match=r"'teacher' .*horizon = 0 is invalid"):
        load_config("distill_central", {"teacher": {"horizon": 0}})
    with pytest.raises(ConfigError, match=r"'teacher' .*with demo_policy 'safe_sequential'"):
        load_config("best_central", {"teacher": {"horizon": 5}})
    with pytest.raises(ConfigError, match="'teacher' = 3 is invalid; valid: a mapping"):
        load_config("distill_central", {"teacher": 3})


@pytest.mark.parametrize("extra", [
    [],
    ["network=attention", "explore=shield", "guide_start=0.5", "scenario=realistic"],
    ["network=mlp", "hidden=[16]", "explore=valid", "demo_policy=none", "demo_transitions=0",
     "demo_ratio=0", "pretrain_updates=0", "dagger_weight=0", "n_step=1"],
    ["demo_policy=planner", "observation=reported", "teacher={n_samples: 4}"],
])
def test_smoke_run_trains_evaluates_and_loads_as_a_policy(tmp_path, extra):
    from dqjl_marl.train.policy import load_policy
    from dqjl_marl.train.qpolicy import QPolicy

    run = tmp_path / "run"
    res = train_cli(["--config", "best_central", "--run-dir", str(run), *TINY_DQFD, *extra])
    assert res.exit_code == 0, res.output
    for f in ("config.yaml", "metrics.csv", "eval.json", "summary.json",
              "checkpoints/best.pt", "checkpoints/last.pt"):
        assert (run / f).is_file(), f
    pol = load_policy(run)
    assert isinstance(pol, QPolicy) and pol.name.startswith("best_dqfd@")
    # At evaluation the network acts alone: the policy is the masked argmax of its Q-values.
    _p, s = _states("realistic" if "scenario=realistic" in extra else "paper", n=8)
    reported = "observation=reported" in extra
    assert dqfd.load_run_config(run).teacher == ({"n_samples": 4} if reported else {})
    assert pol.model.observation == ("reported" if reported else "central")
    obs = (core.observation.central_reported if reported else core.observation.central)(s)
    with torch.no_grad():
        q = pol.model(torch.from_numpy(obs))
    mask = torch.from_numpy(core.observation.action_mask(s))
    want = torch.where(mask, q, -torch.inf).argmax(1).numpy()
    assert np.array_equal(pol.actions(s), want)
    if not extra:  # a run folder written before the observation and teacher keys loads
        cfg = run / "config.yaml"
        cfg.write_text("".join(ln for ln in cfg.read_text().splitlines(keepends=True)
                               if not ln.startswith(("observation:", "teacher:", "risk_head:",
                                                     "risk_tau:", "risk_verify:"))))
        old = load_policy(run)
        assert old.model.observation == "central"
        assert dqfd.load_run_config(run).teacher == {}
        assert dqfd.load_run_config(run).risk_head is False
        assert dqfd.load_run_config(run).risk_verify == 0
        assert np.array_equal(old.actions(s), want)


@pytest.mark.parametrize("extra", [[], ["demo_policy=planner"], [
    "demo_policy=planner", "risk_head=true", "risk_verify=8",
    "teacher={n_samples: 4, verify_samples: 8}"]])
def test_resume_gives_the_uninterrupted_run(tmp_path, extra):
    """(With the planner teacher the run also depends on its rollouts' stream, which the
    checkpoint carries.)"""
    a, b = tmp_path / "a", tmp_path / "b"
    cmd = ["--config", "best_central", *extra]
    assert train_cli([*cmd, "--run-dir", str(a), *TINY_DQFD]).exit_code == 0
    short = [x for x in TINY_DQFD if not x.startswith("episodes=")] + ["episodes=3"]
    assert train_cli([*cmd, "--run-dir", str(b), *short]).exit_code == 0
    res = train_cli(["--resume", str(b), "episodes=6"])
    assert res.exit_code == 0, res.output
    assert metric_rows(a) == metric_rows(b)
