"""The Q-network's refit on the run's teacher labels after training (``q_refit_steps``,
dqjl_marl/train/q_refit.py): the stored labels and the "next" pull-over against hand checks,
the fit, and smoke runs of the stage added to a finished run, reused on resume, and followed
by a risk round that deploys the refit network."""

from __future__ import annotations

import json

import pytest
import torch
from test_risk_head import TINY
from train_helpers import train_cli

from dqjl_marl import core
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train import dqfd, q_refit
from dqjl_marl.train.config import load_config
from dqjl_marl.train.seq_replay import SeqReplay

ROUNDS = ["risk_round_steps=3", "risk_round_updates=5"]


def test_stored_labels_skip_empty_states_and_unfilled_steps():
    buf = SeqReplay(4, 2, (3, 6), 4, seed=0)
    obs = torch.zeros((2, 3, 6))
    obs[0, 0, 0] = 5.0  # env 0 holds a vehicle; env 1 is an empty road
    for t in range(3):
        buf.add(obs.numpy(), torch.tensor([t, 3]).numpy(), torch.zeros(2).numpy(),
                torch.zeros(2, dtype=torch.bool).numpy(), torch.zeros(2, dtype=torch.bool).numpy(),
                obs.numpy(), torch.ones((2, 4), dtype=torch.bool).numpy(),
                torch.tensor([t, 3]).numpy())
    got_obs, got_label = q_refit.stored_labels([buf, None])
    assert got_obs.shape == (3, 3, 6) and got_label.tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="q_refit"):
        q_refit.stored_labels([SeqReplay(2, 2, (3, 6), 4, seed=0)])


def test_rearmost_lane0_is_the_instructable_lane0_row_furthest_back():
    # rows [x, y, v, z, ...]: slot 0 lane 0 at x=50, slot 1 lane 1 at 10, slot 2 lane 0 at 20
    # but already instructed (z = 1), slot 3 lane 0 at 30
    obs = torch.zeros((2, 4, 6))
    obs[0, :, 0] = torch.tensor([50.0, 10.0, 20.0, 30.0])
    obs[0, :, 1] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    obs[0, 2, 3] = 1.0
    obs[1, 1, 0], obs[1, 1, 1] = 40.0, 1.0  # only a lane-1 vehicle: no "next"
    mask = dqfd._valid_mask(obs)
    nxt, has = q_refit.rearmost_lane0(obs, mask)
    assert has.tolist() == [True, False] and int(nxt[0]) == 3


def test_refit_fits_the_labels_and_is_seeded():
    p = core.load_preset("realistic")
    cfg = load_config("distill_central", {"embed_dim": 8, "q_refit_steps": 60,
                                          "q_refit_batch": 32, "lr": 3e-2})
    s = core.sample(p, core.keys_from_seeds(range(200)))
    obs = torch.from_numpy(core.observation.central(s))
    mask = dqfd._valid_mask(obs)
    # the label: the rearmost lane-0 vehicle where there is one, else nobody
    nxt, has = q_refit.rearmost_lane0(obs, mask)
    label = torch.where(has, nxt, torch.full_like(nxt, p.K))
    net, rec = q_refit.refit(cfg, p, obs, label)
    net2, _ = q_refit.refit(cfg, p, obs, label)
    bad = label.clone()
    bad[0] = int((~mask[0]).nonzero()[0])  # a label its mask forbids: dropped, counted
    assert q_refit.refit(cfg, p, obs, bad)[1]["masked_labels_dropped"] == 1
    sd2 = net2.state_dict()
    assert all(torch.equal(v, sd2[k]) for k, v in net.state_dict().items())
    train_acc = q_refit.accuracy(net, obs, label)
    assert train_acc["all"] > 0.8 and not net.training
    assert rec["held_out"]["states"] == 200 // q_refit.HELD_OUT and rec["steps"] == 60
    assert "before" not in rec and rec["masked_labels_dropped"] == 0


def test_bad_refit_values_name_the_key():
    from dqjl_marl.config import ConfigError

    no_demos = {"demo_policy": "none", "demo_transitions": 0, "demo_ratio": 0,
                "pretrain_updates": 0, "dagger_weight": 0}
    with pytest.raises(ConfigError, match=r"'q_refit_steps' .*demo_policy"):
        load_config("best_central", {**no_demos, "q_refit_steps": 5})
    with pytest.raises(ConfigError, match=r"'q_refit_steps'"):
        load_config("distill_central", {"q_refit_steps": -1})
    with pytest.raises(ConfigError, match=r"'q_refit_batch' .*>= 1"):
        load_config("distill_central", {"q_refit_batch": 0})
    assert load_config("distill_central").q_refit_steps == 8000


def test_refit_added_to_a_finished_run_then_a_round(tmp_path):
    """``q_refit_steps`` on a finished run: ``best`` gets the refit Q-network and keeps
    training's head; a resume with a risk round reuses the refit (bit for bit) and deploys it;
    the plain rounds' folder of the same ``best`` is left as it was."""
    run = tmp_path / "run"
    res = train_cli(["--config", "distill_central", "--run-dir", str(run), *TINY, *ROUNDS,
                     "eval_episodes=0", "risk_rounds=1"])
    assert res.exit_code == 0, res.output
    plain = next((run / "risk_rounds").iterdir())
    plain_files = {f.name: f.read_bytes() for f in plain.iterdir()}
    res = train_cli(["--resume", str(run), "q_refit_steps=20", "q_refit_batch=8",
                     "risk_rounds=0"])
    assert res.exit_code == 0, res.output
    folder = run / "risk_rounds" / f"{plain.name}_refit20b8"
    assert (folder / "online.pt").read_bytes() == plain_files["online.pt"]
    fmt = dqfd.DQfDTrainer.CHECKPOINT_FORMAT
    online = ckpt.load(folder / "online.pt", fmt)["model"]
    best = ckpt.load(run / "checkpoints" / "best.pt", fmt)["model"]
    saved = torch.load(folder / "q_refit.pt", weights_only=False)
    for key, v in best.items():
        if key.startswith("risk."):
            assert torch.equal(v, online[key])  # training's head, not the plain round's
        else:
            assert torch.equal(v, saved["q"][key[len("q."):]])
    assert any(not torch.equal(best[k], online[k]) for k in best if k.startswith("q."))
    rec = json.loads((run / "summary.json").read_text())["q_refit"]
    assert rec["steps"] == 20 and 0 <= rec["held_out"]["all"] <= 1 and "before" in rec
    refit_bytes = (folder / "q_refit.pt").read_bytes()
    res = train_cli(["--resume", str(run), "risk_rounds=1"])
    assert res.exit_code == 0, res.output
    assert (folder / "q_refit.pt").read_bytes() == refit_bytes
    assert (folder / "labels_1.pt").is_file() and (folder / "head_1.pt").is_file()
    best = ckpt.load(run / "checkpoints" / "best.pt", fmt)["model"]
    head1 = torch.load(folder / "head_1.pt", weights_only=False)["head"]
    for key, v in best.items():
        want = head1[key[len("risk."):]] if key.startswith("risk.") else saved["q"][key[2:]]
        assert torch.equal(v, want)
    assert {f.name: f.read_bytes() for f in plain.iterdir()} == plain_files
