"""Transition, reward and episode end (docs/model.md §3-5): hand-built situations and statistical
checks.

The randomised invariants over whole episodes live in ``test_properties.py``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.core.dynamics import collisions


def instr_for(state: core.State, *slots: int) -> np.ndarray:
    out = core.no_instructions(state)
    out[:, list(slots)] = True
    return out


def with_fields(state: core.State, **fields) -> core.State:
    """A hand-edited state (recomputing the neighbour order and the EMV's leader)."""
    from dqjl_marl.core.emv import lane0_leader
    from dqjl_marl.core.state import sort_order

    s = state.replace(**fields)
    act = s.real & ~s.departed
    rear, v = lane0_leader(s.x, s.v, s.length, act & (s.lane == 0))
    return s.replace(order=sort_order(s.x, s.lane, act, 150.0), emv_lead_rear=rear, emv_lead_v=v)


# Instructions ------------------------------------------------------------------------------


def test_instruction_sets_yield_and_reaction(paper, helpers):
    s = core.exact(paper, helpers.scenario([60.0, 30.0, 40.0], [0, 0, 1]))
    s1, res = core.step(s, instr_for(s, 1), paper)
    assert res.instructed[0].tolist()[:3] == [False, True, False]
    assert s1.z[0, :3].tolist() == [False, True, False]
    assert s1.instructed_at[0, :3].tolist() == [-1, 0, -1]
    # drawn r >= 1, already counted down once in the instruction step (no braking then)
    assert s1.reaction[0, 1] >= 0
    assert s1.v[0, 1] == 5.0
    # instructing again does nothing: no new draw, no new instruction time
    s2, res2 = core.step(s1, instr_for(s1, 1), paper)
    assert not res2.instructed.any()
    assert s2.instructed_at[0, 1] == 0
    assert s2.reaction[0, 1] == max(s1.reaction[0, 1] - 1, 0)


def test_instructions_to_padding_do_nothing(paper, helpers):
    s = core.exact(paper, helpers.scenario([60.0, 40.0], [0, 1]))
    everyone = np.ones(s.x.shape, dtype=bool)
    s1, res = core.step(s, everyone, paper)
    assert res.instructed[0, :2].all() and not res.instructed[0, 2:].any()
    assert not s1.z[0, 2:].any() and (s1.instructed_at[0, 2:] == -1).all()
    assert (s1.reaction[0, 2:] == 0).all()
    for name in ("x", "v", "length", "b_star", "lost"):
        assert (getattr(s1, name)[0, 2:] == 0).all()


def test_instructions_to_departed_do_nothing(paper, helpers):
    # lane-0 vehicle at the end departs after 6 steps; another one keeps the episode alive
    s = core.exact(paper, helpers.scenario([150.0, 20.0], [0, 0]))
    for _ in range(6):
        s, _ = core.step(s, core.no_instructions(s), paper)
    assert s.departed[0, 0] and not s.departed[0, 1]
    s1, res = core.step(s, instr_for(s, 0), paper)
    assert not res.instructed.any() and not s1.z[0, 0]


def test_reaction_time_geometric(paper, helpers):
    """r ~ Geometric(p) on {1, 2, ...}, p = dt / 2.3: the vehicle does not brake in the r steps
    from its instruction (included) and brakes in step r after it."""
    B = 12_000
    paper = core.make_params(paper, max_vehicles=2, n_min=1, n_max=2)  # two slots: a fast batch
    spec = helpers.scenario([100.0, 100.0], [0, 1], v_b=2.0)
    s = core.exact(paper, [spec] * B, keys=core.keys_from_seeds(np.arange(B)))
    first_brake = np.full((B, 2), -1)
    instr = instr_for(s, 0, 1)
    for t in range(160):
        new, _ = core.step(s, instr if t == 0 else core.no_instructions(s), paper,
                           freeze_done=False)
        braked = (new.v[:, :2] < s.v[:, :2]) & (first_brake < 0)
        first_brake[braked] = t
        s = new
    assert (first_brake >= 1).mean() > 0.9999  # never brakes in the instruction step
    r = first_brake[first_brake >= 1].astype(float)
    assert r.size >= 2 * B - 2  # all but the far tail braked within 160 steps
    p = paper.reaction_p
    assert p == pytest.approx(0.2 / 2.3)
    se = math.sqrt((1 - p) / p**2 / r.size)
    assert abs(r.mean() - 1 / p) < 5 * se  # mean 11.5 steps = 2.3 s
    assert r.mean() * paper.dt == pytest.approx(2.3, abs=0.06)
    for k in (1, 2, 5):
        pk = (1 - p) ** (k - 1) * p
        assert abs(np.mean(r == k) - pk) < 5 * math.sqrt(pk * (1 - pk) / r.size)
    assert abs(np.mean(r > 10) - (1 - p) ** 10) < 0.015
    # lane 0 and lane 1 draws are independent (different slots)
    assert abs(np.corrcoef(first_brake[:, 0], first_brake[:, 1])[0, 1]) < 0.05


def test_geometric_sampler_distribution():
    keys = core.keys_from_seeds(np.arange(200_000))
    r = core.rng.geometric(keys, core.rng.REACTION, 0, 3, 0.25)
    assert r.min() == 1
    assert abs(r.mean() - 4.0) < 0.03
    assert core.rng.geometric(keys[:5], core.rng.REACTION, 0, 0, 1.0).tolist() == [1] * 5


@pytest.mark.parametrize("preset", ["paper", "su2020ev_code"])
def test_deceleration_noise(preset, helpers):
    """b = b* + eps with eps ~ N(0, sigma_lane^2), drawn afresh every step."""
    params = core.make_params(preset, max_vehicles=2, n_min=1, n_max=2)
    B = 8000
    spec = helpers.scenario([90.0, 90.0], [0, 1], v_b=9.0, b_star=[3.0, 4.0])
    s = core.exact(params, [spec] * B, keys=core.keys_from_seeds(np.arange(B) + 10**6))
    s = s.replace(z=s.real.copy())  # yielding, reacted: brakes from the first step
    b1 = (s.v - core.step(s, core.no_instructions(s), params)[0].v) / params.dt
    s2 = core.step(s, core.no_instructions(s), params)[0]
    b2 = (s2.v - core.step(s2, core.no_instructions(s2), params)[0].v) / params.dt
    for lane, b_star, sigma in ((0, 3.0, params.decel_noise_lane0),
                                (1, 4.0, params.decel_noise_lane1)):
        b = b1[:, lane]
        assert abs(b.mean() - b_star) < 5 * sigma / math.sqrt(B)
        assert abs(b.std() - sigma) < 5 * sigma / math.sqrt(2 * B)
        assert abs(np.corrcoef(b, b2[:, lane])[0, 1]) < 0.05  # fresh noise each step
    assert abs(np.corrcoef(b1[:, 0], b1[:, 1])[0, 1]) < 0.05


def test_braking_never_negative_and_clipped(paper, helpers):
    s = core.exact(paper, helpers.scenario([90.0], [1], v_b=0.3))
    s = s.replace(z=s.real.copy())
    s1, _ = core.step(s, core.no_instructions(s), paper, freeze_done=False)
    assert s1.v[0, 0] == 0.0  # 0.3 - ~0.7 clipped at 0
    assert s1.x[0, 0] == pytest.approx(90.0 + 0.3 * 0.2)  # Euler: x moves with the old speed
    s2, _ = core.step(s1, core.no_instructions(s1), paper, freeze_done=False)
    assert s2.v[0, 0] == 0.0 and s2.x[0, 0] == s1.x[0, 0]


def test_non_yielding_constant_speed(paper, helpers):
    s = core.exact(paper, helpers.scenario([100.0, 50.0, 80.0], [0, 0, 1], v_b=4.0))
    s1, _ = core.step(s, instr_for(s, 1), paper)
    real = s.real
    np.testing.assert_array_equal(s1.x[real], s.x[real] + s.v[real] * paper.dt)
    np.testing.assert_array_equal(s1.v[real], s.v[real])


# Pull-over ---------------------------------------------------------------------------------


def test_pullover_same_step_as_stop(paper, helpers):
    s = core.exact(paper, helpers.scenario([100.0, 60.0], [0, 1], v_b=5.0))
    s = s.replace(z=s.real.copy())
    seen_stop = False
    for _ in range(30):
        new, _ = core.step(s, core.no_instructions(s), paper, freeze_done=False)
        if new.v[0, 0] == 0 and s.v[0, 0] > 0:
            assert new.lane[0, 0] == 1  # in the same step
            seen_stop = True
        if new.v[0, 0] > 0:
            assert new.lane[0, 0] == 0
        assert new.lane[0, 1] == 1  # lane-1 vehicles never change lane
        s = new
    assert seen_stop


def _pullover_state(params: core.Params, helpers, lane1_x: float, lane1_v: float):
    """A yielding lane-0 vehicle at 50 m about to stop, a lane-1 vehicle beside it at
    ``lane1_x`` driving at ``lane1_v``, and a lane-0 vehicle far ahead."""
    s = core.exact(params, helpers.scenario([140.0, 50.0, lane1_x], [0, 0, 1], v_b=5.0))
    z = np.zeros_like(s.z)
    z[0, 1] = True
    v = s.v.copy()
    v[0, 1] = 0.1
    v[0, 2] = lane1_v
    return with_fields(s, z=z, v=v)


def test_pullover_landing_on_lane1_vehicle_collides(paper, helpers):
    s = _pullover_state(paper, helpers, lane1_x=52.0, lane1_v=0.0)
    s1, res = core.step(s, core.no_instructions(s), paper)
    assert s1.lane[0, 1] == 1 and s1.v[0, 1] == 0.0
    assert res.collision[0] and s1.collided[0] and s1.terminated[0]
    assert s1.crashed[0, 1] and s1.crashed[0, 2] and not s1.crashed[0, 0]
    assert res.reward[0] == -2000.0


def test_pullover_requires_gap_waits(helpers):
    params = core.make_params("paper", pullover_requires_gap=True)
    s = _pullover_state(params, helpers, lane1_x=52.0, lane1_v=5.0)
    moved = None
    for t in range(12):
        new, res = core.step(s, core.no_instructions(s), params)
        assert not res.collision.any()
        lane1_rear = new.x[0, 2] - new.length[0, 2]
        if new.lane[0, 1] == 1 and moved is None:
            moved = t
            # it moves in the first step the gap to the lane-1 vehicle is at least d
            assert lane1_rear - new.x[0, 1] >= params.safety_gap
            prev_rear = s.x[0, 2] - s.length[0, 2]
            assert prev_rear - s.x[0, 1] < params.safety_gap
        if moved is None:
            assert new.lane[0, 1] == 0 and new.v[0, 1] == 0.0
        s = new
    assert moved is not None and moved > 0


def test_pullover_gap_exactly_d_moves(helpers):
    params = core.make_params("paper", pullover_requires_gap=True)
    s = _pullover_state(params, helpers, lane1_x=40.0, lane1_v=0.0)
    # the yielding vehicle stops at 50 + 0.1 dt = 50.02; put a stopped lane-1 leader exactly d
    # ahead of that front, and check both sides of the threshold
    x_stop = 50.0 + 0.1 * params.dt
    for rear, expect in ((x_stop + params.safety_gap, 1), (x_stop + params.safety_gap - 1e-6, 0)):
        x = s.x.copy()
        x[0, 2] = rear + s.length[0, 2]
        s2 = with_fields(s, x=x)
        if x_stop + params.safety_gap != rear:  # float check of the threshold itself
            continue
        new, _ = core.step(s2, core.no_instructions(s2), params)
        assert new.lane[0, 1] == expect
    # a lane-1 vehicle behind: its front must stay d behind the rear of the pulled-over one
    x = s.x.copy()
    x[0, 2] = 50.0 - 5.0 - 0.1
    new, _ = core.step(with_fields(s, x=x), core.no_instructions(s), params)
    assert new.lane[0, 1] == 0


def test_pullover_without_gap_option_always_moves(paper, helpers):
    s = _pullover_state(paper, helpers, lane1_x=20.0, lane1_v=0.0)
    new, res = core.step(s, core.no_instructions(s), paper)
    assert new.lane[0, 1] == 1 and not res.collision.any()


# Departure ---------------------------------------------------------------------------------


def test_departure_boundary_and_inert(paper, helpers):
    s = core.exact(paper, helpers.scenario([150.0, 20.0], [0, 0], v_b=5.0))
    s = with_fields(s, z=np.array([[True] + [False] * 19]),
                    reaction=np.array([[50] + [0] * 19], dtype=np.int32))
    states = [s]
    for _ in range(10):
        s, _ = core.step(s, core.no_instructions(s), paper)
        states.append(s)
    # x = 150 + k (1 m per step); on the segment while x - l <= L: departs at k = 6
    for k, st in enumerate(states):
        assert st.departed[0, 0] == (k >= 6), k
        assert st.n_lane0[0] == (1 if k >= 6 else 2)
    frozen = states[6]
    for st in states[7:]:
        for name in ("x", "v", "lane", "z", "reaction", "lost", "instructed_at", "crashed"):
            assert getattr(st, name)[0, 0] == getattr(frozen, name)[0, 0], name


# Collision rule ----------------------------------------------------------------------------


def test_collision_inequality():
    d = 0.2
    # slots: follower (front 39.8), leader (rear 40.0 = 45 - 5): 39.8 + 0.2 == 40.0 exactly
    x = np.array([[45.0, 39.8]])
    length = np.array([[5.0, 5.0]])
    lane = np.zeros((1, 2), dtype=np.int8)
    act = np.ones((1, 2), dtype=bool)
    order = np.array([[1, 0]])
    assert 39.8 + d == 40.0
    hit, crashed = collisions(order, x, length, lane, act, d)
    assert not hit[0] and crashed is None
    x2 = np.array([[45.0, 39.8 + 1e-9]])
    hit, crashed = collisions(order, x2, length, lane, act, d)
    assert hit[0] and crashed[0].all()
    # much further apart is fine; different lanes never collide; inactive never collide
    hit, _ = collisions(order, np.array([[45.0, 30.0]]), length, lane, act, d)
    assert not hit[0]
    hit, _ = collisions(order, np.array([[45.0, 44.0]]), length, np.array([[0, 1]], np.int8),
                        act, d)
    assert not hit[0]
    hit, _ = collisions(order, np.array([[45.0, 44.0]]), length, lane,
                        np.array([[True, False]]), d)
    assert not hit[0]


def test_collision_in_step(paper, helpers):
    """Stopped vehicles stay where they are, so the hand-set gaps are exact."""
    base = core.exact(paper, helpers.scenario([100.0, 45.0, 39.8, 60.0], [0, 0, 0, 1]))
    v = np.where(base.real, 0.0, 0.0)
    s = with_fields(base, v=v)
    s1, res = core.step(s, core.no_instructions(s), paper)
    assert not res.collision[0] and res.reward[0] == -3.0  # gap exactly d: no collision
    x = s.x.copy()
    x[0, 2] = 39.81
    s = with_fields(base, v=v, x=x)
    s1, res = core.step(s, core.no_instructions(s), paper)
    assert res.collision[0] and res.reward[0] == -2000.0
    assert res.components["collision"][0] == -2000.0 and res.components["lane0"][0] == -3.0
    assert s1.terminated[0] and not s1.truncated[0] and s1.collided[0]
    assert s1.crashed[0].tolist()[:4] == [False, True, True, False]
    # the same overlap across lanes is no collision
    lane = s.lane.copy()
    lane[0, 2] = 1
    s = with_fields(base, v=v, x=x, lane=lane)
    _, res = core.step(s, core.no_instructions(s), paper)
    assert not res.collision[0]


def test_no_termination_on_collision_option(helpers):
    params = core.make_params("paper", terminate_on_collision=False)
    base = core.exact(params, helpers.scenario([100.0, 45.0, 30.0], [0, 0, 0]))
    x = base.x.copy()
    x[0, 2] = 39.9
    s = with_fields(base, v=np.zeros_like(base.v), x=x)
    for _ in range(3):
        s, res = core.step(s, core.no_instructions(s), params)
        assert res.collision[0] and res.reward[0] == -2000.0
        assert not s.terminated[0] and s.collided[0]


# Reward and episode end --------------------------------------------------------------------


def test_reward_is_minus_n0(paper, helpers):
    s = core.exact(paper, helpers.scenario([100.0, 80.0, 60.0, 90.0], [0, 0, 0, 1]))
    s1, res = core.step(s, core.no_instructions(s), paper)
    assert res.reward[0] == -3.0 and res.components["lane0"][0] == -3.0
    assert res.components["collision"][0] == 0.0
    assert s1.ep_return[0] == -3.0
    params = core.make_params("paper", lane0_reward=-0.5, collision_reward=-10.0)
    _, res = core.step(s, core.no_instructions(s), params)
    assert res.reward[0] == -1.5


def test_terminated_when_lane0_clears(paper, helpers):
    s = core.exact(paper, helpers.scenario([100.0, 90.0], [0, 1], v_b=5.0))
    s = s.replace(z=s.real.copy())  # both yielding, reacted
    t = 0
    while not s.done[0]:
        s, res = core.step(s, core.no_instructions(s), paper)
        t += 1
    assert s.terminated[0] and not s.truncated[0]
    assert s.n_lane0[0] == 0 and res.reward[0] == 0.0
    assert s.clear_time[0] == pytest.approx(t * paper.dt)
    assert s.ep_return[0] == -(t - 1)


@pytest.mark.parametrize("v_b, t_max", [(5.0, 150), (2.0, 375), (3.0, 250), (7.0, 108),
                                         (9.0, 84), (4.0, 188)])
def test_t_max(paper, v_b, t_max):
    assert int(paper.t_max(v_b)) == t_max == math.ceil(150 / (v_b * 0.2) - 1e-9)
    s = core.sample(paper, core.keys_from_seeds([0]), n=4, v_b=v_b)
    assert s.t_max[0] == t_max


def test_truncated_exactly_at_t_max(paper, helpers):
    s = core.exact(paper, helpers.scenario([20.0], [0], v_b=5.0))
    s = with_fields(s, v=np.where(s.real, 1.0, 0.0))  # too slow to depart within T_max
    assert s.t_max[0] == 150
    for t in range(1, 151):
        s, res = core.step(s, core.no_instructions(s), paper)
        assert s.truncated[0] == (t == 150) and not s.terminated[0]
        assert res.truncated[0] == (t == 150)
    assert s.t[0] == 150
    s2, res = core.step(s, core.no_instructions(s), paper)
    assert s2.t[0] == 150 and res.reward[0] == 0.0  # frozen


def test_max_steps_override(helpers):
    params = core.make_params("paper", max_steps=7)
    s = core.exact(params, helpers.scenario([20.0], [0], v_b=5.0))
    assert s.t_max[0] == 7
    for _ in range(7):
        s, _ = core.step(s, core.no_instructions(s), params)
    assert s.truncated[0] and s.t[0] == 7


def test_no_instructions_clears_within_t_max(paper):
    """The paper's bound: doing nothing clears lane 0 within T_max (constant speed)."""
    for v_b in (2.0, 5.0, 9.0):
        s = core.sample(paper, core.keys_from_seeds(np.arange(300)), n=20, v_b=v_b)
        while not s.done.all():
            s, _ = core.step(s, core.no_instructions(s), paper)
        assert s.terminated.all() and not s.truncated.any() and not s.collided.any()


def test_done_rows_frozen(paper, helpers):
    specs = [helpers.scenario([150.0], [0], v_b=5.0), helpers.scenario([20.0], [0], v_b=5.0)]
    s = core.exact(paper, specs)
    for _ in range(6):
        s, _ = core.step(s, core.no_instructions(s), paper)
    assert s.terminated[0] and not s.done[1]
    everyone = np.ones(s.x.shape, dtype=bool)
    s2, res = core.step(s, everyone, paper)
    for name in core.state.FIELDS:
        np.testing.assert_array_equal(getattr(s2, name)[0], getattr(s, name)[0], err_msg=name)
    assert res.reward[0] == 0.0 and not res.instructed[0].any()
    assert res.components["lane0"][0] == 0.0
    assert res.terminated[0] and not res.truncated[0]
    assert s2.t[1] == s.t[1] + 1 and res.instructed[1, 0]
    # freeze_done=False steps a finished row anyway
    s3, _ = core.step(s, core.no_instructions(s), paper, freeze_done=False)
    assert s3.t[0] == s.t[0] + 1


# Centralized and multi-agent action helpers ------------------------------------------------


def test_central_instructions(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(3)), n=5, v_b=5.0)
    m = core.central_instructions(s, np.array([0, 4, paper.K]))
    assert m.shape == (3, paper.K)
    assert m[0].nonzero()[0].tolist() == [0]
    assert m[1].nonzero()[0].tolist() == [4]
    assert not m[2].any()


