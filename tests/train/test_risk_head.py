"""The learned risk head of the centralized learning recipe (``risk_head``): its loss, its mask,
its labels (the planner teacher's rollout counts) against hand computations, and a smoke run."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from train_helpers import train_cli

from dqjl_marl import core
from dqjl_marl.policies.planner import Planner
from dqjl_marl.policies.rules import to_central_action
from dqjl_marl.train import dqfd
from dqjl_marl.train.risk_head import RiskMaskedQ, RiskReplay, risk_loss

TINY = [
    "episodes=6", "num_envs=4", "buffer_size=400", "batch_size=16", "learning_starts=16",
    "demo_transitions=80", "pretrain_updates=3", "eval_episodes=4", "checkpoint_every=3",
    "progress=false", "eps_steps=200", "loss_log_every=5", "embed_dim=8",
    "demo_policy=planner", "teacher={n_samples: 4, verify_samples: 8}", "risk_head=true",
    "risk_verify=8",
    # the recipe without its stages after training (its defaults run them); each test that
    # wants one names it after TINY (the last value of a key wins)
    "risk_observation=central", "q_refit_steps=0", "risk_rounds=0", "risk_ensemble=1",
]


def _states(model="realistic", n=16, seed=0):
    p = core.load_preset(model)
    return p, core.sample(p, core.keys_from_seeds(range(seed, seed + n)))


LOGITS = torch.tensor([[0.0, 2.0, -1.0], [1.0, 0.5, 3.0]])
N = torch.tensor([[8.0, 0.0, 4.0], [2.0, 6.0, 0.0]])
K = torch.tensor([[2.0, 0.0, 1.0], [0.0, 6.0, 0.0]])


def _hand_risk_loss(weight: float = 0.0) -> float:
    """``-mean [(1 + w s) (s log p + (1 - s) log(1 - p))]`` over the labelled actions of
    ``LOGITS``, ``N``, ``K``, ``s = k / n``."""
    want, total = 0.0, 0.0
    for i in range(2):
        for a in range(3):
            p = 1 / (1 + math.exp(-LOGITS[i, a].item()))
            ni, ki = N[i, a].item(), K[i, a].item()
            if ni > 0:
                sh = ki / ni
                want -= (1 + weight * sh) * (sh * math.log(p) + (1 - sh) * math.log(1 - p))
                total += 1
    return want / total


def test_risk_loss_matches_a_hand_computation():
    """Cross-entropy against each labelled action's collision share ``k / n``, the labelled
    actions weighing the same: ``-mean [s log p + (1 - s) log(1 - p)]``, ``s = k / n``; actions
    without rollouts carry no weight, and 4 collisions in 8 rollouts weigh as 128 in 256."""
    want = _hand_risk_loss()
    assert risk_loss(LOGITS, N, K).item() == pytest.approx(want, rel=1e-6)
    assert risk_loss(LOGITS, N * 32, K * 32).item() == pytest.approx(want, rel=1e-6)


def test_weighted_risk_loss_matches_a_hand_computation():
    """``weight`` w: each labelled action's cross-entropy times ``1 + w k / n``, still divided
    by the number of labelled actions; ``weight=0`` is the plain loss."""
    assert risk_loss(LOGITS, N, K, weight=10).item() == pytest.approx(_hand_risk_loss(10),
                                                                      rel=1e-6)
    assert risk_loss(LOGITS, N, K, weight=0).item() == risk_loss(LOGITS, N, K).item()


class _Const(torch.nn.Module):
    def __init__(self, out: torch.Tensor) -> None:
        super().__init__()
        self.out, self.n_slots = out, out.shape[-1] - 1

    def forward(self, obs):
        return self.out.expand(obs.shape[0], -1)


def test_risk_mask_vetoes_the_risky_actions_but_never_nobody():
    q = _Const(torch.tensor([[5.0, 4.0, 3.0, 0.0]]))
    # predicted risks 0.9, 0.01, 0.5 and 0.99 (nobody)
    risk = _Const(torch.logit(torch.tensor([[0.9, 0.01, 0.5, 0.99]])))
    out = RiskMaskedQ(q, risk, 0.05)(torch.zeros(2, 3, 6))
    low = torch.finfo(out.dtype).min
    assert out[0].tolist() == [low, 4.0, low, 0.0]
    assert out.argmax(-1).tolist() == [1, 1]
    everything = _Const(torch.logit(torch.tensor([[0.9, 0.9, 0.9, 0.9]])))
    assert RiskMaskedQ(q, everything, 0.05)(torch.zeros(1, 3, 6)).argmax(-1).item() == 3


def test_planner_teacher_counts_are_its_rollouts():
    """``counts`` (n, k) per row and scalar action, recomputed by hand from a planner with the
    same stream: every rollout of a candidate counts for that candidate's scalar action, every
    colliding one in ``k``; recording changes none of the teacher's decisions."""
    p, s = _states()
    opts = {"n_samples": 4, "verify_samples": 8}
    teacher = dqfd.make_teacher("planner", np.random.default_rng(5), opts, record=True)
    ref = Planner(**{**dqfd.PLANNER_TEACHER, **opts})
    ref.rng = np.random.default_rng(5)
    seen = 0
    for _ in range(30):
        ref.hit_log = []
        want = ref(s, p)
        a = teacher(s, p)
        assert np.array_equal(core.central_instructions(s, a), want & ~s.done[:, None])
        n, k = teacher.counts
        hn = np.zeros_like(n)
        hk = np.zeros_like(k)
        for rows, cands, hits in ref.hit_log:
            for j, row in enumerate(rows):
                for c in range(cands.shape[0]):
                    full = np.zeros((s.batch_size, p.K), dtype=bool)
                    full[row] = cands[c, j]
                    act = to_central_action(s, full)[row]
                    hn[row, act] += hits.shape[2]
                    hk[row, act] += hits[j, c].sum()
        assert np.array_equal(n, hn) and np.array_equal(k, hk)
        assert (k <= n).all()
        seen += int((n > 0).any(axis=1).sum())
        s, _ = core.step(s, want, p)
    assert seen > 0


