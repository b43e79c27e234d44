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

``refit STEPS RUN ...``: the same network (``central``) trained from scratch on every
planner-labelled state stored in the runs' ``last`` checkpoints (their replay and
demonstrations: the DAgger states of ``distill_central`` runs), batch 256, 5% held out; scored
on the 120 scenarios and on the 500 ``heldout`` scenarios (the training distribution).

``bias RUN[:CHECKPOINT] DELTA ...``: a run's network with ``DELTA`` added to its "nobody"
output (a shifted decision threshold), scored on the 500 ``heldout`` scenarios.

``agree SEED STEPS``: the teacher's own consistency: along teacher-driven episodes (as
``collect``) every state is labelled twice more by planners with other rollout streams;
prints how often the labels agree, overall and where one of them instructs.

    python scripts/distill_probe.py agree 3 150
    python scripts/distill_probe.py collect 1 800 labels_1.npz
    python scripts/distill_probe.py collect 2 700 labels_2.npz
    python scripts/distill_probe.py train reported 4000 labels_1.npz labels_2.npz
    python scripts/distill_probe.py refit 6000 RUN_A RUN_B RUN_C
    python scripts/distill_probe.py bias RUN 0 0.5 1 2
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
from dqjl_marl.train import dqfd
from dqjl_marl.train.dqfd_learner import _valid_mask
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.resolve import resolve_policy
from dqjl_marl.train.set_networks import RelationQNetwork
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
        explore = rng.random(B) < 0.15
        if explore.any():
            a = np.where(explore, dqfd.exploratory_actions("candidates", s, p, mask, rng), a)
        s, _ = core.step(s, core.central_instructions(s, a), p)
        if s.done.any():
            s = core.where(s.done, core.sample(p, core.keys_from_generator(rng, B)), s)
        if (it + 1) % 100 == 0 or it + 1 == steps:
            np.savez(out, **{k: np.concatenate(v) for k, v in rows.items()})
            print(f"{it + 1} steps ({time.perf_counter() - t0:.0f} s)", flush=True)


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


def fit(model, obs, label, mask, val, tr, steps: int, batch: int, every: int) -> None:
    """Masked cross-entropy on the labels ``tr`` (Adam lr 1e-3, cosine decay, grad norm 10);
    the accuracy on the held-out labels ``val`` every ``every`` steps and at the end."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(0)
    nobody = model.n_actions - 1
    for it in range(steps):
        idx = tr[torch.randint(len(tr), (batch,), generator=g)]
        loss = torch.nn.functional.cross_entropy(masked_values(model(obs[idx]), mask[idx]),
                                                 label[idx])
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        sched.step()
        if (it + 1) % every == 0 or it + 1 == steps:
            with torch.no_grad():
                pred = torch.cat([masked_values(model(obs[c]), mask[c]).argmax(1)
                                  for c in val.split(4096)])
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


def refit(steps: int, runs: list[str]) -> None:
    torch.set_num_threads(1)
    obs_l, lab_l = [], []
    for r in runs:
        data = torch.load(Path(r) / "checkpoints" / "last.pt", weights_only=False)
        for key in ("buffer", "demos"):
            buf = data[key]
            n = int(buf["filled"])
            obs_l.append(buf["obs"][:n].reshape(-1, *buf["obs"].shape[2:]))
            lab_l.append(buf["expert"][:n].reshape(-1))
    obs, label = torch.cat(obs_l), torch.cat(lab_l)
    mask = _valid_mask(obs)
    p = core.load_preset("realistic")
    print(f"{len(obs)} labels, {int((label != p.K).sum())} of them instruct", flush=True)
    torch.manual_seed(0)
    perm = torch.randperm(len(obs))
    val, tr = perm[: len(obs) // 20], perm[len(obs) // 20:]
    model = RelationQNetwork(p, 64)
    fit(model, obs, label, mask, val, tr, steps, 256, 2000)
    score(model, "refit", "paper_grid", 14)
    score(model, "refit", "heldout", 1)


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
    elif cmd == "agree":
        agree(int(sys.argv[2]), int(sys.argv[3]))
    elif cmd == "train":
        train(sys.argv[2], int(sys.argv[3]), sys.argv[4:])
    elif cmd == "refit":
        refit(int(sys.argv[2]), sys.argv[3:])
    elif cmd == "bias":
        bias(sys.argv[2], [float(x) for x in sys.argv[3:]])
    else:
        raise SystemExit(__doc__)
