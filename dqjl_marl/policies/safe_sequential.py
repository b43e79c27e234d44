"""``safe_sequential``: a heuristic that is collision-free by construction under the model's
dynamics.

Why the obvious rules crash (docs/model.md §4, ``paper`` preset): a vehicle that is not yielding
keeps
``v_b`` for ever (no car-following), so any vehicle that brakes in front of an uninstructed
follower is hit; reaction times are geometric (unbounded) and braking is noisy, so the place where
a yielding vehicle stops is random with an unbounded spread; and a lane-0 vehicle pulls over at
the spot where it stopped, crashing into whatever lane-1 vehicle is there or arrives later.

The rule therefore works from the back, one vehicle at a time, and only instructs a vehicle when
*every* outcome of the random reaction and braking is safe:

1. Only the rearmost on-segment lane-0 vehicle ``r`` is ever considered for a pull-over (any
   lane-0 vehicle behind a braking one would run into it), and only while no other instructed
   vehicle is still moving.
2. Lane-1 vehicles that are not entirely ahead of ``r`` (rear ``< x_r + d``) must be stopped
   first. They are stopped one by one from the back (a lane-1 vehicle is instructed only when
   every lane-1 vehicle behind it has stopped, so nobody can run into it), and only while no
   lane-0 yielder is in progress.
3. ``r`` is instructed once all those lane-1 vehicles have stopped *and* lie entirely behind
   ``r``'s rear (``x_k + d <= x_r - l_r``; ``r`` drives on at ``v_b`` while they stand, so the gap
   opens). Then ``r`` can only move forward until it stops, it lands in lane 1 behind every moving
   lane-1 vehicle (those keep ``v_b >= v_r``, so the gap never shrinks) and ahead of every stopped
   one; nobody behind it in lane 0 is moving (it is the rearmost) and nobody in lane 1 behind it
   is moving (rule 2).

By induction every step keeps the invariant "all lane-1 vehicles behind the rearmost lane-0 vehicle
are stopped; every moving vehicle drives at ``v_b`` with its initial gap >= d" and no collision can
happen, whatever the random draws (tested over 10,000 random scenarios in
``docs/results_eval.md``). The price is speed: vehicles are handled strictly one after the other.
With ``car_following: idm`` and ``pullover_requires_gap`` (``realistic``) the same rule is
conservative as well: IDM only makes followers slow down earlier.
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.policies.rules import Policy


def _rearmost(mask: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slot of the smallest ``x`` among ``mask`` per row, and whether there is one."""
    score = np.where(mask, x, np.inf)
    return score.argmin(axis=1), mask.any(axis=1)


def safe_instructions(state: State, params: Params) -> np.ndarray:
    """``(B, K)`` instructions of the :class:`SafeSequential` rule (pure function of the state)."""
    B, K = state.x.shape
    rows = np.arange(B)
    d = params.safety_gap
    active = state.real & ~state.departed
    lane0 = active & (state.lane == 0)
    lane1 = active & (state.lane == 1)
    rear = state.x - state.length
    stopped1 = lane1 & state.z & (state.v <= 0.0)
    out = np.zeros((B, K), dtype=bool)

    r, has_r = _rearmost(lane0, state.x)
    r_yielding = state.z[rows, r]
    # Anything instructed and still moving (or still reacting) blocks every new instruction.
    in_progress = (active & state.z & ~stopped1).any(axis=1)
    ok = has_r & ~r_yielding & ~in_progress & ~state.done
    x_r = state.x[rows, r][:, None]
    rear_r = rear[rows, r][:, None]
    blocking = lane1 & (rear < x_r + d)
    pending = blocking & ~stopped1
    # Rule 2: stop the rearmost blocking lane-1 vehicle that has not stopped yet (every lane-1
    # vehicle behind it is blocking too, hence stopped).
    k, has_k = _rearmost(pending, state.x)
    stop_k = ok & has_k
    out[rows[stop_k], k[stop_k]] = True
    # Rule 3: pull r over once all blocking lane-1 vehicles stand entirely behind its rear.
    clear = ~(blocking & (state.x + d > rear_r)).any(axis=1)
    pull_r = ok & ~has_k & clear
    out[rows[pull_r], r[pull_r]] = True
    return out


class SafeSequential(Policy):
    """Collision-free back-to-front heuristic (see the module docstring for the proof sketch)."""

    name = "safe_sequential"

    def __call__(self, state: State, params: Params) -> np.ndarray:
        return safe_instructions(state, params)
