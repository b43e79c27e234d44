"""One transition of the DQJL MDP (docs/model.md §4), batched over ``(B, K)``.

``step(state, instructions, params)`` applies, in the order of docs/model.md §4: instructions,
deceleration, kinematics (explicit Euler, optional IDM car-following), pull-over, departure,
collision; then the EMV, the reward (docs/model.md §5), termination and truncation, one helper
per part (``_instruct`` ... ``_outcome``), each with its single-env scalar path. No Python loop
runs over vehicles or environments; random numbers come from the counter-based streams of
:mod:`dqjl_marl.core.rng`. :func:`rollout_emv` completes the EMV's drive after an episode
(docs/model.md §7) with the same dynamics.

Why it is long: the transition and the completion of the EMV's drive share their private
helpers (leaders, collisions, the frozen-row rules), and the completion's fast closed form is
tested against stepping these same functions (``tests/core/test_fast_paths.py``); split in two
modules they would import each other.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import numpy as np

from dqjl_marl.core import rng
from dqjl_marl.core.emv import (
    emv_constants,
    emv_step,
    emv_step_floats,
    emv_step_one,
    idm_acceleration,
    lane0_leader,
    lane0_leader_one,
    passing_time,
    siren_instructions,
)
from dqjl_marl.core.params import Params
from dqjl_marl.core.reward import combine, components
from dqjl_marl.core.state import State, _new, sort_order, take, where


@dataclass(frozen=True)
class StepResult:
    """What a step returns beside the new state (all ``(B,)`` unless noted)."""

    reward: np.ndarray
    """Combined reward (docs/model.md §5)."""
    components: dict[str, np.ndarray]
    """Named reward components (:mod:`dqjl_marl.core.reward`)."""
    collision: np.ndarray
    """A collision happened in this step."""
    instructed: np.ndarray
    """(B, K) vehicles that started yielding in this step: a (new, valid) instruction to a
    connected vehicle, or the siren rule for an unconnected one (``rho < 1``)."""
    terminated: np.ndarray
    truncated: np.ndarray
    n_lane0: np.ndarray | None = None
    """``N_0`` after the step: on-segment lane-0 vehicles (``state.n_lane0`` of the new state)."""


def _slots(shape: tuple[int, int]) -> np.ndarray:
    return np.broadcast_to(np.arange(shape[1]), shape)


def _leaders(state_order: np.ndarray, x, v, length, lane, active):
    """Gap [m] and speed of each vehicle's same-lane leader (``inf`` gap if none), slot order."""
    rows = np.arange(x.shape[0])[:, None]
    flat = state_order + (np.arange(x.shape[0]) * x.shape[1])[:, None]
    xs, vs, ls = (np.take(a.ravel(), flat) for a in (x, v, length))
    ys, acts = np.take(lane.ravel(), flat), np.take(active.ravel(), flat)
    has = acts[:, :-1] & acts[:, 1:] & (ys[:, :-1] == ys[:, 1:])
    gap_s = np.full(x.shape, np.inf)
    vl_s = np.zeros(x.shape)
    gap_s[:, :-1] = np.where(has, xs[:, 1:] - ls[:, 1:] - xs[:, :-1], np.inf)
    vl_s[:, :-1] = np.where(has, vs[:, 1:], 0.0)
    gap, vl = np.empty_like(gap_s), np.empty_like(vl_s)
    gap[rows, state_order] = gap_s
    vl[rows, state_order] = vl_s
    return gap, vl