def test_limit_yields(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(4)), n=10, v_b=5.0)
    req = s.real.copy()
    assert core.limit_yields(s, req, None) is req
    assert not core.limit_yields(s, req, 0).any()
    two = core.limit_yields(s, req, 2)
    assert (two.sum(axis=1) == 2).all()
    for b in range(4):
        kept = s.x[b, two[b]]
        others = s.x[b, req[b] & ~two[b]]
        assert kept.min() >= others.max()
    assert (core.limit_yields(s, req, 100) == req).all()
    sparse = np.zeros_like(req)
    sparse[:, 3] = True
    assert (core.limit_yields(s, sparse, 2) == sparse).all()


# IDM car-following (the realistic preset) --------------------------------------------------


def test_idm_never_above_v_b_and_no_collisions(realistic):
    s = core.sample(realistic, core.keys_from_seeds(np.arange(500)))
    while not s.done.all():
        prev = s
        s, res = core.step(s, core.no_instructions(s), realistic)
        assert not res.collision.any()
        assert (s.v <= s.v_b[:, None]).all() and (s.v >= 0).all()
        live = prev.active & ~prev.done[:, None]
        np.testing.assert_array_equal(s.x[live], (prev.x + prev.v * 0.2)[live])
    # unlike `none`, IDM slows the dense initial platoons (gaps >= 2 m, far below IDM's
    # s0 + v T), so some episodes are truncated instead of cleared within T_max
    assert s.terminated.any() and s.done.all()


