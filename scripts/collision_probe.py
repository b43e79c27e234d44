"""Where a learned controller collides: the failure analysis of docs/results_learning.md
(research log, "Session 7").

Runs a policy greedily on the first ``N`` scenarios of a suite under a preset and, for every
episode that ends in a collision, looks at the instructions the policy gave in the
``WINDOW`` steps before it. Each is classified against what the rules would do in that state:
the ``safe_sequential`` action, the planner's pipelined pull-over (the rearmost uninstructed
lane-0 vehicle, ``next``), or another vehicle; and the planner teacher
(``dqfd.PLANNER_TEACHER``) is asked what it would do there (nobody / the same vehicle / another).
Prints one line per instruction and the counts.

    python scripts/collision_probe.py realistic heldout 500 RUN[:last]
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import numpy as np

from dqjl_marl import core
from dqjl_marl.suites import load_suite
from dqjl_marl.train import dqfd
from dqjl_marl.train.policy import load_policy

WINDOW = 40  # steps before the collision (the mean reaction is 11.5 steps, braking ~10 more)


def main(preset: str, suite_name: str, n: int, spec: str) -> None:
    p = core.load_preset(preset)
    suite = load_suite(suite_name)
    s = suite.build(np.arange(min(n, len(suite))), params=p)
    run, _, ckpt = spec.partition(":")
    pol = load_policy(Path(run), ckpt or "best")
    pol.reset(s, p, seed=0)
    K = p.K
    states, actions, hit_at = [], [], np.full(s.batch_size, -1)
    t = 0
    while not (s.terminated | s.truncated).all():
        a = pol.actions(s)
        states.append(s)
        actions.append(np.where(s.done, K, a))
        s, res = core.step(s, core.central_instructions(s, a), p)
        hit_at = np.where((hit_at < 0) & res.collision, t, hit_at)
        t += 1
    crashed = np.nonzero(hit_at >= 0)[0]
    print(f"{len(crashed)} of {s.batch_size} episodes collide", flush=True)
    teacher = dqfd.make_teacher("planner", np.random.default_rng(0))
    counts: collections.Counter = collections.Counter()
    for b in crashed:
        for u in range(max(0, hit_at[b] - WINDOW), hit_at[b] + 1):
            a = int(actions[u][b])
            if a == K:
                continue
            st = core.take(states[u], [b])
            safe = int(dqfd.demonstrator_actions(st, p)[0])
            nxt = int(dqfd.next_lane0_actions(st)[0])
            kind = "safe" if a == safe else "next" if a == nxt else "other"
            want = int(teacher(st, p)[0])
            said = "nobody" if want == K else "same" if want == a else "other"
            lane = int(st.lane[0, a])
            print(f"episode {b}: step {u} (collision at {hit_at[b]}) instructs slot {a} "
                  f"(lane {lane}): {kind}; the teacher: {said}", flush=True)
            counts[(kind, said)] += 1
    print("instructions before a collision (kind, teacher):")
    for k, v in counts.most_common():
        print(f"  {k}: {v}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4])
