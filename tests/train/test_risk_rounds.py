"""The risk head's DAgger rounds after training (``risk_rounds``, dqjl_marl/train/risk_rounds.py):
the labelled actions and the labels against hand checks, the fit, and smoke runs of the stage
in training, on resume with more rounds, and added to a run trained without it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from test_risk_head import TINY, _states
from train_helpers import train_cli

from dqjl_marl import core
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train import dqfd, risk_rounds
from dqjl_marl.train.config import load_config
from dqjl_marl.train.teachers import PlannerTeacher

ROUNDS = ["risk_round_steps=3", "risk_round_updates=5"]
CENTRAL = {"embed_dim": 8, "risk_observation": "central"}  # a head reading central rows


def test_label_actions_are_the_two_best_valid_and_the_one_taken():
    q = torch.tensor([[5.0, 1.0, 3.0, 0.0], [9.0, 2.0, 1.0, 0.0], [0.0, 0.0, 0.0, -1.0]])
    mask = np.array([[True, True, True, True], [False, True, False, True],
                     [False, False, False, True]])
    taken = np.array([1, 3, 3])
    got = risk_rounds.label_actions(q, mask, taken)
    # row 0: 0 and 2 by value; row 1: 1, then nobody (3), the best valid two; row 2: only
    # nobody is valid, so its best repeats
    np.testing.assert_array_equal(got, [[0, 1, 3], [2, 3, 3], [1, 3, 3]])


def test_collected_labels_are_rollouts_of_the_labelled_actions():
    """Every stored row has ``rollouts`` rollouts on each labelled non-nobody action and none
    elsewhere; collisions never exceed rollouts; the policy's episodes are counted."""
    p = core.load_preset("realistic")
    cfg = load_config("distill_central", CENTRAL)
    torch.manual_seed(0)
    model = dqfd.make_model(cfg, p).eval()
    teacher = PlannerTeacher(np.random.default_rng(1), {"n_samples": 4}, record=True)
    obs_fn = core.observation.central
    lab = risk_rounds.collect(model, obs_fn, p, teacher, np.random.default_rng(2), 4, 3, 5)
    n, k = lab["n"].numpy(), lab["k"].numpy()
    assert lab["obs"].shape[1:] == (p.K, 6) and len(n) == len(lab["obs"]) > 0
    assert set(np.unique(n)) <= {0.0, 5.0} and (k <= n).all() and (n[:, -1] == 0).all()
    # the first step's rows: exactly the labelled actions of the first state
    s = core.sample(p, core.keys_from_generator(np.random.default_rng(2), 3))
    obs, valid = obs_fn(s), core.observation.action_mask(s)
    with torch.no_grad():
        q = model.q(torch.from_numpy(obs))
    taken = dqfd.cdqn.greedy_actions(model, obs, valid)
    want = np.zeros((3, p.n_actions), dtype=bool)
    for row in risk_rounds.label_actions(q, valid, taken):
        want[np.arange(3), row] = True
    want[:, -1] = False
    first = want.any(axis=1)
    np.testing.assert_array_equal(n[: first.sum()] > 0, want[first])
    np.testing.assert_array_equal(lab["obs"][: first.sum()].numpy(), obs[first])


def test_fit_lowers_the_risk_loss_on_its_labels():
    p = core.load_preset("realistic")
    cfg = load_config("distill_central", CENTRAL)
    s = core.sample(p, core.keys_from_seeds(range(40)))
    obs = torch.from_numpy(core.observation.central(s))
    n = torch.full((40, p.n_actions), 8.0)
    k = torch.zeros_like(n)
    k[:, 0] = 8.0  # slot 0 always collides, every other action never
    torch.manual_seed(0)
    head = dqfd.make_model(cfg, p).risk
    with torch.no_grad():
        before = float(risk_rounds.risk_loss(head(obs), n, k))
    val = risk_rounds.fit(head, [{"obs": obs, "n": n, "k": k}], 40, 8, 3e-2, 10.0,
                          torch.Generator().manual_seed(0))
    with torch.no_grad():
        after = float(risk_rounds.risk_loss(head(obs), n, k))
    assert after < 0.5 * before and val < before and not head.training


def test_bad_round_values_name_the_key():
    from dqjl_marl.config import ConfigError

    with pytest.raises(ConfigError, match=r"'risk_rounds' .*risk_head true"):
        load_config("best_central", {"risk_rounds": 2})
    with pytest.raises(ConfigError, match=r"'risk_rounds' .*risk_verify >= 1"):
        load_config("distill_central", {"risk_rounds": 1, "risk_verify": 0})
    for key in ("risk_round_steps", "risk_round_updates"):
        with pytest.raises(ConfigError, match=rf"'{key}' .*>= 1"):
            load_config("distill_central", {key: 0})
    assert load_config("distill_central").risk_rounds == 3  # the recipe runs three


