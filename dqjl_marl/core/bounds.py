"""Bounds on the EMV passing time that no controller can beat (docs/model.md §7).

:func:`dqjl_marl.core.free_road_passing_time` is the EMV alone on the segment. The bound here is
tighter: the EMV always starts behind every lane-0 vehicle and never overtakes, so it cannot pass
before the *rearmost* lane-0 vehicle has left lane 0, and that vehicle can only leave by
stopping (after its random reaction, braking with noise) and pulling over, or by driving off the
end of the segment. :func:`one_vehicle_passing_time` solves that part of every scenario exactly:
the scenario with every other vehicle removed, in which the only decision is when to instruct the
one vehicle left (nothing random is revealed before it is instructed, so a fixed instruction step
is optimal among all controllers of that scenario), and returns the best mean over the
instruction steps.

Why it bounds the full scenario (the reasoning, not a proof): the other vehicles only add
obstacles. A lane-0 leader can only slow the rearmost vehicle down (IDM never takes it above
``v_b``) and a lane-1 vehicle can only delay its pull-over, so with them the EMV reaches the
point where it is free of that vehicle no earlier, and more vehicles lie ahead of it afterwards.
One exception is left standing: IDM makes a yielding vehicle brake at least as hard as its own
braking (docs/model.md §4), so a leader that stops close ahead of it can make it stop sooner.
Measured on the 120 ``paper_grid`` scenarios of the research probe (``realistic``), no
policy's mean passing time was below the bound's on its own passing episodes (``all_now``:
17.99 s against 17.58 s), and over 400 draws of the same scenarios ``all_now``'s passing
episodes (it instructs that vehicle at step 0, the bound's usual best step) lie within 0.1 s of
it either way; single episodes can be below it, since it is a mean over the random reaction and
braking.
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.dynamics import rollout_emv, step
from dqjl_marl.core.params import Params
from dqjl_marl.core.rng import keys_from_generator
from dqjl_marl.core.state import FIELDS, State, sort_order

NEVER = -1
"""The instruction step that stands for "never instruct" in :data:`BOUND_STEPS`."""
BOUND_STEPS = (NEVER, *range(0, 13), 16, 20, 25, 30, 40, 50, 60, 80, 100)
"""Instruction steps :func:`one_vehicle_passing_time` tries by default: every step of the first
2.6 s (where the optimum lies in the probe: steps 0-4, or never at ``v_b`` = 8 m/s), then
coarser up to 20 s, and never."""


def rearmost_lane0_only(state: State, params: Params) -> State:
    """``state`` with every vehicle but the rearmost on-segment lane-0 one removed (rows without
    one keep no vehicle)."""
    lane0 = state.real & ~state.departed & (state.lane == 0)
    r = np.where(lane0, state.x, np.inf).argmin(axis=1)
    keep = np.zeros_like(state.real)
    keep[np.arange(state.batch_size), r] = True
    real = state.real & keep & lane0
    order = sort_order(state.x, state.lane, real & ~state.departed, params.road_length)
    return state.replace(real=real, order=order)


def one_vehicle_passing_time(
    state: State,
    params: Params,
    samples: int = 32,
    steps: tuple[int, ...] = BOUND_STEPS,
    seed: int = 0,
    chunk: int = 2048,
) -> tuple[np.ndarray, np.ndarray]:
    """The one-vehicle bound of every scenario of ``state`` (see the module docstring).

    For each instruction step ``s`` of ``steps`` (``NEVER``: none), ``samples`` episodes of the
    scenario reduced to its rearmost lane-0 vehicle (fresh keys from ``seed``: its reaction and
    braking are the random part), that vehicle instructed in step ``s``; the EMV's passing time
    as the metrics compute it (its drive completed after the episode). Meant for initial states.
    An unconnected vehicle (``rho < 1``, docs/model.md §12) ignores the instruction and yields
    to the siren, as it does under every controller. Scenarios are processed
    ``chunk`` at a time (``chunk * samples`` replicas step together).

    Returns:
        ``(bound, best_step)``, ``(B,)`` each: the smallest mean passing time over ``steps``, and
        the step that gave it (``NEVER`` for never). The minimum of sample means is biased low by
        the Monte Carlo noise, which errs on the side of a lower bound.
    """
    if int(samples) < 1:
        raise ValueError(f"one_vehicle_passing_time: samples = {samples!r} is invalid; valid: "
                         ">= 1")
    bad = [s for s in steps if s != NEVER and s < 0]
    if not steps or bad:
        raise ValueError(f"one_vehicle_passing_time: steps = {tuple(steps)!r} is invalid; valid: "
                         f"a non-empty tuple of steps >= 0 or {NEVER} (never)")
    B, M = state.batch_size, int(samples)
    one = rearmost_lane0_only(state, params)
    keys = keys_from_generator(np.random.default_rng(seed), B * M).reshape(B, M)
    means = np.empty((len(steps), B))
    for lo in range(0, B, max(int(chunk), 1)):
        rows = np.arange(lo, min(lo + max(int(chunk), 1), B))
        rep = State(**{f: np.repeat(getattr(one, f)[rows], M, axis=0) for f in FIELDS})
        rep = rep.replace(key=keys[rows].reshape(-1))
        target = rep.real & ~rep.departed  # the one vehicle of each replica
        for i, s in enumerate(steps):
            sim = rep
            while not sim.done.all():
                sim, _ = step(sim, target & (sim.t[:, None] == s), params)
            sim = rollout_emv(sim, params)
            means[i, rows] = sim.emv_pass_time.reshape(len(rows), M).mean(axis=1)
    best = means.argmin(axis=0)
    return means[best, np.arange(B)], np.asarray(steps)[best]