def collisions(order: np.ndarray, x, length, lane, active, d: float):
    """Per-env collision flag ``(B,)`` and per-vehicle crash mask ``(B, K)`` (``None`` when no env
    has a collision) for a ``(lane, x)``-sorted ``order`` (inactive slots last).

    Two on-segment vehicles in the same lane collide when ``follower front + d > leader rear``.
    Adjacent pairs in the sorted order suffice for the per-env flag: if a follower overlaps a
    vehicle further ahead, so does the vehicle just ahead of it. They do not for the per-vehicle
    mask (a follower can reach past a short vehicle into a long one), so the rare rows with a
    collision get every pair, through running extremes along the sorted lane: a vehicle is hit
    from behind when the largest ``front + d`` behind it passes its rear, and hits one ahead
    when its ``front + d`` passes the smallest rear ahead of it. Positions are compared as they
    are (not as sort keys with a lane offset) so that the boundary case ``front + d == rear`` is
    exact in both lanes.
    """
    B, K = x.shape
    # 1-d np.take with flat indices is ~4x faster than 2-d fancy indexing at large B.
    flat = order + (np.arange(B) * K)[:, None] if B > 1 else order
    # (the array methods skip the np.take wrapper: ~0.5 us a call, which counts for one env)
    xs, rears = x.ravel().take(flat), (x - length).ravel().take(flat)
    ys, acts = lane.ravel().take(flat), active.ravel().take(flat)
    pair = acts[:, :-1] & acts[:, 1:] & (ys[:, :-1] == ys[:, 1:]) & (xs[:, :-1] + d > rears[:, 1:])
    if B == 1:  # (ndarray.any with an axis costs ~4 plain ufunc calls)
        n_hit = np.count_nonzero(pair)
        hit = np.array([n_hit > 0])
    else:
        hit = pair.any(axis=1)
        n_hit = np.count_nonzero(hit)
    crashed = None
    if n_hit:
        h = np.nonzero(hit)[0]
        reach, rear_h, ys_h, acts_h = xs[h] + d, rears[h], ys[h], acts[h]
        crashed_s = np.zeros(reach.shape, dtype=bool)
        for ln in (0, 1):
            own = acts_h & (ys_h == ln)
            # largest front + d strictly behind / smallest rear strictly ahead, in this lane
            behind = np.maximum.accumulate(np.where(own, reach, -np.inf), axis=1)
            ahead = np.minimum.accumulate(np.where(own, rear_h, np.inf)[:, ::-1], axis=1)[:, ::-1]
            crashed_s[:, 1:] |= own[:, 1:] & (behind[:, :-1] > rear_h[:, 1:])
            crashed_s[:, :-1] |= own[:, :-1] & (reach[:, :-1] > ahead[:, 1:])
        crashed = np.zeros(x.shape, dtype=bool)
        crashed[h[:, None], order[h]] = crashed_s
    return hit, crashed


def step(
    state: State,
    instructions: np.ndarray,
    params: Params,
    freeze_done: bool = True,
    check_collisions: bool = True,
) -> tuple[State, StepResult]:
    """Advance every env of the batch by one step.

    Args:
        state: the current batched state.
        instructions: ``(B, K)`` bool, the vehicles told to yield in this step. Instructions to
            padding, departed, already-yielding or unconnected vehicles do nothing; unconnected
            vehicles (``state.connected`` False) yield by the siren rule instead
            (:func:`~dqjl_marl.core.emv.siren_instructions` on ``state``, the state a policy
            sees at the start of the step).
        params: the scenario family.
        freeze_done: rows whose episode has already ended stay as they are (reward 0), so a
            batch can run until its last episode ends. ``False`` steps them anyway.
        check_collisions: ``False`` skips collision detection (no collision reward, termination
            or crash marks); only for :func:`rollout_emv`, where collisions no longer matter.

    Returns:
        The new state and a :class:`StepResult`.
    """
    L = params.road_length
    active = state.real & ~state.departed
    one = len(state.t) == 1  # a single env takes the scalar fast paths of the helpers below

    # 1. Instructions: z = 1 and a geometric reaction time on {1, 2, ...}.
    instr, z, reaction, instructed_at = _instruct(state, instructions, params, active, one)
    # 2. Deceleration: reacting vehicles count down; reacted ones brake with b* + noise.
    reaction, braking, decel = _decelerate(state, z, reaction, active, params, one)
    # 3. Kinematics (explicit Euler): x += v dt, then v -= b dt (optionally IDM).
    x_new, v_new, lost = _kinematics(state, active, braking, decel, params)
    # 4. Pull-over: a stopped yielding lane-0 vehicle moves to lane 1 at its position.
    lane_new = _pull_over(state, active, z, x_new, v_new, params)
    # 5. Departure: rear past L.
    departed = state.departed | (state.real & (x_new - state.length > L))
    active_new = state.real & ~departed
    # 6. Collision, per lane, between on-segment vehicles (rows already done are frozen below,
    #    overlaps included).
    order, hit, crashed_now = _collide(state, x_new, lane_new, active_new, params,
                                       check_collisions)
    # 7. The EMV (docs/model.md §7): IDM behind the nearest lane-0 vehicle ahead, never
    #    overlapping it.
    lane0_new = active_new & (lane_new == 0)
    emv_x, emv_v, new_rear, new_v, emv_pass = _emv(state, params, x_new, v_new, lane0_new)
    # Reward, termination, truncation (docs/model.md §5).
    n0, comps, reward, terminated, truncated, clear_time = _outcome(
        state, params, lane0_new, hit, one)

    new = _new_state(  # (make_state without its field-name check: every field is here)
        x=x_new,
        lane=lane_new,
        v=v_new,
        z=z,
        b_star=state.b_star,
        length=state.length,
        reaction=reaction,
        real=state.real,
        connected=state.connected,
        departed=departed,
        crashed=state.crashed | crashed_now if crashed_now is not None else state.crashed,
        instructed_at=instructed_at,
        lost=lost,
        order=order,
        v_b=state.v_b,
        t=state.t + 1,
        t_max=state.t_max,
        key=state.key,
        emv_x=emv_x,
        emv_v=emv_v,
        emv_lead_rear=new_rear,
        emv_lead_v=new_v,
        emv_pass_time=emv_pass,
        clear_time=clear_time,
        collided=state.collided | hit,
        ep_return=state.ep_return + reward,
        terminated=terminated,
        truncated=truncated,
    )
    result = _step_result(reward, comps, hit, instr, terminated, truncated, n0)
    if freeze_done:
        if one:
            if state.terminated[0] or state.truncated[0]:
                new, result = _freeze(state.terminated | state.truncated, state, new, result)
        else:
            done = state.terminated | state.truncated
            if np.count_nonzero(done):
                new, result = _freeze(done, state, new, result)
    return new, result