def _stage(run):
    return next((run / "risk_rounds").iterdir())


def test_rounds_added_to_a_finished_run_then_more_rounds(tmp_path):
    """``risk_rounds=1`` on a run trained without the stage keeps training's best as
    ``online.pt``, keeps its Q-network bit for bit and puts the round's head into ``best``; a
    second resume with one more round reuses round 1's files; then ``risk_ensemble``
    (:func:`_ensemble_then_back`)."""
    from dqjl_marl.train.policy import load_policy

    run = tmp_path / "run"
    res = train_cli(["--config", "distill_central", "--run-dir", str(run), *TINY, *ROUNDS,
                     "risk_observation=reported", "eval_episodes=0"])
    assert res.exit_code == 0, res.output
    assert not (run / "risk_rounds").exists()
    before = (run / "checkpoints" / "best.pt").read_bytes()
    res = train_cli(["--resume", str(run), "risk_rounds=1"])
    assert res.exit_code == 0, res.output
    folder = _stage(run)
    assert (folder / "online.pt").read_bytes() == before  # training's best, kept as it was
    lab1 = (folder / "labels_1.pt").read_bytes()
    res = train_cli(["--resume", str(run), "risk_rounds=2"])
    assert res.exit_code == 0, res.output
    assert (folder / "labels_1.pt").read_bytes() == lab1
    fmt = dqfd.DQfDTrainer.CHECKPOINT_FORMAT
    online = ckpt.load(folder / "online.pt", fmt)["model"]
    best = ckpt.load(run / "checkpoints" / "best.pt", fmt)["model"]
    head2 = torch.load(folder / "head_2.pt", weights_only=False)["head"]
    for key, v in best.items():
        if key.startswith("q."):
            assert torch.equal(v, online[key])
        else:
            assert torch.equal(v, head2[key[len("risk."):]])
    assert any(not torch.equal(best[k], online[k]) for k in best if k.startswith("risk."))
    records = json.loads((folder / "rounds.json").read_text())
    assert [r["round"] for r in records] == [1, 2]
    assert all(r["label_rows"] > 0 and 0 <= r["veto_share"] <= 1 for r in records)
    summary = json.loads((run / "summary.json").read_text())
    assert [r["round"] for r in summary["risk_rounds"]] == [1, 2]
    assert [h["changed"] for h in json.loads((run / "resumes.json").read_text())] == [
        {"risk_rounds": [0, 1]}, {"risk_rounds": [1, 2]}]
    pol = load_policy(run)
    assert pol.model.observation == "reported"
    assert all(torch.equal(pol.model.state_dict()[k], v) for k, v in best.items())
    _ensemble_then_back(run, folder, 2)


def test_mean_risk_masks_where_the_mean_probability_exceeds_tau():
    from dqjl_marl.train.risk_head import MeanRisk, RiskMaskedQ

    class Const(torch.nn.Module):
        def __init__(self, logits):
            super().__init__()
            self.logits = torch.tensor(logits)
            self.n_slots = len(logits) - 1

        def forward(self, obs):
            return self.logits.expand(*obs.shape[:-2], -1)

    # probabilities 0.01 / 0.05 per action: means 0.03, 0.01, 0.05 (nobody: never masked)
    p1, p2 = torch.tensor([0.01, 0.01, 0.09]), torch.tensor([0.05, 0.01, 0.01])
    mean = MeanRisk([Const(torch.logit(p1).tolist()), Const(torch.logit(p2).tolist())])
    obs = torch.zeros(4, 2, 3)
    assert torch.allclose(torch.sigmoid(mean(obs)), ((p1 + p2) / 2).expand(4, -1), atol=1e-6)
    model = RiskMaskedQ(Const([1.0, 2.0, 0.0]), mean, 0.02)
    assert model.veto(obs)[0].tolist() == [True, False, False]


def test_risk_heads_of_reads_the_ensemble_size():
    from dqjl_marl.train.dqfd_learner import risk_heads_of

    assert risk_heads_of({"q.w": 0, "risk.net.w": 0}) == 1
    assert risk_heads_of({"q.w": 0, **{f"risk.heads.{i}.net.w": 0 for i in range(3)}}) == 3
    assert risk_heads_of({}) == 1


