"""DAgger imitation of ``safe_sequential`` with a chosen Q-network: the representation probe of
docs/results_learning.md ("The representation is the key on paper").

Rounds of 8 x 64 episodes (round 0: the rule itself, later rounds: the current learner) with
10% exploratory actions (``candidates`` set), every visited state labelled with the rule's
action; after each round ``--steps`` masked cross-entropy steps (batch 128, Adam lr 1e-3) on
everything collected so far; then the greedy network alone is scored on every 7th
``paper_grid`` scenario (240, all cells).

``python scripts/imitation_probe.py paper relation 1000 6`` (model, network, steps per round,
rounds); network: relation | attention | mlp.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.policies import rollout
from dqjl_marl.suites import load_suite
from dqjl_marl.train import dqfd
from dqjl_marl.train.networks import QNetwork
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.set_networks import AttentionQNetwork, RelationQNetwork


def main(model: str, network: str, steps: int, rounds: int) -> None:
    torch.set_num_threads(1)
    p = core.load_preset(model)
    torch.manual_seed(0)
    net = {"relation": lambda: RelationQNetwork(p, 64, 32),
           "attention": lambda: AttentionQNetwork(p, 64),
           "mlp": lambda: QNetwork(p, (256, 256))}[network]()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    data: tuple[list, list, list] = ([], [], [])

    def act(obs, mask):
        with torch.no_grad():
            q = torch.where(torch.from_numpy(mask), net(torch.from_numpy(obs)), -torch.inf)
        return q.argmax(1).numpy()

    def collect(learner: bool, n_env: int = 64, steps_max: int = 120, eps: float = 0.1):
        s = core.sample(p, core.keys_from_generator(rng, n_env))
        for _ in range(steps_max):
            obs, mask = core.observation.central(s), core.observation.action_mask(s)
            e = dqfd.demonstrator_actions(s, p)
            live = ~s.done
            for store, x in zip(data, (obs, mask, e), strict=True):
                store.append(x[live])
            a = act(obs, mask) if learner else e
            explore = rng.random(n_env) < eps
            a = np.where(explore, dqfd.exploratory_actions("candidates", s, p, mask, rng), a)
            s, _ = core.step(s, core.central_instructions(s, a), p)
            if s.done.all():
                break

    state = load_suite("paper_grid").build(np.arange(0, 1680, 7), params=p)
    t0 = time.time()
    for rd in range(rounds):
        for _ in range(8):
            collect(learner=rd > 0)
        obs, mask, exp = (torch.from_numpy(np.concatenate(x)) for x in data)
        for _ in range(steps):
            i = torch.randint(len(exp), (128,))
            q = torch.where(mask[i], net(obs[i]), -1e9)
            loss = torch.nn.functional.cross_entropy(q, exp[i])
            opt.zero_grad()
            loss.backward()
            opt.step()
        net.eval()
        _, m, _ = rollout(p, QPolicy(net), state, seed=0)
        net.train()
        print(f"{model} {network} round {rd} ({(rd + 1) * steps} steps, {len(exp)} states): "
              f"return {m['return'].mean():.0f}, EMV {np.nanmean(m['emv_passing_time']):.2f} s, "
              f"collisions {100 * m['collided'].mean():.1f}%, {time.time() - t0:.0f} s",
              flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
