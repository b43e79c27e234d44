"""PQN (dqjl_marl/train/pqn.py): its Q(lambda) targets against a hand computation, its
exploration and labels, and smoke runs of its CLI (train, evaluate, resume)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from train_helpers import metric_rows, train_cli

from dqjl_marl import core
from dqjl_marl.config import ConfigError
from dqjl_marl.train import pqn
from dqjl_marl.train.registry import load_config

TINY = ["episodes=6", "num_envs=4", "rollout_steps=4", "minibatches=2", "eval_episodes=4",
        "checkpoint_every=3", "progress=false", "eps_steps=200", "loss_log_every=5",
        "embed_dim=8"]


def test_lambda_returns_by_hand():
    g, lam = 0.9, 0.5
    # One env, T = 3, no episode end: G2 = r2 + g q2; G1 = r1 + g [(1 - l) q1 + l G2]; ...
    r = torch.tensor([[1.0], [2.0], [3.0]])
    q = torch.tensor([[10.0], [20.0], [30.0]])
    no = torch.zeros(3, 1, dtype=torch.bool)
    G2 = 3 + g * 30
    G1 = 2 + g * (0.5 * 20 + 0.5 * G2)
    G0 = 1 + g * (0.5 * 10 + 0.5 * G1)
    out = pqn.lambda_returns(r, no, no, q, g, lam)
    torch.testing.assert_close(out[:, 0], torch.tensor([G0, G1, G2]))
    # lambda = 0: one-step targets; lambda = 1: the discounted sum bootstrapped at the end.
    torch.testing.assert_close(pqn.lambda_returns(r, no, no, q, g, 0.0)[:, 0],
                               r[:, 0] + g * q[:, 0])
    torch.testing.assert_close(pqn.lambda_returns(r, no, no, q, g, 1.0)[0, 0],
                               torch.tensor(1 + g * 2 + g * g * 3 + g ** 3 * 30))
    # An episode that terminates at t = 1 (no bootstrap there, nothing of t = 2 flows back), and
    # one truncated at t = 1 (bootstraps fully from its true final observation's value q1).
    term = torch.tensor([[False, False], [True, False], [False, False]])
    done = torch.tensor([[False, False], [True, True], [False, False]])
    r2, q2 = r.repeat(1, 2), q.repeat(1, 2)
    out = pqn.lambda_returns(r2, term, done, q2, g, lam)
    torch.testing.assert_close(out[1], torch.tensor([2.0, 2 + g * 20]))
    torch.testing.assert_close(out[0], torch.tensor([1 + g * (0.5 * 10 + 0.5 * 2.0),
                                                     1 + g * (0.5 * 10 + 0.5 * (2 + g * 20))]))
    torch.testing.assert_close(out[2], torch.tensor([G2, G2]))


def test_shield_exploration_only_takes_the_rule_or_nobody(tmp_path):
    # eps = 1: every action is exploratory; with explore=shield each one is "nobody" or the
    # safe_sequential action of that state (the rollout records both).
    cfg = load_config("pqn", {"eps_start": 1.0, "eps_end": 1.0, "guide_start": 0.0, "num_envs": 8,
                              "rollout_steps": 30, "embed_dim": 8, "out_dir": str(tmp_path)})
    tr = pqn.PQNTrainer(cfg, tmp_path / "run")
    r = tr._rollout()
    K = tr.params.K
    assert ((r["action"] == K) | (r["action"] == r["expert"])).all()
    assert (r["action"] != K).any() and (r["action"] == K).any()
    assert np.take_along_axis(r["mask"], r["action"][..., None], -1).all()
    tr._lock.release()


def test_bad_keys_name_the_key():
    with pytest.raises(ConfigError, match="'lam'"):
        load_config("pqn", {"lam": 1.5})
    with pytest.raises(ConfigError, match="'minibatches'"):
        load_config("pqn", {"minibatches": 10 ** 6})
    with pytest.raises(ConfigError, match="'dagger_weight'"):
        load_config("pqn", {"demo_policy": "none"})
    with pytest.raises(ConfigError, match="'guide_start'"):
        load_config("pqn", {"demo_policy": "none", "dagger_weight": 0})


def test_guided_rows_follow_the_demonstrator(tmp_path):
    cfg = load_config("pqn", {"guide_start": 1.0, "eps_start": 0.0, "eps_end": 0.0,
                              "num_envs": 8, "rollout_steps": 20, "embed_dim": 8,
                              "out_dir": str(tmp_path)})
    tr = pqn.PQNTrainer(cfg, tmp_path / "run")
    r = tr._rollout()
    assert (r["action"] == r["expert"]).all()
    tr._lock.release()


def test_train_evaluate_and_resume_gives_the_uninterrupted_run(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    res = train_cli(["--config", "pqn", "--run-dir", str(a), *TINY])
    assert res.exit_code == 0, res.output
    assert (a / "eval.json").is_file() and (a / "checkpoints" / "best.pt").is_file()
    short = [x for x in TINY if not x.startswith("episodes=")] + ["episodes=3"]
    assert train_cli(["--config", "pqn", "--run-dir", str(b), *short]).exit_code == 0
    res = train_cli(["--resume", str(b), "episodes=6"])
    assert res.exit_code == 0, res.output
    assert metric_rows(a) == metric_rows(b)
    # The run loads as the greedy masked network alone (no labels, no exploration).
    pol = pqn.load_policy(a)
    params = core.make_params("paper")
    state = core.sample(params, core.keys_from_generator(np.random.default_rng(0), 3))
    instr = pol(state, params)
    assert instr.shape == state.x.shape and instr.sum(axis=1).max() <= 1


def test_plain_pqn_runs(tmp_path):
    res = train_cli(["--config", "pqn", "--run-dir", str(tmp_path / "p"), *TINY,
                     "demo_policy=none", "dagger_weight=0", "guide_start=0", "explore=valid",
                     "network=mlp"])
    assert res.exit_code == 0, res.output