def test_bad_ensemble_values_name_the_key():
    from dqjl_marl.config import ConfigError

    with pytest.raises(ConfigError, match=r"'risk_ensemble' .*risk_rounds >= 1"):
        load_config("distill_central", {"risk_rounds": 0, "risk_ensemble": 2})
    for bad in (0, risk_rounds.MAX_ENSEMBLE + 1):
        with pytest.raises(ConfigError, match=r"'risk_ensemble' .*1, or 2 to"):
            load_config("distill_central", {"risk_rounds": 1, "risk_ensemble": bad})
    assert load_config("distill_central").risk_ensemble == 3


def _ensemble_then_back(run, folder, R):
    """``risk_ensemble=3`` on ``run`` (its rounds done, the last ``R``) deploys the mean of
    round R's head and two further fits (seeded apart, saved beside it); ``risk_ensemble=1``
    later puts the one head back, bit for bit, and reuses every file; the evaluated policy
    loads either shape."""
    from dqjl_marl.train.policy import load_policy

    fmt = dqfd.DQfDTrainer.CHECKPOINT_FORMAT
    single = ckpt.load(run / "checkpoints" / "best.pt", fmt)["model"]
    res = train_cli(["--resume", str(run), "risk_ensemble=3"])
    assert res.exit_code == 0, res.output
    head = (folder / f"head_{R}.pt").read_bytes()
    heads = [torch.load(folder / name, weights_only=True)["head"]
             for name in (f"head_{R}.pt", f"head_{R}_2.pt", f"head_{R}_3.pt")]
    best = ckpt.load(run / "checkpoints" / "best.pt", fmt)["model"]
    for key, v in best.items():
        if key.startswith("q."):
            assert torch.equal(v, single[key])
        else:
            i, rest = key[len("risk.heads."):].split(".", 1)
            assert torch.equal(v, heads[int(i)][rest])
    assert any(not torch.equal(heads[0][k], heads[1][k]) for k in heads[0])  # other fits
    assert len(json.loads((folder / "rounds.json").read_text())[-1]["ensemble_val_loss"]) == 2
    pol = load_policy(run)
    obs = torch.rand(5, pol.model.n_slots, 7)  # reported rows: the model's widest
    with torch.no_grad():
        p = torch.stack([torch.sigmoid(h(obs)) for h in pol.model.risk.heads]).mean(0)
        assert torch.allclose(torch.sigmoid(pol.model.risk(obs)), p, atol=1e-5)
    res = train_cli(["--resume", str(run), "risk_ensemble=1"])
    assert res.exit_code == 0, res.output
    assert (folder / f"head_{R}.pt").read_bytes() == head
    best = ckpt.load(run / "checkpoints" / "best.pt", fmt)["model"]
    assert best.keys() == single.keys()
    assert all(torch.equal(best[k], single[k]) for k in single)
    assert json.loads((folder / "rounds.json").read_text())[-1]["ensemble_val_loss"] == []
    assert load_policy(run).model.risk.__class__.__name__ != "MeanRisk"


def test_the_recipe_as_shipped_runs_its_stages_from_scratch(tmp_path):
    """``dqjl train --config distill_central`` with its own stage defaults (``q_refit_steps``,
    three ``risk_rounds``, ``risk_ensemble: 3``, a ``reported`` risk head; only the sizes are
    tiny): the run ends with the refit, three rounds and a ``best`` of three heads that loads
    as the evaluated policy."""
    from dqjl_marl.train.dqfd_learner import risk_heads_of
    from dqjl_marl.train.policy import load_policy

    stage_keys = ("risk_observation", "q_refit_steps", "risk_rounds", "risk_ensemble")
    tiny = [x for x in TINY if x.partition("=")[0] not in stage_keys]
    cfg = load_config("distill_central")
    assert (cfg.risk_observation, cfg.risk_rounds, cfg.risk_ensemble) == ("reported", 3, 3)
    run = tmp_path / "run"
    res = train_cli(["--config", "distill_central", "--run-dir", str(run), *tiny, *ROUNDS,
                     "q_refit_steps=20", "q_refit_batch=16", "eval_episodes=0"])
    assert res.exit_code == 0, res.output
    folder = _stage(run)
    assert (folder / "q_refit.pt").is_file() and (folder / "head_3_3.pt").is_file()
    assert [r["round"] for r in json.loads((folder / "rounds.json").read_text())] == [1, 2, 3]
    best = ckpt.load(run / "checkpoints" / "best.pt", dqfd.DQfDTrainer.CHECKPOINT_FORMAT)
    assert risk_heads_of(best["model"]) == 3
    pol = load_policy(run)
    assert len(pol.model.risk.heads) == 3 and pol.model.observation == "reported"
    _, s = _states(n=4)
    assert pol.actions(s).shape == (4,)
