"""Offline distillation of the planner teacher on ``realistic``: the observation probe of
docs/results_learning.md (research log, "Session 7").

``collect SEED STEPS OUT.npz``: 32 training-distribution episodes at a time driven by the
planner teacher (``dqfd.PLANNER_TEACHER``) with 15% exploratory actions (``candidates`` set);
every visited state is stored with its ``reacted`` flags and labelled with the teacher's action
(saved every 100 batched steps, so a stopped collection keeps what it has).

``train OBSERVATION STEPS FILE.npz ...``: a relation network (``observation``: central |
reported) trained with the masked cross-entropy on the labels (batch 128, Adam lr 1e-3 with a
cosine decay, 10% of the labels held out), then the greedy network alone scored on every 14th
``paper_grid`` scenario (120) against siren, like ``scripts/policy_probe.py``.

``refit STEPS NET EMBED PAIR RUN ...``: a relation network (``central``; ``NET`` ``relation``,
the recipes' network, ``kinematic``, the same with :class:`KinematicRelation`'s predicted
gaps among its pair features, or ``twohop``, :class:`TwoHopRelation`'s two rounds over
pairs; row codes ``EMBED`` wide, pair codes ``PAIR``; the recipes' network is 64 and 32)
trained from scratch on every
planner-labelled state stored in the runs' ``last`` checkpoints (their replay and
demonstrations: the DAgger states of ``distill_central`` runs), batch 256, 5% held out; scored
on the 120 scenarios and on the 500 ``heldout`` scenarios (the training distribution). Besides
the accuracy it counts, on the training and the held-out labels, the states in which the
network pulls the rearmost instructable lane-0 vehicle over (the planner's ``next``) where
the label says nobody.

``bias RUN[:CHECKPOINT] DELTA ...``: a run's network with ``DELTA`` added to its "nobody"
output (a shifted decision threshold), scored on the 500 ``heldout`` scenarios.

``collect_risk SEED STEPS OUT.npz``: as ``collect``, and for every state in which the teacher
ran rollouts, the number of its rollouts per candidate action and how many of them collided
(:attr:`Planner.last_hits`; the first round's 8 samples, and the check's 256 where it ran).

``risk STEPS FILE.npz ...``: two relation networks trained on those files: one with the
masked cross-entropy on the teacher's labels (as ``train``), one that regresses each
labelled action's collision share (binary cross-entropy with logits, weighted by the number
of rollouts). Prints how well the second ranks the held-out actions (AUC of "risk >= 0.2"
against "risk < 0.05"), then scores the first alone and the first with every action whose
predicted risk exceeds ``tau`` (0.05, 0.2) masked, on the 120 and the 500 ``heldout``
scenarios.

``fitcheck RUN``: how a run's ``last`` network fits its own stored labels (replay and
demonstrations, rows on the road only): accuracy, the states labelled nobody in which it pulls
the rearmost instructable lane-0 vehicle over, and the teacher's pull-overs of that vehicle
it misses.

``agree SEED STEPS``: the teacher's own consistency: along teacher-driven episodes (as
``collect``) every state is labelled twice more by planners with other rollout streams;
prints how often the labels agree, overall and where one of them instructs.

    python scripts/distill_probe.py agree 3 150
    python scripts/distill_probe.py collect 1 800 labels_1.npz
    python scripts/distill_probe.py collect 2 700 labels_2.npz
    python scripts/distill_probe.py train reported 4000 labels_1.npz labels_2.npz
    python scripts/distill_probe.py collect_risk 11 400 risk_11.npz
    python scripts/distill_probe.py collect_risk 12 400 risk_12.npz
    python scripts/distill_probe.py risk 4000 risk_11.npz risk_12.npz
    python scripts/distill_probe.py refit 6000 relation 64 32 RUN_A RUN_B RUN_C
    python scripts/distill_probe.py bias RUN 0 0.5 1 2
    python scripts/distill_probe.py fitcheck RUN
    python scripts/distill_probe.py riskfit 8000 relation 64 32 RISK_RUN_A RISK_RUN_B
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.policies import rollout
from dqjl_marl.suites import load_suite
from dqjl_marl.train import dqfd, q_refit
from dqjl_marl.train.dqfd_learner import _valid_mask
from dqjl_marl.train.q_refit import rearmost_lane0
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.resolve import resolve_policy
from dqjl_marl.train.set_networks import GAP_SCALE, RelationQNetwork, _block
from dqjl_marl.train.updaters import masked_values

B = 32


def collect(seed: int, steps: int, out: str) -> None:
    p = core.load_preset("realistic")
    rng = np.random.default_rng(seed)
    teacher = dqfd.make_teacher("planner", np.random.default_rng(seed + 1000))
    s = core.sample(p, core.keys_from_generator(rng, B))
    rows: dict[str, list] = {"obs": [], "reacted": [], "action": [], "mask": []}
    t0 = time.perf_counter()
    for it in range(steps):
        mask = core.observation.action_mask(s)
        a = teacher(s, p)
        for k, v in (("obs", core.observation.central(s)),
                     ("reacted", core.observation.reacted(s)), ("action", a), ("mask", mask)):
            rows[k].append(v)
        s = advance(s, a, p, mask, rng)
        save(out, rows, it, steps, 100, t0)


def advance(s, a, p, mask, rng):
    """One batched step of a teacher-driven collection: 15% of the actions replaced by
    exploratory ones (``candidates`` set), finished rows refilled with fresh episodes."""
    explore = rng.random(B) < 0.15
    if explore.any():
        a = np.where(explore, dqfd.exploratory_actions("candidates", s, p, mask, rng), a)
    s, _ = core.step(s, core.central_instructions(s, a), p)
    if s.done.any():
        s = core.where(s.done, core.sample(p, core.keys_from_generator(rng, B)), s)
    return s


def save(out: str, rows: dict, it: int, steps: int, every: int, t0: float) -> None:
    """Write what a collection has every ``every`` steps and at its end."""
    if (it + 1) % every == 0 or it + 1 == steps:
        np.savez(out, **{k: np.concatenate(v) for k, v in rows.items()})
        print(f"{it + 1} steps ({time.perf_counter() - t0:.0f} s)", flush=True)


def collect_risk(seed: int, steps: int, out: str) -> None:
    p = core.load_preset("realistic")
    rng = np.random.default_rng(seed)
    teacher = dqfd.PlannerTeacher(np.random.default_rng(seed + 1000), record=True)
    s = core.sample(p, core.keys_from_generator(rng, B))
    rows: dict[str, list] = {"obs": [], "action": [], "mask": [], "n": [], "k": []}
    t0 = time.perf_counter()
    for it in range(steps):
        mask = core.observation.action_mask(s)
        a = teacher(s, p)
        n, k = teacher.counts
        live = ~s.done
        for key, v in (("obs", core.observation.central(s)), ("action", a), ("mask", mask),
                       ("n", n), ("k", k)):
            rows[key].append(v[live])
        s = advance(s, a, p, mask, rng)
        save(out, rows, it, steps, 50, t0)


class _RiskVeto(torch.nn.Module):
    """A policy network whose actions with a predicted collision risk above ``tau`` are masked
    (nobody never is): both parts are learned networks, nothing else decides."""

    def __init__(self, policy: torch.nn.Module, risk: torch.nn.Module, tau: float) -> None:
        super().__init__()
        self.policy, self.risk, self.tau = policy, risk, tau
        self.n_slots = policy.n_slots
        self.observation = "central"

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        q = self.policy(obs)
        veto = torch.sigmoid(self.risk(obs)) > self.tau
        veto[..., -1] = False
        return torch.where(veto, torch.full_like(q, -1e9), q)


def risk(steps: int, files: list[str]) -> None:
    torch.set_num_threads(1)
    data = [np.load(f) for f in files]
    obs = torch.from_numpy(np.concatenate([d["obs"] for d in data]))
    label = torch.from_numpy(np.concatenate([d["action"] for d in data])).long()
    mask = torch.from_numpy(np.concatenate([d["mask"] for d in data]))
    n = torch.from_numpy(np.concatenate([d["n"] for d in data])).float()
    k = torch.from_numpy(np.concatenate([d["k"] for d in data])).float()
    p = core.load_preset("realistic")
    torch.manual_seed(0)
    perm = torch.randperm(len(obs))
    val, tr = perm[: len(obs) // 10], perm[len(obs) // 10:]
    print(f"{len(obs)} states, {int((n > 0).any(1).sum())} with rollouts", flush=True)
    policy = RelationQNetwork(p, 64)
    fit(policy, obs, label, mask, val, tr, steps, 128, 2000)
    risk_net = RelationQNetwork(p, 64)
    fit_risk(risk_net, obs, n, k, tr, steps)
    with torch.no_grad():
        pred = torch.sigmoid(risk_net(obs[val]))
    risk_report("risk network, held-out", pred, n[val], k[val])
    for suite_name, every in (("paper_grid", 14), ("heldout", 1)):
        score(policy, "policy alone", suite_name, every)
        for tau in (0.05, 0.2):
            score(_RiskVeto(policy, risk_net, tau), f"policy, risk veto {tau}", suite_name, every)


def fit_risk(risk_net, obs, n, k, tr, steps: int) -> None:
    """Fit ``risk_net`` to the rollouts' collision shares (binary cross-entropy weighted by the
    rollouts: the recipe's ``risk_loss``) on the states ``tr`` with rollouts; batch 256, Adam
    1e-3 with a cosine decay, gradients clipped at 10."""
    from dqjl_marl.train.risk_head import risk_loss

    opt = torch.optim.Adam(risk_net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(1)
    tr_r = tr[(n[tr] > 0).any(1)]
    for _ in range(steps):
        idx = tr_r[torch.randint(len(tr_r), (256,), generator=g)]
        loss = risk_loss(risk_net(obs[idx]), n[idx], k[idx])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(risk_net.parameters(), 10.0)
        opt.step()
        sched.step()
    risk_net.eval()


def risk_report(name: str, pred, n, k) -> None:
    """AUC of the predicted risks ``pred`` separating labelled actions with a collision share
    >= 0.2 from those < 0.05, and the predictions per band of the labelled share."""
    share = k / n.clamp(min=1)
    hi, lo = pred[(n > 0) & (share >= 0.2)], pred[(n > 0) & (share < 0.05)]
    if len(hi) * len(lo) > 4e8:  # the pairwise AUC on a sample of the low side
        lo = lo[torch.randperm(len(lo), generator=torch.Generator().manual_seed(0))[:20000]]
    auc = (hi[:, None] > lo[None, :]).float().mean().item() if len(hi) and len(lo) else float("nan")
    print(f"{name} actions: {len(hi)} with risk >= 0.2, {int(((n > 0) & (share < 0.05)).sum())}"
          f" below 0.05; AUC {auc:.3f}", flush=True)
    for a, b in ((0, 1e-3), (1e-3, 0.05), (0.05, 0.2), (0.2, 0.5), (0.5, 1.01)):
        sel = (n > 0) & (share >= a) & (share < b)
        if sel.any():
            q = pred[sel]
            print(f"  labelled share [{a:g}, {b:g}): {int(sel.sum())} actions, predicted mean "
                  f"{q.mean():.3f}, median {q.median():.3f}, above 0.05: "
                  f"{100 * (q > 0.05).float().mean():.0f}%", flush=True)


def riskfit(steps: int, net: str, embed: int, pair: int, runs: list[str]) -> None:
    """The risk labels a ``risk_head`` run stored (its checkpoint's risk replay): how well the
    run's own head fits them, and a network fitted offline to them (90% of the states; the
    other 10% held out)."""
    torch.set_num_threads(1)
    obs_l, n_l, k_l = [], [], []
    for r in runs:
        data = torch.load(Path(r) / "checkpoints" / "last.pt", weights_only=False)
        rb = data["risk"]["replay"]
        obs_l.append(rb["obs"])
        n_l.append(rb["n"])
        k_l.append(rb["k"])
        model, _, _ = dqfd.load_model(Path(r), "last")
        with torch.no_grad():
            pred = torch.sigmoid(model.risk(rb["obs"]))
        risk_report(f"{r}'s own risk head, its training", pred, rb["n"], rb["k"])
    obs, n, k = torch.cat(obs_l), torch.cat(n_l), torch.cat(k_l)
    p = core.load_preset("realistic")
    val, tr = split(len(obs), 10)
    risk_net = make_probe_net(net, p, embed, pair)
    fit_risk(risk_net, obs, n, k, tr, steps)
    with torch.no_grad():
        for name, idx in (("training", tr), ("held-out", val)):
            pred = torch.sigmoid(risk_net(obs[idx]))
            risk_report(f"offline {net} {embed}/{pair}, {name}", pred, n[idx], k[idx])


def agree(seed: int, steps: int) -> None:
    p = core.load_preset("realistic")
    rng = np.random.default_rng(seed)
    teacher, again_a, again_b = (dqfd.make_teacher("planner", np.random.default_rng(seed + k))
                                 for k in (1000, 2000, 3000))
    s = core.sample(p, core.keys_from_generator(rng, B))
    same = both = n_ins = same_ins = 0
    for _ in range(steps):
        live = ~s.done
        a, b = again_a(s, p)[live], again_b(s, p)[live]
        ins = (a != p.K) | (b != p.K)
        same += int((a == b).sum())
        both += int(live.sum())
        n_ins += int(ins.sum())
        same_ins += int(((a == b) & ins).sum())
        act = teacher(s, p)
        s, _ = core.step(s, core.central_instructions(s, act), p)
        if s.done.any():
            s = core.where(s.done, core.sample(p, core.keys_from_generator(rng, B)), s)
    print(f"{both} states: the two labels agree in {100 * same / both:.1f}%; where either "
          f"instructs ({n_ins} states) in {100 * same_ins / max(n_ins, 1):.1f}%")


def train(observation: str, steps: int, files: list[str]) -> None:
    torch.set_num_threads(1)
    data = [np.load(f) for f in files]
    obs = np.concatenate([d["obs"] for d in data])
    if observation == "reported":
        reacted = np.concatenate([d["reacted"] for d in data]).astype(np.float32)
        obs = np.concatenate([obs, reacted[..., None]], axis=-1)
    obs = torch.from_numpy(obs)
    label = torch.from_numpy(np.concatenate([d["action"] for d in data])).long()
    mask = torch.from_numpy(np.concatenate([d["mask"] for d in data]))
    p = core.load_preset("realistic")
    torch.manual_seed(0)
    model = RelationQNetwork(p, 64, observation=observation)
    perm = torch.randperm(len(obs))
    val, tr = perm[: len(obs) // 10], perm[len(obs) // 10:]
    print(f"{len(obs)} labels, {int((label != p.K).sum())} of them instruct", flush=True)
    fit(model, obs, label, mask, val, tr, steps, 128, 1000)
    score(model, f"observation {observation}", "paper_grid", 14)


def fit(model, obs, label, mask, val, tr, steps: int, batch: int, every: int,
        weight: float = 1.0) -> None:
    """Masked cross-entropy on the labels ``tr`` (Adam lr 1e-3, cosine decay, grad norm 10),
    the labels that instruct somebody weighted ``weight`` (nobody's: 1); the accuracy on the
    held-out labels ``val`` every ``every`` steps and at the end."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(0)
    nobody = model.n_actions - 1
    cls = torch.full((model.n_actions,), float(weight))
    cls[nobody] = 1.0
    for it in range(steps):
        idx = tr[torch.randint(len(tr), (batch,), generator=g)]
        loss = torch.nn.functional.cross_entropy(masked_values(model(obs[idx]), mask[idx]),
                                                 label[idx], weight=cls)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        sched.step()
        if (it + 1) % every == 0 or it + 1 == steps:
            pred = greedy(model, obs, mask, val)
            ok = pred == label[val]
            ins = label[val] != nobody
            print(f"step {it + 1}: held-out label accuracy {ok.float().mean():.3f}, on the "
                  f"instruct labels {ok[ins].float().mean():.3f}", flush=True)
    model.eval()


def score(model, label: str, suite_name: str, every: int) -> None:
    """The greedy network alone on every ``every``-th scenario of a suite, against siren."""
    p = core.load_preset("realistic")
    suite = load_suite(suite_name)
    state = suite.build(np.arange(0, len(suite), every), params=p)
    _, siren, _ = rollout(p, resolve_policy("siren"), state, seed=0)
    _, m, _ = rollout(p, QPolicy(model, name="distilled"), state, seed=0)
    e = m["emv_passing_time"]
    red, ci, n = core.paired_reduction(siren["emv_passing_time"], e)
    print(f"{label}, {suite_name} every {every}: return {m['return'].mean():.1f}, collisions "
          f"{100 * m['collided'].mean():.1f}%, EMV {np.nanmean(e):.2f} s, passes "
          f"{100 * np.isfinite(e).mean():.1f}%, vs siren {red:+.1f} ± {ci:.1f}% (n = {n})",
          flush=True)


class KinematicRelation(RelationQNetwork):
    """The relation network with three more pair features: the bumper gap from ``j``'s front to
    ``i``'s rear predicted for the moment ``i`` would stop if instructed now, after a reaction
    of ``T`` = 0.6, 2.3 or 5.3 s (about the 25%, 63% and 90% points of the geometric reaction)
    and braking at its nominal ``b*``, with ``j`` keeping its speed; in units of 4 m, clamped
    to +-10. Small and positive: ``j`` arrives right behind the spot where ``i`` stops."""

    N_PAIR = RelationQNetwork.N_PAIR + 3
    REACTIONS = (0.6, 2.3, 5.3)

    def pair_features(self, obs: torch.Tensor) -> torch.Tensor:
        g = super().pair_features(obs)
        x, v, b, length = obs[..., 0], obs[..., 2], obs[..., 4].clamp(min=0.5), obs[..., 5]
        brake = v / b  # seconds of braking
        out = []
        for t in self.REACTIONS:
            rear_i = x + v * t + v * brake / 2 - length  # (N, K_i): i's rear where it stops
            x_j = x.unsqueeze(1) + v.unsqueeze(1) * (t + brake).unsqueeze(2)  # (N, K_i, K_j)
            out.append(((rear_i.unsqueeze(2) - x_j) / (2 * GAP_SCALE)).clamp(-10, 10))
        return torch.cat([g, torch.stack(out, dim=-1)], dim=-1)


class TwoHopRelation(RelationQNetwork):
    """The relation network with a second round over the pairs: the pair layer applied again
    to the first round's row codes (and the same pair features), pooled, mixed and added to the
    codes, so that row ``i``'s code sees what row ``j``'s code saw of the others (e.g. the
    vehicles behind the lane-1 vehicle behind ``i``)."""

    def __init__(self, params, embed_dim: int = 64, pair_dim: int = 32) -> None:
        super().__init__(params, embed_dim, pair_dim)
        e, p = embed_dim, pair_dim
        self.pair_i2 = torch.nn.Linear(e, p)
        self.pair_j2 = torch.nn.Linear(e, p, bias=False)
        self.pair_g2 = torch.nn.Linear(self.N_PAIR, p, bias=False)
        self.mix2 = torch.nn.Sequential(_block(e + 2 * p, e), _block(e, e))

    def encode(self, obs: torch.Tensor):
        emb, active = super().encode(obs)
        g = self.pair_features(obs)
        codes = torch.relu(self.pair_i2(emb).unsqueeze(2) + self.pair_j2(emb).unsqueeze(1)
                           + self.pair_g2(g))
        mean, mx = self.pool(codes, active)
        return emb + self.mix2(torch.cat([emb, mean, mx], dim=-1)), active


def greedy(model, obs, mask, idx) -> torch.Tensor:
    """The network's masked greedy actions on the states ``idx`` (the q_refit stage's)."""
    return q_refit.greedy(model, obs[idx], mask[idx])


def wrong_pullovers(model, obs, label, mask, idx, pred=None) -> tuple[int, int]:
    """``(n, m)``: of the states ``idx``, ``m`` are labelled nobody, and in ``n`` of them the
    network's greedy action (``pred``, computed if not given) is the rearmost instructable
    lane-0 vehicle."""
    pred = greedy(model, obs, mask, idx) if pred is None else pred
    nxt, has = rearmost_lane0(obs[idx], mask[idx])
    nobody = label[idx] == model.n_slots
    n = int((nobody & has & (pred == nxt)).sum())
    return n, int(nobody.sum())


def split(n: int, every: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(held-out, training)`` indices: a seeded permutation of ``n``, its first ``n //
    every`` held out (the torch seed is reset to 0 first, as the network's init then is)."""
    torch.manual_seed(0)
    perm = torch.randperm(n)
    return perm[: n // every], perm[n // every:]


def make_probe_net(net: str, p, embed: int, pair: int):
    """``relation`` (the recipes'), ``kinematic`` or ``twohop``, of width ``embed``/``pair``."""
    nets = {"relation": RelationQNetwork, "kinematic": KinematicRelation,
            "twohop": TwoHopRelation}
    return nets[net](p, embed, pair)


def stored_labels(runs: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(obs, label)``: every state stored in the runs' ``last`` checkpoints (their replay and
    demonstrations, padding rows included) and its teacher label."""
    obs_l, lab_l = [], []
    for r in runs:
        data = torch.load(Path(r) / "checkpoints" / "last.pt", weights_only=False)
        for key in ("buffer", "demos"):
            buf = data[key]
            n = int(buf["filled"])
            obs_l.append(buf["obs"][:n].reshape(-1, *buf["obs"].shape[2:]))
            lab_l.append(buf["expert"][:n].reshape(-1))
    return torch.cat(obs_l), torch.cat(lab_l)


def refit(steps: int, net: str, embed: int, pair: int, runs: list[str]) -> None:
    torch.set_num_threads(1)
    obs, label = stored_labels(runs)
    mask = _valid_mask(obs)
    p = core.load_preset("realistic")
    print(f"{len(obs)} labels, {int((label != p.K).sum())} of them instruct", flush=True)
    val, tr = split(len(obs), 20)
    model = make_probe_net(net, p, embed, pair)
    fit(model, obs, label, mask, val, tr, steps, 256, 2000)
    for name, idx in (("training", tr), ("held-out", val)):
        n, m = wrong_pullovers(model, obs, label, mask, idx)
        print(f"{name} labels: 'next' pulled over in {n} of the {m} states labelled nobody")
    score(model, f"refit {net} {embed}/{pair}", "paper_grid", 14)
    score(model, f"refit {net} {embed}/{pair}", "heldout", 1)


def fitcheck(run: str) -> None:
    torch.set_num_threads(1)
    model = dqfd.load_model(Path(run), "last")[0]
    data = torch.load(Path(run) / "checkpoints" / "last.pt", weights_only=False)
    for key in ("buffer", "demos"):
        buf = data[key]
        n = int(buf["filled"])
        obs = buf["obs"][:n].reshape(-1, *buf["obs"].shape[2:])
        label = buf["expert"][:n].reshape(-1)
        live = obs.abs().sum((-1, -2)) > 0
        obs, label = obs[live], label[live]
        mask = _valid_mask(obs)
        idx = torch.arange(len(obs))
        pred = greedy(model, obs, mask, idx)
        wrong, nobody = wrong_pullovers(model, obs, label, mask, idx, pred)
        nxt, has = rearmost_lane0(obs, mask)
        is_next = (label == nxt) & has
        missed = int((is_next & (pred != label)).sum())
        print(f"{key}: {len(label)} states, accuracy {(pred == label).float().mean():.4f}; "
              f"'next' pulled over in {wrong} of the {nobody} labelled nobody; the teacher's "
              f"'next' missed in {missed} of {int(is_next.sum())}", flush=True)


class _NobodyBias(torch.nn.Module):
    """A network with ``delta`` added to its last ("nobody") output."""

    def __init__(self, model: torch.nn.Module, delta: float) -> None:
        super().__init__()
        self.model, self.delta = model, delta
        self.n_slots = model.n_slots
        self.observation = getattr(model, "observation", "central")

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        q = self.model(obs).clone()
        q[..., -1] += self.delta
        return q


def bias(spec: str, deltas: list[float]) -> None:
    torch.set_num_threads(1)
    run, _, ckpt = spec.partition(":")
    model = dqfd.load_model(Path(run), ckpt or "best")[0]
    for d in deltas:
        score(_NobodyBias(model, d), f"{Path(run).name} nobody bias {d}", "heldout", 1)


if __name__ == "__main__":
    cmd = sys.argv[1] if len(sys.argv) > 1 else ""
    if cmd == "collect":
        collect(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    elif cmd == "collect_risk":
        collect_risk(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    elif cmd == "risk":
        risk(int(sys.argv[2]), sys.argv[3:])
    elif cmd == "agree":
        agree(int(sys.argv[2]), int(sys.argv[3]))
    elif cmd == "train":
        train(sys.argv[2], int(sys.argv[3]), sys.argv[4:])
    elif cmd == "refit":
        refit(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), sys.argv[6:])
    elif cmd == "riskfit":
        riskfit(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), sys.argv[6:])
    elif cmd == "fitcheck":
        fitcheck(sys.argv[2])
    elif cmd == "bias":
        bias(sys.argv[2], [float(x) for x in sys.argv[3:]])
    else:
        raise SystemExit(__doc__)