# The numbered parts of the transition. Each takes the scalar path for a single env (``one``:
# its random draws hashed from Python ints, 1-d indexing, Python floats for the EMV and the
# outcome), which gives the same numbers as the batched path, only faster.
def _instruct(state: State, instructions: np.ndarray, params: Params, active: np.ndarray,
              one: bool):
    """Step 1: ``(instr, z, reaction, instructed_at)``. Only connected vehicles can be
    instructed; unconnected ones react to the siren (rho < 1)."""
    instr = np.asarray(instructions, dtype=bool)
    if np.count_nonzero(state.real > state.connected):  # (bools: real & ~connected)
        unconnected = state.real & ~state.connected
        instr = (instr & ~unconnected) | (siren_instructions(state, params) & unconnected)
    instr = instr & active & ~state.z
    z = state.z | instr
    reaction = state.reaction
    instructed_at = state.instructed_at
    if np.count_nonzero(instr):
        rows, cols = instr.nonzero()  # (the method skips np.nonzero's wrapper)
        if len(rows) <= rng.SMALL and one:
            draw = rng.geometric_one(int(state.key[0]), rng.REACTION, int(state.t[0]),
                                     cols.tolist(), params.reaction_p)
        else:
            draw = rng.geometric(
                state.key[rows], rng.REACTION, state.t[rows], cols, params.reaction_p
            )
        reaction = reaction.copy()
        if one:
            reaction[0, cols] = draw
        else:
            reaction[rows, cols] = draw
        instructed_at = np.where(instr, state.t[:, None], instructed_at)
    return instr, z, reaction, instructed_at


def _decelerate(state: State, z: np.ndarray, reaction: np.ndarray, active: np.ndarray,
                params: Params, one: bool):
    """Step 2: ``(reaction, braking, decel)``; noise only for vehicles that still move."""
    v, lane = state.v, state.lane
    reacting = z & (reaction > 0) & active  # a departed vehicle is inert
    if np.count_nonzero(reacting):
        reaction = reaction - reacting
    braking = z & ~reacting & active
    decel = np.zeros(v.shape)
    moving_brakers = braking & (v > 0)
    if np.count_nonzero(moving_brakers):
        rows, cols = moving_brakers.nonzero()
        at = (0, cols) if one else (rows, cols)  # (1-d indexing is cheaper for one env)
        sigma = np.where(lane[at] == 0, params.decel_noise_lane0, params.decel_noise_lane1)
        if len(rows) <= rng.SMALL and one:
            eps = sigma * rng.normal_one(int(state.key[0]), rng.DECEL_NOISE, int(state.t[0]),
                                         cols.tolist())
        else:
            eps = sigma * rng.normal(state.key[rows], rng.DECEL_NOISE, state.t[rows], cols)
        decel[at] = np.maximum(0.0, state.b_star[at] + eps)
    return reaction, braking, decel


