"""Research probe: does a risk head that sees where each vehicle will be when a yielder stops
resolve the fatal pull-overs? (docs/results_learning.md, research log, "Session 13".)

Session 12 found the masked policy's remaining collisions are pipelined pull-overs of a lane-0
vehicle with a moving lane-1 vehicle behind, which the run's risk head (a relation network of
the Q-network's shape) rates 0.1-5% where the teacher's rollouts say 9-91%. Whether such a
pull-over collides depends on where the lane-1 vehicle is when the yielder has stopped and
moves over: a product of the yielder's speed and stopping time with the other vehicle's speed,
which the relation network's one linear pair layer cannot form. This probe fits fresh risk
heads whose pair layer also sees those projected gaps (:class:`ProjectedRelation`), or of the
run's own architecture (``relation``, the control), on a run's risk replay, and masks the run's
Q-network with each head alone:

    python scripts/risk_features.py ARCH RUN[+LABELRUN...] FITS UPDATES SCENARIOS TAU [OUT.pt]

``ARCH``: ``relation`` | ``projected``. The heads fit on the listed runs' replays (the
first run's Q-network is masked), each on a bootstrap of 90% of the rows (the held-out 10%'s
loss is printed); ``SCENARIOS`` as in ``scripts/policy_probe.py``. The heads are saved to
``OUT.pt`` (default ``RUN/risk_<ARCH>_F<FITS>.pt``) and reloaded from there when it exists;
more heads are added only to a file this probe wrote for the same ``ARCH`` (any other, e.g.
``risk_refit.py``'s, is read, never rewritten).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import torch

from dqjl_marl import core
from dqjl_marl.policies import rollout
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.dqfd import DQfDTrainer
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.resolve import resolve_policy
from dqjl_marl.train.risk_head import RiskMaskedQ
from dqjl_marl.train.set_networks import GAP_SCALE, RelationQNetwork

sys.path.insert(0, str(Path(__file__).parent))
from policy_probe import policy, report, scenarios
from risk_refit import train_head, union, val_loss

QUANTILES = (0.25, 0.5, 0.75)
"""Reaction-time quantiles at which the yielder's stop is projected."""


class ProjectedRelation(RelationQNetwork):
    """The relation network with six more pair features: for the yielder ``i`` (if instructed
    now) stopping after a reaction of each :data:`QUANTILES` quantile and braking at ``b*_i``,
    the gap from its rear to the front of ``j`` projected at constant speed to that moment
    (positive: ``j`` still behind it), and that gap minus ``j``'s braking distance at the IDM
    deceleration cap (negative: ``j`` cannot stop behind it). In units of GAP_SCALE, +-10."""

    N_PAIR = RelationQNetwork.N_PAIR + 2 * len(QUANTILES)

    def __init__(self, params: core.Params, embed_dim: int = 64, **kw) -> None:
        super().__init__(params, embed_dim, **kw)
        p = params.dt / params.reaction_mean
        # reaction steps ~ Geometric(p) on {1, 2, ...}: the q-quantile in seconds
        self.register_buffer("reaction", torch.tensor(
            [params.dt * max(1, math.ceil(math.log(1 - q) / math.log(1 - p)))
             for q in QUANTILES]))
        self.max_decel = float(params.idm_max_decel)

    def pair_features(self, obs: torch.Tensor) -> torch.Tensor:
        base = super().pair_features(obs)
        x, v, b, length = obs[..., 0], obs[..., 2], obs[..., 4], obs[..., 5]
        r = self.reaction  # (Q,)
        b = b.clamp(min=0.5)
        stop_t = r.view(1, 1, -1) + (v / b).unsqueeze(-1)                      # (N, K, Q)
        rear_stop = (x - length).unsqueeze(-1) + v.unsqueeze(-1) * r \
            + (v * v / (2 * b)).unsqueeze(-1)                                   # (N, K, Q)
        front_j = x.unsqueeze(1).unsqueeze(-1) + v.unsqueeze(1).unsqueeze(-1) \
            * stop_t.unsqueeze(2)                                               # (N, Ki, Kj, Q)
        gap = rear_stop.unsqueeze(2) - front_j
        margin = gap - (v * v / (2 * self.max_decel)).unsqueeze(1).unsqueeze(-1)
        extra = torch.cat([gap, margin], dim=-1) / GAP_SCALE
        return torch.cat([base, extra.clamp(-10, 10)], dim=-1)