def test_idm_yielding_brakes_at_least_as_hard_as_idm(realistic, helpers):
    """A yielding vehicle close behind a stopped one brakes harder than b*: IDM asks more."""
    # slots (canonical order): 0 lane 0 far ahead, 1 lane-1 leader, 2 yielding lane-1 follower
    s = core.exact(realistic, helpers.scenario([140.0, 60.0, 50.0], [0, 1, 1], v_b=8.0,
                                               b_star=[3.5, 3.5, 1.0]))
    v = s.v.copy()
    v[0, 1] = 0.0
    z = np.zeros_like(s.z)
    z[0, 2] = True
    s = with_fields(s, v=v.copy(), z=z.copy())
    s1, _ = core.step(s, core.no_instructions(s), realistic)
    b = (s.v[0, 2] - s1.v[0, 2]) / realistic.dt
    assert b == pytest.approx(realistic.idm_max_decel)  # far beyond b* + noise
    # the same vehicle with nobody close ahead brakes at about b* (noise only)
    x = s.x.copy()
    x[0, 1] = 150.0
    v[0, 1] = 8.0
    s_free = with_fields(s, x=x, v=v)
    s2, _ = core.step(s_free, core.no_instructions(s_free), realistic)
    b2 = (8.0 - s2.v[0, 2]) / realistic.dt
    assert abs(b2 - 1.0) < 5 * realistic.decel_noise_lane1
    # a non-yielding follower behind a stopped leader brakes too (IDM) instead of crashing
    z[0, 2] = False
    s3 = with_fields(s, z=z.copy())
    s4, _ = core.step(s3, core.no_instructions(s3), realistic)
    assert s4.v[0, 2] == pytest.approx(8.0 - realistic.idm_max_decel * realistic.dt)


