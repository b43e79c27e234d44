"""Defining properties of safe_sequential, the planner and the shield (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.policies import (
    Planner,
    SafeSequential,
    Shield,
    make_policy,
    make_shield,
    rollout,
    safe_instructions,
)


def test_safe_sequential_never_collides(paper):
    # 400 training-distribution scenarios; the rule is collision-free by construction (the
    # 10,000-scenario check is in docs/results_eval.md).
    state = core.sample(paper, core.keys_from_seeds(np.arange(400) + 910_000))
    _, m, _ = rollout(paper, SafeSequential(), state)
    assert not m["collided"].any()
    assert np.isfinite(m["emv_passing_time"]).all()
    assert m["terminated"].mean() > 0.99


@pytest.mark.parametrize("preset", ["su2020ev_code", "multi_agent_dqjl_code", "realistic"])
def test_safe_sequential_never_collides_other_presets(preset):
    params = core.make_params(preset)
    state = core.sample(params, core.keys_from_seeds(np.arange(150) + 920_000))
    _, m, _ = rollout(params, make_policy("safe_sequential"), state)
    assert not m["collided"].any()


def test_safe_sequential_instructs_one_at_a_time_from_the_back(paper):
    state = core.sample(paper, core.keys_from_seeds(np.arange(50)), n=14, v_b=5.0)
    pol = SafeSequential()
    while not state.done.all():
        instr = pol(state, paper)
        assert instr.sum(axis=1).max() <= 1
        rows = np.nonzero(instr.any(axis=1))[0]
        for b in rows:
            k = int(np.nonzero(instr[b])[0][0])
            same = state.active[b] & (state.lane[b] == state.lane[b, k])
            behind = same & (state.x[b] < state.x[b, k])
            # Everything behind it in its lane has stopped (lane 1) or left lane 0 (lane 0).
            assert (state.v[b][behind] == 0).all()
        state, _ = core.step(state, instr, paper)


def test_planner_uses_fresh_keys_and_hides_reactions(paper):
    state = core.sample(paper, core.keys_from_seeds(np.arange(6) + 5), n=10, v_b=4.0)
    # Advance a few steps with a rule so some vehicles are reacting (hidden reaction > 0).
    for _ in range(3):
        state, _ = core.step(state, make_policy("all_now")(state, paper) & (state.lane == 1),
                             paper)
    other = state.replace(
        key=core.keys_from_seeds(np.arange(6) + 999),
        reaction=np.where(state.z, 7, state.reaction).astype(state.reaction.dtype),
    )
    a = Planner(n_samples=4, horizon=10, verify_samples=8, seed=3)
    b = Planner(n_samples=4, horizon=10, verify_samples=8, seed=3)
    a.reset(state, paper)
    b.reset(other, paper)
    for _ in range(4):
        ia, ib = a(state, paper), b(other, paper)
        np.testing.assert_array_equal(ia, ib)
        state, _ = core.step(state, ia, paper)
        other = other.replace(**{f: getattr(state, f) for f in ("x", "v", "lane", "z", "t",
                                                               "departed", "emv_x", "emv_v")})


def test_planner_last_hits_are_the_collisions_its_scores_charge(paper):
    """``last_hits`` (read by the research probes) marks exactly the rollouts the score charges
    a collision for; "nobody, then safe_sequential" never collides under ``paper``."""
    state = core.sample(paper, core.keys_from_seeds(np.arange(4) + 21), n=14, v_b=5.0)
    planner = Planner(n_samples=16, horizon=40, candidates="none|siren", collision_cost=1e7,
                      seed=2)
    cands = np.stack([np.zeros((4, paper.K), bool), make_policy("all_now")(state, paper)])
    _, per_sample = planner._scores(state, paper, cands, np.arange(4), 16, np.zeros(2))
    assert planner.last_hits.shape == (4, 2, 16)
    np.testing.assert_array_equal(planner.last_hits, per_sample < -1e6)
    assert not planner.last_hits[:, 0].any() and planner.last_hits[:, 1].any()


def test_planner_beats_none_on_return(paper):
    state = core.sample(paper, core.keys_from_seeds(np.arange(4) + 77), n=8, v_b=5.0)
    _, m_none, _ = rollout(paper, make_policy("none"), state)
    _, m_plan, _ = rollout(paper, Planner(n_samples=4, horizon=30, verify_samples=8), state,
                           seed=1)
    assert m_plan["return"].mean() > m_none["return"].mean()
    assert not m_plan["collided"].any()


def test_planner_bad_options():
    with pytest.raises(ValueError, match="n_samples"):
        Planner(n_samples=0)
    with pytest.raises(ValueError, match="candidate"):
        Planner(candidates=("none", "teleport"))


@pytest.mark.parametrize("spec", ["rule", "rollout:0.0,n_samples=4,horizon=10"])
def test_shield_never_lets_a_masked_instruction_through(paper, spec):
    state = core.sample(paper, core.keys_from_seeds(np.arange(40) + 300), n=12, v_b=5.0)
    inner = make_policy("all_now")
    shield = make_shield(inner, spec)
    shield.reset(state, paper, seed=0)
    total_masked = 0
    for _ in range(60):
        if state.done.all():
            break
        proposal = inner(state, paper) & state.active & ~state.z
        out = shield(state, paper)
        safe = safe_instructions(state, paper)
        assert not (out & ~proposal).any()  # never adds anything
        masked = proposal & ~out
        total_masked += int(masked.sum())
        # Rows where something was masked only keep provably safe instructions.
        rows = masked.any(axis=1)
        assert not (out[rows] & ~safe[rows]).any()
        state, _ = core.step(state, out, paper)
    assert total_masked > 0
    assert shield.masked == total_masked


@pytest.mark.parametrize("inner", ["all_now", "siren", "random"])
def test_rule_shield_makes_any_policy_collision_free(paper, inner):
    state = core.sample(paper, core.keys_from_seeds(np.arange(200) + 40_000))
    _, m_raw, _ = rollout(paper, make_policy(inner), state, seed=0)
    _, m, _ = rollout(paper, Shield(make_policy(inner), mode="rule"), state, seed=0)
    assert m_raw["collided"].any()
    assert not m["collided"].any()


def test_shield_bad_spec():
    with pytest.raises(ValueError, match="shield"):
        make_shield(make_policy("none"), "magic:0.1")
    with pytest.raises(ValueError, match="threshold"):
        make_shield(make_policy("none"), "rollout:lots")


def test_planner_reported_belief_knows_only_whether_a_driver_has_reacted():
    # belief=reported (for car_following: idm): the planner may know whether an instructed
    # vehicle's driver has reacted, never how many reaction steps are left.
    params = core.make_params("realistic")
    state = core.sample(params, core.keys_from_seeds(np.arange(6) + 5), n=10, v_b=4.0)
    for _ in range(3):
        state, _ = core.step(state, make_policy("all_now")(state, params) & (state.lane == 1),
                             params)
    assert (state.z & (state.reaction > 0)).any()
    other = state.replace(
        key=core.keys_from_seeds(np.arange(6) + 999),
        reaction=np.where(state.z & (state.reaction > 0), 9, state.reaction).astype(
            state.reaction.dtype),
    )
    a = Planner(n_samples=4, horizon=10, verify_samples=8, belief="reported", seed=3)
    b = Planner(n_samples=4, horizon=10, verify_samples=8, belief="reported", seed=3)
    a.reset(state, params)
    b.reset(other, params)
    np.testing.assert_array_equal(a(state, params), b(other, params))
    # The rollouts' remaining reaction of a vehicle still reacting is >= 1 (it has not reacted),
    # and 0 for one that has.
    fresh = a._fresh(state, params, 1, 1)
    still = state.real & state.z & (state.reaction > 0)
    assert (fresh.reaction[still] >= 1).all()
    assert (fresh.reaction[state.z & ~still] == 0).all()
    with pytest.raises(ValueError, match="belief"):
        Planner(belief="telepathy")


def test_planner_deadlock_predicate_is_a_block_for_good(realistic, helpers):
    """``deadlocked``: a stopped lane-0 yielder beside a stopped lane-1 yielder never pulls
    over (docs/model.md §15); beside a lane-1 vehicle that drives on it does."""
    from dqjl_marl.policies.planner import deadlocked

    base = core.exact(realistic, helpers.scenario([80.0, 82.0, 20.0], [0, 1, 1], v_b=5.0))
    for lane1_stopped in (True, False):
        z = base.z.copy()
        v = base.v.copy()
        z[0, 0] = True
        v[0, 0] = 0.0  # the lane-0 yielder has stopped beside the lane-1 vehicle
        if lane1_stopped:
            z[0, 1] = True
            v[0, 1] = 0.0
        s = base.replace(z=z, v=v, reaction=np.zeros_like(base.reaction))
        states, _ = helpers.run_episode(s, realistic, max_steps=80)
        stuck = [bool(deadlocked(st, realistic)[0]) for st in states]
        if lane1_stopped:  # blocked for good: it is still in lane 0 at the end
            assert all(stuck) and states[-1].lane[0, 0] == 0
        else:  # the lane-1 vehicle drives on, the gap opens, it pulls over
            assert not any(stuck) and states[-1].lane[0, 0] == 1
    with pytest.raises(ValueError, match="deadlock_cost"):
        Planner(deadlock_cost=-1.0)


def test_planner_next_candidates_name_connected_vehicles_only(paper):
    """``next`` and ``next_block`` pick the rearmost *connected* lane-0 vehicle: telling an
    unconnected one is a no-op in the core, so it is no candidate of its own."""
    from dqjl_marl.policies.planner import _candidate

    state = core.sample(paper, core.keys_from_seeds(np.arange(20) + 3), n=12, v_b=5.0)
    lane0 = state.real & (state.lane == 0)
    score = np.where(lane0, state.x, np.inf)
    rear = score.argmin(axis=1)
    rows = np.arange(state.batch_size)
    connected = state.connected.copy()
    connected[rows, rear] = False  # the rearmost lane-0 vehicle cannot be told
    cut = state.replace(connected=connected)
    for name in ("next", "next_block"):
        out = _candidate(name, cut, paper)
        assert not (out & ~cut.connected).any()
        assert not out[rows, rear].any()
    full = _candidate("next", state, paper)  # rho = 1: unchanged, the rearmost one
    assert full[rows, rear].all()


def test_planner_next1_candidate_is_the_rearmost_free_blocking_lane1_vehicle(paper):
    """``next1`` instructs one vehicle: the rearmost uninstructed connected lane-1 vehicle whose
    rear is not entirely ahead of the rearmost uninstructed lane-0 vehicle (by the safety gap),
    and nobody where there is none."""
    from dqjl_marl.policies.planner import _candidate

    state = core.sample(paper, core.keys_from_seeds(np.arange(30) + 7), n=12, v_b=5.0)
    out = _candidate("next1", state, paper)
    assert out.sum(axis=1).max() <= 1
    free = state.real & ~state.departed & ~state.z & state.connected
    for b in range(state.batch_size):
        l0 = np.nonzero(free[b] & (state.lane[b] == 0))[0]
        if not l0.size:
            assert not out[b].any()
            continue
        x_r = state.x[b, l0].min()
        block = np.nonzero(free[b] & (state.lane[b] == 1)
                           & (state.x[b] - state.length[b] < x_r + paper.safety_gap))[0]
        if not block.size:
            assert not out[b].any()
        else:
            assert out[b, block[state.x[b, block].argmin()]]
    # once that vehicle is instructed, the candidate moves on to the next one behind r
    z = state.z | out
    again = _candidate("next1", state.replace(z=z), paper)
    assert not (again & out).any()
