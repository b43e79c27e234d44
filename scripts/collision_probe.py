"""Where a learned controller collides: the failure analysis of docs/results_learning.md
(research log, "Session 7").

Runs a policy greedily on the first ``N`` scenarios of a suite under a preset and, for every
episode that ends in a collision, looks at the instructions the policy gave in the
``WINDOW`` steps before it. Each is classified against what the rules would do in that state:
the ``safe_sequential`` action, the planner's pipelined pull-over (the rearmost uninstructed
lane-0 vehicle, ``next``), or another vehicle; and the planner teacher
(``dqfd.PLANNER_TEACHER``) is asked what it would do there (nobody / the same vehicle / another).
Each instruction's own collision risk is estimated as well: the share of ``RISK_SAMPLES``
rollouts of the planner's model (its ``reported`` belief, fresh randomness, the instruction in
the first step and ``safe_sequential`` after it, ``horizon`` 50 steps) that collide, beside the
same for "nobody" in that step, and the gap back to the nearest moving, uninstructed lane-1
vehicle entirely behind the instructed one (the case ``safe_sequential``'s check excludes) and
how many such vehicles there are; for a run with a risk head (``risk_head: true``), the
collision probability its head predicted for the instruction. Prints one line per
instruction, the counts and the bins.

``teacher SEED STEPS``: the same look at the teacher's own pull-overs, along 32 episodes at a
time that the planner teacher drives alone (training-distribution scenarios): every ``next``
pull-over it issues, its risk and that gap; and how often the teacher pulls over when such a
vehicle is within ``BEHIND`` metres.

    python scripts/collision_probe.py realistic heldout 500 RUN[:last]
``rate PRESET SUITE N RUN[:CHECKPOINT]``: along the run's greedy episodes, how many states have
a moving, uninstructed lane-1 vehicle within ``BEHIND`` metres behind the rearmost
instructable lane-0 vehicle, and in how many of them the network pulls that vehicle over
(where it is not ``safe_sequential``'s action).

    python scripts/collision_probe.py teacher 5 150
    python scripts/collision_probe.py rate realistic heldout 500 RUN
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
RISK_SAMPLES = 256  # rollouts per risk estimate (the planner teacher's verify_samples)
BINS = (0.0, 0.01, 0.05, 0.2, 1.01)
BEHIND = 30.0  # metres behind the instructed vehicle's rear


def _stream(state, b: int, slot: int) -> np.ndarray:
    """Moving, uninstructed lane-1 vehicles entirely behind ``slot`` (row ``b``)."""
    rear = state.x[b, slot] - state.length[b, slot]
    on = state.real[b] & ~state.departed[b]
    return on & (state.lane[b] == 1) & ~state.z[b] & (state.v[b] > 0) & (state.x[b] < rear)


def behind_gap(state, b: int, slot: int) -> float:
    """The gap [m] from the rear of ``slot`` (row ``b``) back to the front of the nearest
    moving, uninstructed lane-1 vehicle entirely behind it (inf if there is none)."""
    hit = _stream(state, b, slot)
    rear = state.x[b, slot] - state.length[b, slot]
    return float(np.min(rear - state.x[b][hit])) if hit.any() else np.inf


def behind_count(state, b: int, slot: int) -> str:
    """How many moving, uninstructed lane-1 vehicles are behind ``slot``: 0, 1, 2 or 3+."""
    n = int(_stream(state, b, slot).sum())
    return f"{min(n, 3)}{'+' if n >= 3 else ''} behind"


def moving_behind(state, b: int, slot: int) -> bool:
    """Whether a moving, uninstructed lane-1 vehicle lies entirely behind ``slot`` (row ``b``)
    within :data:`BEHIND` metres of its rear."""
    return behind_gap(state, b, slot) < BEHIND


GAP_BINS = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0)


def gap_bin(g: float) -> str:
    i = int(np.searchsorted(GAP_BINS, g, side="right")) - 1
    return f"gap [{GAP_BINS[i]:.0f}, {GAP_BINS[i + 1]:.0f}) m" if i + 1 < len(GAP_BINS) else "-"


def bin_of(r: float) -> str:
    i = int(np.searchsorted(BINS, r, side="right")) - 1
    return f"[{BINS[i]:.2f}, {min(BINS[i + 1], 1.0):.2f})"


def make_judge():
    from dqjl_marl.policies.planner import Planner

    return Planner(**dqfd.PLANNER_TEACHER, seed=1)


def risks(planner, st, p, a: int) -> tuple[float, float]:
    """Collision shares of "instruct slot ``a`` now" and "nobody now" (then the rule) in the
    one-row state ``st``, on common random numbers."""
    cands = np.zeros((2, 1, p.K), dtype=bool)
    cands[1, 0, a] = True
    planner._scores(st, p, cands, np.array([0]), RISK_SAMPLES, np.zeros(2))
    hit = planner.last_hits[0]
    return float(hit[1].mean()), float(hit[0].mean())


def risk_head_probabilities(pol):
    """``state -> (B, K + 1)`` the collision probabilities a run's risk head predicts
    (``risk_head: true``), or ``None`` for a policy without one."""
    import torch

    from dqjl_marl.core.observation import learner_observation

    model = getattr(pol, "model", None)
    if getattr(model, "risk", None) is None:
        return None
    observe, _ = learner_observation(model.observation)

    def predict(st):
        with torch.no_grad():
            obs = torch.as_tensor(observe(st), dtype=torch.float32)
            return torch.sigmoid(model.risk(obs)).numpy()
    return predict


def episodes(preset: str, suite_name: str, n: int, spec: str):
    """The preset's params, the first ``n`` scenarios of a suite and the run's greedy policy,
    reset with seed 0."""
    p = core.load_preset(preset)
    suite = load_suite(suite_name)
    s = suite.build(np.arange(min(n, len(suite))), params=p)
    run, _, ckpt = spec.partition(":")
    pol = load_policy(Path(run), ckpt or "best")
    pol.reset(s, p, seed=0)
    return p, s, pol


def main(preset: str, suite_name: str, n: int, spec: str) -> None:
    p, s, pol = episodes(preset, suite_name, n, spec)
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
    judge = make_judge()
    predicted = risk_head_probabilities(pol)
    counts: collections.Counter = collections.Counter()
    binned: collections.Counter = collections.Counter()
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
            r_a, r_none = risks(judge, st, p, a)
            gap = behind_gap(st, 0, a)
            head = "" if predicted is None else f"; the risk head: {predicted(st)[0, a]:.3f}"
            print(f"episode {b}: step {u} (collision at {hit_at[b]}) instructs slot {a} "
                  f"(lane {lane}): {kind}; the teacher: {said}; collision risk {r_a:.3f} "
                  f"(nobody: {r_none:.3f}){head}; moving lane-1 vehicle behind at {gap:.1f} m",
                  flush=True)
            counts[(kind, said)] += 1
            binned[(kind, said, bin_of(r_a), gap_bin(gap), behind_count(st, 0, a))] += 1
    print("instructions before a collision (kind, teacher):")
    for k, v in counts.most_common():
        print(f"  {k}: {v}")
    print("by the instruction's own collision risk (kind, teacher, risk bin):")
    for k, v in sorted(binned.items()):
        print(f"  {k}: {v}")


def teacher_pullovers(seed: int, steps: int) -> None:
    p = core.load_preset("realistic")
    rng = np.random.default_rng(seed)
    teacher = dqfd.make_teacher("planner", np.random.default_rng(seed + 1000))
    judge = make_judge()
    B = 32
    s = core.sample(p, core.keys_from_generator(rng, B))
    binned: collections.Counter = collections.Counter()
    offered = taken = 0
    for _ in range(steps):
        a = teacher(s, p)
        nxt = dqfd.next_lane0_actions(s)
        for b in np.nonzero(~s.done & (nxt != p.K))[0]:
            gap = behind_gap(s, b, int(nxt[b]))
            if gap < BEHIND:
                offered += 1
                taken += int(a[b] == nxt[b])
            if a[b] == nxt[b] and a[b] != dqfd.demonstrator_actions(core.take(s, [b]), p)[0]:
                r_a, _ = risks(judge, core.take(s, [b]), p, int(a[b]))
                binned[(bin_of(r_a), gap_bin(gap), behind_count(s, b, int(a[b])))] += 1
        s, _ = core.step(s, core.central_instructions(s, a), p)
        if s.done.any():
            s = core.where(s.done, core.sample(p, core.keys_from_generator(rng, B)), s)
    print(f"states where the next lane-0 vehicle has a moving lane-1 vehicle behind: {offered}; "
          f"the teacher pulls it over in {taken}")
    print("the teacher's own 'next' pull-overs (not safe_sequential's action), by risk bin:")
    for k, v in sorted(binned.items()):
        print(f"  {k}: {v}")


def rate(preset: str, suite_name: str, n: int, spec: str) -> None:
    p, s, pol = episodes(preset, suite_name, n, spec)
    offered = taken = total = 0
    while not s.done.all():
        a = pol.actions(s)
        nxt = dqfd.next_lane0_actions(s)
        safe = dqfd.demonstrator_actions(s, p)
        for b in np.nonzero(~s.done & (nxt != p.K))[0]:
            near = moving_behind(s, b, int(nxt[b]))
            pulls = bool(a[b] == nxt[b] and a[b] != safe[b])
            offered += near
            taken += near and pulls
            total += pulls
        s, _ = core.step(s, core.central_instructions(s, a), p)
    print(f"states with a moving lane-1 vehicle behind the next lane-0 one: {offered}; pulled "
          f"over there: {taken} ({100 * taken / max(offered, 1):.1f}%); such pull-overs in "
          f"all: {total}")


if __name__ == "__main__":
    if sys.argv[1] == "rate":
        rate(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
    elif sys.argv[1] == "teacher":
        teacher_pullovers(int(sys.argv[2]), int(sys.argv[3]))
    else:
        main(sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4])