def test_idm_free_road_keeps_v_b(realistic, helpers):
    s = core.exact(realistic, helpers.scenario([100.0, 30.0], [0, 1], v_b=6.0))
    for _ in range(10):
        s, _ = core.step(s, core.no_instructions(s), realistic)
        assert (s.v[s.real] == 6.0).all()


def test_idm_follower_of_braking_vehicle_does_not_crash(realistic, helpers):
    """Under IDM, an uninstructed follower behind a yielding lane-1 vehicle stops behind it
    (under `none` it keeps its speed and crashes)."""
    spec = helpers.scenario([55.0, 100.0, 70.0], [0, 1, 1], v_b=5.0)
    for params, expect_crash in ((realistic, False), (core.make_params("paper"), True)):
        s = core.exact(params, spec)
        s = with_fields(s, z=np.array([[False, True] + [False] * 18]))
        crashed = False
        for _ in range(60):
            s, res = core.step(s, core.no_instructions(s), params, freeze_done=False)
            crashed |= bool(res.collision[0])
        assert crashed == expect_crash


def test_t_max_tiny_speed_does_not_overflow(paper):
    assert int(paper.t_max(1e-9)) == np.iinfo(np.int32).max


def test_collision_mask_reaches_past_a_short_vehicle():
    """Follower 0 misses the short vehicle 1 just ahead but reaches into the long vehicle 2."""
    x = np.array([[10.0, 14.0, 16.0]])
    length = np.array([[4.0, 1.0, 10.0]])
    lane = np.zeros((1, 3), dtype=np.int8)
    act = np.ones((1, 3), dtype=bool)
    hit, crashed = collisions(np.array([[0, 1, 2]]), x, length, lane, act, 0.2)
    assert hit[0] and crashed[0].tolist() == [True, True, True]
