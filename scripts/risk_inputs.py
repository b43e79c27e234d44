"""Research probe: is the risk head short of inputs the teacher's labels depend on?
(docs/results_learning.md, research log, "Session 13".)

The planner teacher's rollouts, whose collision shares are the risk head's labels, know two
things the learner's ``central`` rows do not: whether each instructed driver has reacted
(``belief=reported``; the learner's optional ``reported`` flag, docs/model.md §6) and the
scenario's background speed ``v_b``, the IDM desired speed towards which every vehicle
accelerates again (under ``realistic`` the speeds fall below it from the start, so the rows do
not show it). A risk head without them sees the mean over what they could be.

``collect`` runs a ``distill_central`` run's deployed policy (its Q-network masked by its own
head at its trained ``risk_tau``, frozen) on fresh training scenarios and labels every state
it visits as ``scripts/risk_dagger.py --labels greedy`` does (the two best valid actions by
Q-value and the action taken, 32 teacher rollouts each), storing the rows with both extra
columns. ``fit`` trains fresh risk heads of the run's shape on those labels alone, one per
input set (``central``; ``reported``: + the reacted flag; ``reported_vb``: + ``v_b``), on the
same bootstrap rows (paired), and masks the run's Q-network with each at ``TAU``:

    python scripts/risk_inputs.py collect RUN STEPS OUT.pt
    python scripts/risk_inputs.py fit RUN OUT.pt UPDATES SCENARIOS TAU [INPUTS,...]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.core import observation as obs_mod
from dqjl_marl.core.observation import action_mask
from dqjl_marl.policies import rollout
from dqjl_marl.train import dqfd
from dqjl_marl.train.central_dqn import greedy_actions
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.resolve import resolve_policy
from dqjl_marl.train.risk_head import RiskMaskedQ
from dqjl_marl.train.set_networks import RelationQNetwork
from dqjl_marl.train.teachers import PlannerTeacher

sys.path.insert(0, str(Path(__file__).parent))
from policy_probe import report, scenarios
from risk_dagger import advance, label_actions
from risk_refit import train_head, val_loss

V_SCALE = 10.0  # m/s per unit of the v_b column


def with_vb(state) -> np.ndarray:
    """``(B, K, 8)``: the ``reported`` rows and ``v_b / V_SCALE`` (zero on empty rows)."""
    rep = obs_mod.central_reported(state)
    act = (state.real & ~state.departed).astype(np.float32)
    vb = (np.asarray(state.v_b, dtype=np.float32)[:, None] / V_SCALE) * act
    return np.concatenate([rep, vb[..., None]], axis=-1)


# probe-only input set, registered so that the set networks and QPolicy read it as any other
obs_mod.LEARNER_OBSERVATIONS["reported_vb"] = (with_vb, (*obs_mod.REPORTED_FEATURES, "v_b"))
INPUTS = {"central": 6, "reported": 7, "reported_vb": 8}


class FirstColumns(torch.nn.Module):
    """A network of the ``central`` rows reading the first six columns of wider rows."""

    def __init__(self, net: torch.nn.Module, observation: str) -> None:
        super().__init__()
        self.net, self.n_slots, self.observation = net, net.n_slots, observation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs[..., : obs_mod.CENTRAL_DIM])


def collect(run: str, steps: int, out: str, envs: int = 32, verify: int = 32) -> None:
    torch.set_num_threads(1)
    if Path(out).exists():
        raise SystemExit(f"OUT {out} exists; pick a new file (nothing was written)")
    model, cfg, params = dqfd.load_model(Path(run), "best")
    model.eval()
    teacher = PlannerTeacher(np.random.default_rng([cfg.seed, 9202]), cfg.teacher,
                                  record=True)
    scen_rng = np.random.default_rng([cfg.seed, 9201])  # fresh training scenarios
    s = core.sample(params, core.keys_from_generator(scen_rng, envs))
    rows, ns, ks = [], [], []
    episodes = collisions = 0
    t0 = time.perf_counter()
    for step in range(steps):
        obs, mask = obs_mod.central(s), action_mask(s)
        with torch.no_grad():
            q = model.q(torch.from_numpy(obs))
        taken = greedy_actions(model, obs, mask)
        teacher.counts = (np.zeros((envs, params.n_actions)), np.zeros((envs, params.n_actions)))
        teacher.verify(s, params, label_actions(q, mask, taken, 2), verify)
        n, k = teacher.counts
        keep = n.sum(axis=1) > 0
        rows.append(with_vb(s)[keep])
        ns.append(n[keep])
        ks.append(k[keep])
        s, done, hit = advance(s, taken, params, scen_rng)
        episodes, collisions = episodes + done, collisions + hit
        if (step + 1) % 250 == 0 or step + 1 == steps:
            print(f"step {step + 1}: {sum(len(r) for r in rows)} label rows, {episodes} "
                  f"episodes, {collisions} collided, {time.perf_counter() - t0:.0f} s",
                  flush=True)
    torch.save({"obs": torch.from_numpy(np.concatenate(rows)),
                "n": torch.from_numpy(np.concatenate(ns)).float(),
                "k": torch.from_numpy(np.concatenate(ks)).float(),
                "run": run, "steps": steps, "episodes": episodes, "collided": collisions}, out)
    print(f"wrote {out}", flush=True)


def fit(run: str, labels: str, updates: int, which: str, tau: float,
        inputs: list[str]) -> None:
    torch.set_num_threads(1)
    model, cfg, params = dqfd.load_model(Path(run), "best")
    data = torch.load(labels, map_location="cpu", weights_only=False)
    obs, n, k = data["obs"], data["n"], data["k"]
    N = obs.shape[0]
    g = torch.Generator().manual_seed(cfg.seed)
    perm = torch.randperm(N, generator=g)
    val, train = perm[: N // 10], perm[N // 10:]
    boot = train[torch.randint(train.numel(), (train.numel(),), generator=g)]
    batches = torch.randint(boot.numel(), (updates, 128), generator=g)  # paired across inputs
    state = scenarios(which, params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    heads_path = Path(labels).with_suffix(f".heads{updates}.pt")
    saved = torch.load(heads_path, weights_only=True) if heads_path.exists() else {}
    for name in inputs:
        F = INPUTS[name]
        torch.manual_seed(cfg.seed + 100)
        head = RelationQNetwork(params, cfg.embed_dim, observation=name)
        rep = {"obs": obs[..., :F], "n": n, "k": k}
        if name in saved:
            head.load_state_dict(saved[name])
        else:
            t = time.perf_counter()
            train_head(head, rep, (boot[i] for i in batches), cfg.lr, cfg.grad_clip)
            print(f"{name}: {updates} updates in {time.perf_counter() - t:.0f} s", flush=True)
            saved[name] = head.state_dict()
            torch.save(saved, heads_path)
        head.eval()
        print(f"{name}: val loss {val_loss(head, rep, val):.4f} ({val.numel()} of {N} rows)",
              flush=True)
        masked = RiskMaskedQ(FirstColumns(model.q, name), head, tau)
        masked.observation = name
        report(f"{run} inputs {name:11s} tau {tau:.3f}", QPolicy(masked, name=f"{name}@{tau}"),
               params, state, siren)


if __name__ == "__main__":
    a = sys.argv[1:]
    if a[0] == "collect":
        collect(a[1], int(a[2]), a[3])
    elif a[0] == "fit":
        fit(a[1], a[2], int(a[3]), a[4], float(a[5]),
            a[6].split(",") if len(a) > 6 else list(INPUTS))
    else:
        raise SystemExit(f"command {a[0]!r} is invalid; valid: collect, fit")