def _kinematics(state: State, active: np.ndarray, braking: np.ndarray, decel: np.ndarray,
                params: Params):
    """Step 3: ``(x_new, v_new, lost)`` by explicit Euler, IDM with ``car_following: idm``."""
    dt, lane, v, x = params.dt, state.lane, state.v, state.x
    x_new = np.where(active, x + v * dt, x)
    if params.car_following == "idm":
        gap, v_lead = _leaders(state.order, x, v, state.length, lane, active)
        vb = state.v_b[:, None]
        acc = idm_acceleration(
            v, vb, gap, v - v_lead, params.idm_accel, state.b_star,
            params.idm_min_gap, params.idm_headway,
        )
        acc = np.maximum(acc, -params.idm_max_decel)
        acc = np.where(braking, np.minimum(-decel, acc), acc)
        v_new = np.where(active, np.minimum(np.maximum(v + acc * dt, 0.0), vb), v)
    else:
        v_new = np.maximum(0.0, v - decel * dt)
    # (v_b - v) dt equals v_b dt - (x_new - x) but is exactly 0 for a vehicle at v_b.
    lost = state.lost + np.where(active, (state.v_b[:, None] - v) * dt, 0.0)
    return x_new, v_new, lost


def _pull_over(state: State, active: np.ndarray, z: np.ndarray, x_new: np.ndarray,
               v_new: np.ndarray, params: Params) -> np.ndarray:
    """Step 4: the new lanes (``pullover_requires_gap``: only where lane 1 has room)."""
    lane = state.lane
    pull = active & z & (lane == 0) & (v_new == 0.0)
    if params.pullover_requires_gap and np.count_nonzero(pull):
        pull &= ~_blocked(pull, x_new, state.length, lane, active, params.safety_gap)
    return np.where(pull, np.int8(1), lane) if np.count_nonzero(pull) else lane


def _collide(state: State, x_new: np.ndarray, lane_new: np.ndarray, active_new: np.ndarray,
             params: Params, check: bool):
    """Step 6: ``(order, hit, crashed_now)``; with ``check`` False no collision is looked for
    (``crashed_now`` None)."""
    L = params.road_length
    if check:
        order = sort_order(x_new, lane_new, active_new, L)
        hit, crashed_now = collisions(order, x_new, state.length, lane_new, active_new,
                                      params.safety_gap)
    else:
        order = sort_order(x_new, lane_new, active_new, L) if params.car_following == "idm" \
            else state.order
        hit, crashed_now = np.zeros(state.t.shape, dtype=bool), None
    return order, hit, crashed_now


def _emv(state: State, params: Params, x_new: np.ndarray, v_new: np.ndarray,
         lane0_new: np.ndarray):
    """Step 7: ``(emv_x, emv_v, leader rear, leader speed, passing time)`` after the step."""
    L = params.road_length
    if len(lane0_new) == 1:  # a single env: Python floats are ~4x cheaper than numpy calls
        nr, nv = lane0_leader_one(x_new, v_new, state.length, lane0_new)
        old = (state.emv_x, state.emv_v, state.emv_lead_rear, state.emv_lead_v)
        ex, ev = emv_step_one(params, *(a.item() for a in old), nr, nv)
        emv_x, emv_v = np.array([ex]), np.array([ev])
        new_rear, new_v = np.array([nr]), np.array([nv])
        through = ex >= L
    else:
        new_rear, new_v = lane0_leader(x_new, v_new, state.length, lane0_new)
        emv_x, emv_v = emv_step(
            params, state.emv_x, state.emv_v, state.emv_lead_rear, state.emv_lead_v,
            new_rear, new_v,
        )
        through = np.count_nonzero(emv_x >= L)
    emv_pass = state.emv_pass_time
    if through:
        emv_pass = passing_time(params, state.t, state.emv_x, emv_x, emv_pass)
    return emv_x, emv_v, new_rear, new_v, emv_pass