def test_verify_adds_rollouts_of_the_students_actions_where_the_teacher_ran_few():
    """``risk_verify``: ``samples`` more rollouts, counted for each live row's given scalar
    action that is not nobody and has fewer than ``samples`` rollouts (an action given twice is
    rolled out once), recounted from a planner with the same stream; nothing else changes."""
    p, s = _states(n=24)
    opts = {"n_samples": 4, "verify_samples": 8}
    teacher = dqfd.make_teacher("planner", np.random.default_rng(3), opts, record=True)
    ref = Planner(**{**dqfd.PLANNER_TEACHER, **opts})
    ref.rng = np.random.default_rng(3)
    rng = np.random.default_rng(0)
    K, samples, checked = p.K, 6, 0
    for _ in range(25):
        ref(s, p)
        teacher(s, p)
        n0, k0 = (c.copy() for c in teacher.counts)
        mask = core.observation.action_mask(s)
        acts = np.stack([np.array([rng.choice(np.nonzero(m)[0]) for m in mask])
                         for _ in range(2)])
        acts[1, ::3] = acts[0, ::3]  # the same action twice: one set of rollouts
        teacher.verify(s, p, acts, samples)
        n, k = teacher.counts
        want = sorted({(b, int(a)) for a_row in acts for b, a in enumerate(a_row)
                       if a != K and not s.done[b] and n0[b, a] < samples})
        hn, hk = n0.copy(), k0.copy()
        if want:
            rows = np.array([b for b, _ in want])
            cols = np.array([a for _, a in want])
            instr = np.zeros((len(want), K), dtype=bool)
            instr[np.arange(len(want)), cols] = True
            hits = ref.collision_hits(s, p, rows, instr, samples)
            assert hits.shape == (len(want), samples)
            for j, (b, a) in enumerate(want):
                hn[b, a] += samples
                hk[b, a] += hits[j].sum()
            checked += len(want)
        assert np.array_equal(n, hn) and np.array_equal(k, hk)
        assert (n[:, K] == n0[:, K]).all() and (k <= n).all()
        s, _ = core.step(s, core.central_instructions(s, acts[0]), p)
        if s.done.all():
            break
    assert checked > 0


def test_risk_replay_keeps_the_rolled_out_rows_and_round_trips():
    buf = RiskReplay(5, (3, 6), 4, seed=0)
    obs = np.arange(4 * 18, dtype=np.float32).reshape(4, 3, 6)
    n = np.array([[0, 0, 0, 0], [4, 0, 0, 4], [0, 0, 0, 0], [8, 8, 0, 8]], dtype=float)
    k = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [0, 8, 0, 0]], dtype=float)
    buf.add(obs, n, k)
    assert len(buf) == 2
    assert torch.equal(buf.obs[:2], torch.from_numpy(obs[[1, 3]]))
    assert torch.equal(buf.k[1], torch.tensor([0.0, 8.0, 0.0, 0.0]))
    for _ in range(2):
        buf.add(obs, n, k)  # 6 rows into 5 places: the oldest is overwritten
    assert len(buf) == 5 and buf.pos == 1
    other = RiskReplay(5, (3, 6), 4, seed=9)
    other.load_state_dict(buf.state_dict())
    a, b = buf.sample(7), other.sample(7)
    assert all(torch.equal(a[key], b[key]) for key in a)