ARCHS = {"relation": RelationQNetwork, "projected": ProjectedRelation}


def fit(arch: str, params, replay: dict, i: int, updates: int, seed: int, width: int,
        val_share: float = 0.1):
    """Head ``i``: a fresh ``arch`` network on its own bootstrap of the 90% training rows
    (the split and the bootstraps depend on ``seed`` and ``i`` only); and the held-out rows."""
    n_rows = int(replay["filled"])
    obs, n, kk = replay["obs"][:n_rows], replay["n"][:n_rows], replay["k"][:n_rows]
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n_rows, generator=g)
    val, train = perm[: int(n_rows * val_share)], perm[int(n_rows * val_share):]
    g = torch.Generator().manual_seed(seed + 1000 * (i + 1))
    torch.manual_seed(seed + 100 + i)
    head = ARCHS[arch](params, width)
    boot = train[torch.randint(train.numel(), (train.numel(),), generator=g)]
    t = time.perf_counter()
    train_head(head, {"obs": obs, "n": n, "k": kk},
               (boot[torch.randint(boot.numel(), (128,), generator=g)] for _ in range(updates)),
               every=4000, replay=replay, val=val, name=f"head {i}")
    print(f"head {i}: {updates} updates in {time.perf_counter() - t:.0f} s, val loss "
          f"{val_loss(head, replay, val):.4f}", flush=True)
    return head, val


def main(arch: str, runs: str, fits: int, updates: int, which: str, tau: float,
         out: str | None) -> None:
    torch.set_num_threads(1)
    members = runs.split("+")
    datas = [ckpt.load(Path(r) / "checkpoints" / "best.pt", DQfDTrainer.CHECKPOINT_FORMAT)
             for r in members]
    replay = union([d["risk"]["replay"] for d in datas])
    run = members[0]
    model = policy(run).model
    params = core.load_preset("realistic")
    cfg_seed, width = int(datas[0]["config"]["seed"]), int(datas[0]["config"]["embed_dim"])
    out_path = Path(out or Path(run) / f"risk_{arch}_F{fits}.pt")
    saved = torch.load(out_path, map_location="cpu", weights_only=True) \
        if out_path.exists() else {"heads": []}
    # add heads only to a file this probe wrote for the same ARCH (never to risk_refit.py's)
    foreign = out_path.exists() and saved.get("arch") != arch
    if foreign and fits > len(saved["heads"]):
        raise SystemExit(f"{out_path} holds {len(saved['heads'])} heads of another probe, FITS "
                         f"is {fits}; ask for at most that many, or name a new OUT.pt (nothing "
                         "was written)")
    state = scenarios(which, params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    for i in range(fits):
        if i < len(saved["heads"]):  # fit before: reload
            head = ARCHS[arch](params, width)
            head.load_state_dict(saved["heads"][i])
            head.eval()
            val = saved["val"]
        else:
            head, val = fit(arch, params, replay, i, updates, cfg_seed, width)
            saved = {"heads": [*saved["heads"], head.state_dict()], "val": val, "arch": arch}
            torch.save(saved, out_path)
        print(f"head {i}: val loss {val_loss(head, replay, val):.4f} (the run's own head "
              f"{val_loss(model.risk, replay, val):.4f}; {val.numel()} of {replay['filled']} "
              "rows)", flush=True)
        report(f"{run} {arch} head {i} tau {tau:.3f}",
               QPolicy(RiskMaskedQ(model.q, head, tau), name=f"{arch}{i}@{tau}"),
               params, state, siren)


if __name__ == "__main__":
    a = sys.argv[1:]
    if a[0] not in ARCHS:
        raise SystemExit(f"ARCH {a[0]!r} is invalid; valid: {', '.join(ARCHS)}")
    main(a[0], a[1], int(a[2]), int(a[3]), a[4], float(a[5]), a[6] if len(a) > 6 else None)