def _outcome(state: State, params: Params, lane0_new: np.ndarray, hit: np.ndarray, one: bool):
    """Reward and episode end (docs/model.md §5): ``(n0, components, reward, terminated,
    truncated, clear_time)``."""
    if one:
        n0_one = np.count_nonzero(lane0_new)  # (ndarray.sum with an axis: ~3 ufunc calls)
        n0 = np.array([n0_one])  # int64, as the sum
        comps, reward, terminated, truncated, clear_time = _outcome_one(
            params, state, n0_one, bool(hit[0])
        )
        return n0, comps, reward, terminated, truncated, clear_time
    t_new = state.t + 1
    n0 = lane0_new.sum(axis=1)
    comps = components(params, n0, hit)
    reward = combine(params, comps, hit)
    cleared = n0 == 0
    terminated = cleared | (hit & params.terminate_on_collision)
    truncated = (t_new >= state.t_max) & ~terminated
    clear_time = state.clear_time
    if np.count_nonzero(cleared):
        clear_time = np.where(np.isnan(clear_time) & cleared, t_new * params.dt, clear_time)
    return n0, comps, reward, terminated, truncated, clear_time


def _new_state(**fields: np.ndarray) -> State:
    return _new(fields)


def _step_result(reward, comps, collision, instructed, terminated, truncated, n0) -> StepResult:
    """``StepResult(...)`` without the frozen dataclass's per-field setattr (~2 us a step, as
    :func:`dqjl_marl.core.state.make_state`)."""
    res = object.__new__(StepResult)
    res.__dict__.update(
        reward=reward,
        components=comps,
        collision=collision,
        instructed=instructed,
        terminated=terminated,
        truncated=truncated,
        n_lane0=n0,
    )
    return res


def _outcome_one(params: Params, state: State, n0: int, hit: bool):
    """Reward components, reward, terminated, truncated and clear time of a batch of one
    (``(1,)`` arrays) after a step from ``state`` that leaves ``n0`` vehicles in lane 0: the
    numbers of the batched code in :func:`step`, from Python scalars (a dozen numpy calls on
    1-element arrays cost more than the arithmetic)."""
    lane0 = params.lane0_reward * float(n0)
    collision = float(params.collision_reward) if hit else 0.0
    t_new = int(state.t[0]) + 1
    terminated = n0 == 0 or (hit and bool(params.terminate_on_collision))
    truncated = t_new >= int(state.t_max[0]) and not terminated
    clear_time = state.clear_time
    if n0 == 0 and math.isnan(clear_time[0]):
        clear_time = np.array([float(t_new) * params.dt])
    comps = {"lane0": np.array([lane0]), "collision": np.array([collision])}
    reward = np.array([collision if hit else lane0])
    return comps, reward, np.array([terminated]), np.array([truncated]), clear_time


def _freeze(done: np.ndarray, old: State, new: State, res: StepResult):
    """Rows that were already done keep their state; their step reward is 0."""
    live = ~done
    comps = {k: np.where(live, v, 0.0) for k, v in res.components.items()}
    res = StepResult(
        reward=np.where(live, res.reward, 0.0),
        components=comps,
        collision=res.collision & live,
        instructed=res.instructed & live[:, None],
        terminated=old.terminated | (live & res.terminated),
        truncated=old.truncated | (live & res.truncated),
        n_lane0=np.where(live, res.n_lane0, old.n_lane0),
    )
    return where(done, old, new), res


def _blocked(pull, x, length, lane, active, d: float) -> np.ndarray:
    """(B, K) pull-over candidates that would leave less than ``d`` to some lane-1 vehicle."""
    rows, cols = np.nonzero(pull)
    xi, li = x[rows, cols][:, None], length[rows, cols][:, None]
    xj, lj = x[rows], length[rows]
    in1 = active[rows] & (lane[rows] == 1)
    # Intervals [rear - 0, front + d] overlapping in either order means a gap below d.
    close = in1 & (xi + d > xj - lj) & (xj + d > xi - li)
    out = np.zeros(pull.shape, dtype=bool)
    out[rows, cols] = close.any(axis=1)
    return out