def test_bad_risk_values_name_the_key():
    from dqjl_marl.config import ConfigError
    from dqjl_marl.train.config import load_config

    assert load_config("best_central").risk_head is False
    with pytest.raises(ConfigError, match=r"'risk_head' .*demo_policy is planner"):
        load_config("best_central", {"risk_head": True})
    for tau in (0.0, 1.0):
        with pytest.raises(ConfigError, match=r"'risk_tau'.*\(0, 1\)"):
            load_config("distill_central", {"risk_tau": tau})
    with pytest.raises(ConfigError, match=r"'risk_verify'.*with risk_head true"):
        load_config("best_central", {"risk_verify": 8})
    with pytest.raises(ConfigError, match=r"'risk_verify'.*>= 1 rollouts"):
        load_config("distill_central", {"risk_verify": -1})
    assert load_config("distill_central", {"risk_verify": 32}).risk_verify == 32


def test_smoke_run_learns_a_risk_head_that_masks_the_greedy_action(tmp_path):
    """The run trains the risk head (its weights move from their initialisation), saves it in
    the model, and the loaded greedy policy never takes an action the head vetoes."""
    from dqjl_marl.train.policy import load_policy
    from dqjl_marl.train.qpolicy import QPolicy

    run = tmp_path / "run"
    res = train_cli(["--config", "distill_central", "--run-dir", str(run), *TINY])
    assert res.exit_code == 0, res.output
    assert (run / "eval.json").is_file()
    pol = load_policy(run)
    assert isinstance(pol, QPolicy) and isinstance(pol.model, RiskMaskedQ)
    torch.manual_seed(0)
    fresh = dqfd.make_model(dqfd.load_run_config(run), core.load_preset("realistic"))
    moved = [not torch.equal(a, b) for a, b in zip(pol.model.risk.parameters(),
                                                    fresh.risk.parameters(), strict=True)]
    assert any(moved)
    p, s = _states(n=32)
    for _ in range(40):
        obs = torch.from_numpy(core.observation.central(s))
        with torch.no_grad():
            veto = pol.model.veto(obs).numpy()
        a = pol.actions(s)
        assert not veto[np.arange(len(a)), a].any()
        s, _ = core.step(s, core.central_instructions(s, a), p)
        if s.done.all():
            break


def test_risk_observation_gives_the_head_its_own_rows_and_the_q_network_its_own():
    """``risk_observation: reported``: the model reads the wider ``reported`` rows, the
    Q-network their ``central`` columns only, the risk head all of them (the reacted flag
    moves the risk logits, never the Q-values); a run written before the key gets its
    ``observation``'s value (as ``risk_tau``, the key is read only with a risk head)."""
    from dqjl_marl.config import ConfigError
    from dqjl_marl.runs import with_legacy_defaults
    from dqjl_marl.train.config import load_config
    from dqjl_marl.train.risk_head import Columns

    cfg = load_config("distill_central", {"risk_observation": "reported", "embed_dim": 8})
    p, s = _states(n=8)
    torch.manual_seed(0)
    model = dqfd.make_model(cfg, p).eval()
    assert model.observation == "reported"
    assert isinstance(model.q, Columns) and model.risk.observation == "reported"
    obs = torch.from_numpy(core.observation.central_reported(s))
    flipped = obs.clone()
    flipped[..., -1] = 1.0 - flipped[..., -1]
    with torch.no_grad():
        assert torch.equal(model.q(obs), model.q.net(obs[..., :6]))
        assert torch.equal(model.q(obs), model.q(flipped))
        assert not torch.equal(model.risk(obs), model.risk(flipped))
        expect = torch.where(model.veto(obs), torch.finfo(torch.float32).min, model.q(obs))
        assert torch.equal(model(obs), expect)
    plain = dqfd.make_model(load_config("distill_central", {"embed_dim": 8,
                                                           "risk_observation": "central"}), p)
    assert plain.observation == "central" and not isinstance(plain.q, Columns)
    assert with_legacy_defaults(dqfd.DQfDConfig, {"observation": "reported"})[
        "risk_observation"] == "reported"
    with pytest.raises(ConfigError, match=r"risk_observation"):
        load_config("distill_central", {"risk_observation": "local"})


def test_smoke_run_with_a_reported_risk_head(tmp_path):
    """A run whose risk head reads ``reported`` trains, stores 7-column risk rows, and loads
    as a policy reading those rows."""
    from dqjl_marl.train import checkpoint as ckpt
    from dqjl_marl.train.policy import load_policy

    run = tmp_path / "run"
    res = train_cli(["--config", "distill_central", "--run-dir", str(run), *TINY,
                     "risk_observation=reported", "eval_episodes=0"])
    assert res.exit_code == 0, res.output
    data = ckpt.load(run / "checkpoints" / "last.pt", dqfd.DQfDTrainer.CHECKPOINT_FORMAT)
    assert data["risk"]["replay"]["obs"].shape[-1] == 7
    pol = load_policy(run)
    assert pol.model.observation == "reported"
    _, s = _states(n=4)
    assert pol.observe(s).shape[-1] == 7 and pol.actions(s).shape == (4,)