def no_instructions(state: State) -> np.ndarray:
    """An all-False ``(B, K)`` instruction array."""
    return np.zeros(state.x.shape, dtype=bool)


def central_instructions(state: State, actions: np.ndarray) -> np.ndarray:
    """``(B,)`` centralized actions in ``{0, ..., K}`` to a ``(B, K)`` instruction mask.

    ``a = K`` instructs nobody. Range is the caller's job (the envs raise on bad input).
    """
    K = state.n_slots
    a = np.asarray(actions).reshape(-1)
    return (_slots(state.x.shape) == a[:, None]) & (a[:, None] < K)


def limit_yields(state: State, requests: np.ndarray, max_per_step: int | None) -> np.ndarray:
    """Keep the ``max_per_step`` most downstream (largest ``x``) yield requests per env."""
    if max_per_step is None:
        return requests
    if max_per_step <= 0:
        return np.zeros_like(requests)
    score = np.where(requests, state.x, -np.inf)
    rank = np.argsort(np.argsort(-score, axis=1, kind="stable"), axis=1, kind="stable")
    return requests & (rank < max_per_step)


def rollout_emv(state: State, params: Params, max_steps: int | None = None) -> State:
    """Continue finished episodes without instructions until every EMV has passed ``L``.

    The MDP episode ends when lane 0 clears, before the EMV is through; its passing time needs the
    rest of its drive. After the episode nobody is instructed anymore and collisions no longer end
    anything: the EMV drives behind whatever stays in lane 0 (lane 0 never refills: pull-overs
    only go from lane 0 to lane 1). Only ``emv_pass_time`` of the result differs from the input.
    An EMV still short of ``L`` after ``max_steps`` more steps (default: ten times the episode
    limit; a lane-0 vehicle that can never pull over blocks it for good) keeps NaN.
    Nobody starts yielding after the episode: unconnected vehicles (``rho < 1``) do not apply
    the siren rule here either, so that the siren benchmark gives the same numbers at any
    ``rho`` (the siren rule belongs to the episode, as the controller does).

    Where lane 0 is empty, or with ``car_following: none`` and pull-overs without a gap check
    (the paper), the lane-0 vehicles no longer interact: stretches of their drives are computed
    at once (:func:`_lane0_leaders`) and only the EMV is stepped (:func:`_drive_emv`). Otherwise
    the whole dynamics is stepped (:func:`_rollout_by_steps`). Both give the numbers of stepping
    :func:`step` on, bit for bit.
    """
    pending = np.isnan(state.emv_pass_time)
    if not np.count_nonzero(pending):  # (ndarray.any costs ~3x np.count_nonzero)
        return state
    if max_steps is None:
        # from the paper's bound, not t_max: a small max_steps override must not cut it short
        bound = int(np.ceil(params.road_length / (state.v_b.min() * params.dt)))
        max_steps = 10 * max(int(state.t_max.max()), bound) + 100
    emv_pass = state.emv_pass_time.copy()
    independent = params.car_following == "none" and not params.pullover_requires_gap
    fast = pending if independent else pending & (state.n_lane0 == 0)
    if np.count_nonzero(fast):
        idx = np.nonzero(fast)[0]
        # (every row, as for a single env: no sub-batch to gather, ~30 numpy calls)
        sub = state if len(idx) == len(fast) else take(state, idx)
        emv_pass[idx] = _drive_emv(sub, params, max_steps)
    slow = pending & ~fast
    if np.count_nonzero(slow):
        idx = np.nonzero(slow)[0]
        emv_pass[idx] = _rollout_by_steps(take(state, idx), params, max_steps)
    return state.replace(emv_pass_time=emv_pass)


def _chunk(B: int, K: int) -> int:
    """Steps of the lane-0 drives that :func:`_drive_emv` computes at once: 128 for one env
    (the EMV of a random episode needs ~100 more steps after a collision; each chunk costs ~30
    numpy calls), fewer for large batches (at most ~64k numbers per array), at least 16."""
    return max(16, min(128, 65536 // (B * K)))


def _drive_emv(sub: State, params: Params, max_steps: int) -> np.ndarray:
    """``(B,)`` EMV passing times of ``sub`` driven on without instructions (NaN if not through
    after ``max_steps`` steps), for lane-0 vehicles that do not interact with each other."""
    L = params.road_length
    out = np.full(sub.t.shape, np.nan)
    in0 = sub.active & (sub.lane == 0)
    chunk = _chunk(*in0.shape)
    # the EMV's leader at the start of the next step (none once lane 0 is empty)
    empty = ~in0.any(axis=1)
    lead = (np.where(empty, np.inf, sub.emv_lead_rear), np.where(empty, 0.0, sub.emv_lead_v))
    # Only the slots in lane 0 now (in some row) can ever lead the EMV (lane 0 never gains
    # vehicles): the drives run on those columns only (their draws keep their slot numbers);
    # after a collision that is a few of the K slots.
    slots = np.flatnonzero(in0.any(axis=0))
    x, v, reaction, in0 = (a[:, slots] for a in (sub.x, sub.v, sub.reaction, in0))
    fixed = (sub.key, slots, sub.z[:, slots], sub.b_star[:, slots], sub.length[:, slots])
    emv = (sub.emv_x, sub.emv_v)
    t = sub.t
    done = 0
    while done < max_steps:
        h = min(chunk, max_steps - done)
        if np.count_nonzero(in0):
            x, v, reaction, in0, rears, speeds = _lane0_leaders(
                fixed, params, t, x, v, reaction, in0, h
            )
        else:  # free road
            rears, speeds = np.full((h, len(t)), np.inf), np.zeros((h, len(t)))
        if len(t) == 1:
            emv, lead, out = _emv_steps_one(params, emv, lead, rears, speeds, t, out)
        else:
            for j in range(h):
                ex = emv[0]
                emv = emv_step(params, *emv, *lead, rears[j], speeds[j])
                lead = rears[j], speeds[j]
                if np.count_nonzero(emv[0] >= L):
                    out = passing_time(params, t + j, ex, emv[0], out)
                    if not np.isnan(out).any():
                        break
        if not np.count_nonzero(np.isnan(out)):
            break
        done += h
        t = t + h
    return out


def _emv_steps_one(params: Params, emv, lead, rears, speeds, t, out):
    """:func:`emv_step` and :func:`passing_time` for ``len(rears)`` steps of a batch of one, in
    Python floats (:func:`emv_step_one`)."""
    L, dt = params.road_length, params.dt
    consts = emv_constants(params)
    ex, ev = float(emv[0][0]), float(emv[1][0])
    lr, lv = float(lead[0][0]), float(lead[1][0])
    t0 = int(t[0])
    for j, (nr, nlv) in enumerate(zip(rears[:, 0].tolist(), speeds[:, 0].tolist(), strict=True)):
        nx, nv = emv_step_floats(consts, ex, ev, lr, lv, nr, nlv)
        if ex < L <= nx:  # as passing_time
            out = np.array([(t0 + j + (L - ex) / max(nx - ex, 1e-12)) * dt])
            break
        ex, ev, lr, lv = nx, nv, nr, nlv
    return (np.array([ex]), np.array([ev])), (np.array([lr]), np.array([lv])), out


def _lane0_leaders(fixed, params: Params, t, x, v, reaction, in0, h: int):
    """The next ``h`` steps of the lane-0 vehicles ``in0`` without new instructions, at once.

    ``fixed`` is ``(key, slots, z, b_star, length)``: the episode keys, the slot numbers of the
    columns of the ``(B, k)`` arrays (a subset of the ``K`` slots, in order) and their yield
    flags, decelerations and lengths.

    Each drives on at constant speed or, if it yields, counts its reaction down and brakes with
    the step's noisy deceleration until it stops and pulls over; departing or pulling over takes
    it out of lane 0 for good. ``np.subtract.accumulate`` and ``np.add.accumulate`` run the
    explicit Euler updates ``v = max(0, v - b dt)`` and ``x += v dt`` in the order of
    :func:`step` (the clamp commutes: a speed at 0 stays 0), so the numbers are the same.

    Returns:
        ``x, v, reaction, in0`` after the ``h`` steps and the EMV's leader after each step,
        rear and speed ``(h, B)`` as :func:`lane0_leader` (``inf`` and 0 if none).
    """
    dt, L = params.dt, params.road_length
    key, slots, z, b_star, length = fixed
    B, K = x.shape
    j = np.arange(h)
    yielding = z & in0
    braking = yielding[..., None] & (j >= reaction[..., None])  # (B, K, h)
    vs = np.zeros((B, K, h + 1))  # speeds at the start of steps 0..h
    vs[..., 0] = v
    if np.count_nonzero(braking):
        b, k, s = np.nonzero(braking)
        eps = params.decel_noise_lane0 * rng.normal(key[b], rng.DECEL_NOISE, t[b] + s, slots[k])
        vs[b, k, s + 1] = np.maximum(0.0, b_star[b, k] + eps) * dt
        vs = np.maximum(np.subtract.accumulate(vs, axis=-1), 0.0)
    else:
        vs[..., 1:] = v[..., None]
    steps = vs[..., :-1] * dt
    steps[..., 0] += x  # x + v_0 dt, then + v_1 dt, ...: np.add.accumulate is sequential
    xs = np.add.accumulate(steps, axis=-1)
    vs = vs[..., 1:]
    rear = xs - length[..., None]
    # in lane 0 after each step: neither pulled over (stopped while yielding) nor departed
    stay = in0[..., None] & ~(yielding[..., None] & (vs == 0.0)) & ~(rear > L)
    rear = np.where(stay, rear, np.inf)
    lead = rear.argmin(axis=1)  # (B, h): the first slot on ties, as lane0_leader
    bi, si = np.arange(B)[:, None], j[None, :]
    lead_rear = rear[bi, lead, si]
    lead_v = vs[bi, lead, si] * (lead_rear < np.inf)
    reaction = np.where(yielding, np.maximum(reaction - h, 0), reaction)
    return xs[..., -1], vs[..., -1], reaction, stay[..., -1], lead_rear.T, lead_v.T


def _rollout_by_steps(sub: State, params: Params, max_steps: int) -> np.ndarray:
    """``(B,)`` EMV passing times of ``sub`` by stepping the whole dynamics on without
    instructions and with collisions no longer ending anything (NaN if not through after
    ``max_steps`` steps, or once a row stops changing for good)."""
    emv_pass = sub.emv_pass_time.copy()
    idx = np.arange(len(emv_pass))
    sub = sub.replace(connected=sub.real)  # no siren-rule yields after the episode
    if not params.pullover_requires_gap:
        # Lane 1 can no longer affect the EMV: lane-0 vehicles follow (IDM) or ignore
        # (constant speed) lane-0 leaders only, and pull over whatever lane 1 holds.
        sub = sub.replace(departed=sub.departed | (sub.real & (sub.lane == 1)))
    quiet = _no_termination(params)
    prev = sub
    for i in range(max_steps):
        sub, _res = step(
            sub, no_instructions(sub), quiet, freeze_done=False, check_collisions=False
        )
        emv_pass[idx] = sub.emv_pass_time
        waiting = np.isnan(sub.emv_pass_time)
        if i % 20 == 19:
            # Rows whose state no longer changes are stuck for good (a stopped lane-0
            # vehicle that can never find a gap): their EMV never passes.
            waiting &= (
                (sub.x != prev.x).any(axis=1)
                | (sub.v != prev.v).any(axis=1)
                | (sub.lane != prev.lane).any(axis=1)
                | (sub.reaction != prev.reaction).any(axis=1)
                | (sub.emv_x != prev.emv_x)
                | (sub.emv_v != prev.emv_v)
            )
        if not waiting.any():
            break
        if not waiting.all():
            sub, idx = take(sub, np.nonzero(waiting)[0]), idx[waiting]
        if i % 20 == 19:
            prev = sub
        elif not waiting.all():
            prev = take(prev, np.nonzero(waiting)[0])
    return emv_pass


@functools.lru_cache(maxsize=32)
def _no_termination(params: Params) -> Params:
    return dataclasses.replace(params, terminate_on_collision=False)
