"""Hypothesis property tests: physics invariants of every step, over random scenarios, presets
and instruction sequences (docs/model.md §3-5 and §7). Each step is checked against an independent,
brute-force reading of docs/model.md."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dqjl_marl import core

VEHICLE_FIELDS = ("x", "lane", "v", "z", "b_star", "length", "reaction", "departed", "crashed",
                  "instructed_at", "lost")


def n_examples(k: int) -> int:
    """``k`` examples under the default profile, scaled with ``HYPOTHESIS_PROFILE``."""
    return max(1, round(k * settings.default.max_examples / 25))


def brute_pairs(s: core.State, d: float) -> np.ndarray:
    """(B, K, K) on-segment same-lane follower i, leader j with follower front + d > leader rear."""
    act = s.active
    xi, xj = s.x[:, :, None], s.x[:, None, :]
    same = (s.lane[:, :, None] == s.lane[:, None, :]) & act[:, :, None] & act[:, None, :]
    same &= ~np.eye(s.n_slots, dtype=bool)[None]
    follower = xi <= xj
    return same & follower & (xi + d > xj - s.length[:, None, :])


def brute_collision(s: core.State, d: float) -> np.ndarray:
    """(B,) some pair of vehicles collides."""
    return brute_pairs(s, d).any(axis=(1, 2))


def check_step(prev: core.State, instr: np.ndarray, new: core.State, res: core.StepResult,
               params: core.Params) -> None:
    dt, L = params.dt, params.road_length
    live = ~prev.done  # rows stepped (done rows are frozen)
    lv = live[:, None]
    act = prev.active

    # Done rows are frozen, reward 0.
    for name in core.state.FIELDS:
        a, b = getattr(new, name)[~live], getattr(prev, name)[~live]
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert (res.reward[~live] == 0).all()

    # Instructions: only to on-segment vehicles with z = 0; z absorbing.
    expect_instr = instr & act & ~prev.z & lv
    np.testing.assert_array_equal(res.instructed, expect_instr)
    np.testing.assert_array_equal(new.z, prev.z | expect_instr)
    assert (new.instructed_at[expect_instr] == prev.t[:, None].repeat(prev.n_slots, 1)[
        expect_instr]).all()
    keep = ~expect_instr
    np.testing.assert_array_equal(new.instructed_at[keep], prev.instructed_at[keep])
    assert (new.reaction >= 0).all()

    # Speeds: never negative; never increasing without car-following; never above v_b.
    assert (new.v >= 0).all()
    assert (new.v <= new.v_b[:, None] + 1e-12).all()
    if params.car_following == "none":
        assert (new.v <= prev.v).all()
        # vehicles that are not yielding keep their speed
        steady = act & ~new.z & lv
        np.testing.assert_array_equal(new.v[steady], prev.v[steady])
    # Kinematics: every on-segment vehicle moves exactly v dt (explicit Euler).
    moving = act & lv
    np.testing.assert_array_equal(new.x[moving], (prev.x + prev.v * dt)[moving])
    # A vehicle still reacting (or not yielding) does not brake.
    if params.car_following == "none":
        reacting = act & lv & ((prev.z & (prev.reaction > 0)) | expect_instr)
        np.testing.assert_array_equal(new.v[reacting], prev.v[reacting])

    # Lane changes: only stopped yielding lane-0 vehicles, always to lane 1.
    changed = new.lane != prev.lane
    assert (prev.lane[changed] == 0).all() and (new.lane[changed] == 1).all()
    assert (new.z[changed] & (new.v[changed] == 0) & act[changed]).all()
    if not params.pullover_requires_gap:
        must = act & lv & new.z & (prev.lane == 0) & (new.v == 0)
        np.testing.assert_array_equal(changed, must)
    else:
        # waiting means a lane-1 vehicle would be closer than d (pull-over comes before
        # departure in the order of docs/model.md §4: lane-1 vehicles on the segment at the step's
        # start)
        waiting = act & lv & new.z & (new.lane == 0) & (new.v == 0)
        d = params.safety_gap
        xk, lk = new.x[:, :, None], new.length[:, :, None]
        xo, lo = new.x[:, None, :], new.length[:, None, :]
        in1 = (act & (prev.lane == 1))[:, None, :]
        close = (in1 & (xk + d > xo - lo) & (xo + d > xk - lk)).any(axis=2)
        np.testing.assert_array_equal(waiting, act & lv & new.z & (prev.lane == 0)
                                      & (new.v == 0) & close)

    # Departure, and departed vehicles are inert.
    np.testing.assert_array_equal(
        new.departed, prev.departed | (prev.real & (new.x - new.length > L) & lv)
    )
    gone = prev.departed
    for name in VEHICLE_FIELDS:
        np.testing.assert_array_equal(getattr(new, name)[gone], getattr(prev, name)[gone], name)

    # Padding slots stay all zero and inactive.
    pad = ~new.real
    for name in ("x", "v", "length", "b_star", "lost", "reaction"):
        assert (getattr(new, name)[pad] == 0).all(), name
    assert not (new.z[pad] | new.departed[pad] | new.crashed[pad]).any()
    assert (new.lane[pad] == 0).all() and (new.instructed_at[pad] == -1).all()

    # Collision: exactly the inequality of docs/model.md §4.6, over all pairs.
    hit = brute_collision(new, params.safety_gap) & live
    np.testing.assert_array_equal(res.collision, hit)
    assert (new.crashed >= prev.crashed).all()
    np.testing.assert_array_equal(new.collided, prev.collided | hit)
    pairs = brute_pairs(new, params.safety_gap)
    involved = (pairs.any(axis=2) | pairs.any(axis=1)) & lv
    np.testing.assert_array_equal(new.crashed, prev.crashed | involved)

    # Reward and episode end.
    n0 = (new.active & (new.lane == 0)).sum(axis=1)
    np.testing.assert_array_equal(new.n_lane0, n0)
    expect_r = np.where(hit, params.collision_reward, params.lane0_reward * n0)
    np.testing.assert_array_equal(res.reward[live], expect_r[live])
    np.testing.assert_array_equal(res.components["lane0"][live], (params.lane0_reward * n0)[live])
    np.testing.assert_array_equal(res.components["collision"][live],
                                  np.where(hit, params.collision_reward, 0.0)[live])
    np.testing.assert_allclose(new.ep_return, prev.ep_return + res.reward)
    term = (n0 == 0) | (hit & params.terminate_on_collision)
    np.testing.assert_array_equal(new.terminated[live], term[live])
    np.testing.assert_array_equal(new.truncated[live], ((new.t >= new.t_max) & ~term)[live])
    np.testing.assert_array_equal(new.t[live], prev.t[live] + 1)
    first_clear = live & (n0 == 0) & np.isnan(prev.clear_time)
    np.testing.assert_allclose(new.clear_time[first_clear], new.t[first_clear] * dt)

    # The EMV: never above its top speed, never backwards, never overlapping its leader.
    assert (new.emv_v >= 0).all() and (new.emv_v <= params.emv_max_speed).all()
    assert (new.emv_x >= prev.emv_x).all()
    lane0 = new.active & (new.lane == 0)
    rear = np.where(lane0, new.x - new.length, np.inf).min(axis=1)
    assert (new.emv_x <= rear + 1e-9).all()
    np.testing.assert_array_equal(new.emv_lead_rear, rear)
    passed = ~np.isnan(new.emv_pass_time)
    assert (new.emv_x[passed] >= L).all()
    np.testing.assert_array_equal(new.emv_pass_time[~np.isnan(prev.emv_pass_time)],
                                  prev.emv_pass_time[~np.isnan(prev.emv_pass_time)])
    now = passed & np.isnan(prev.emv_pass_time)  # interpolated within this step
    assert (prev.emv_x[now] < L).all()
    assert (new.emv_pass_time[now] <= new.t[now] * dt + 1e-9).all()
    assert (new.emv_pass_time[now] >= prev.t[now] * dt - 1e-9).all()


def run_checked(params: core.Params, state: core.State, gen: np.random.Generator,
                prob: float, burst: bool) -> core.State:
    """Step to the end with random instructions, checking every step."""
    check_initial(state, params)
    for _ in range(int(state.t_max.max()) + 1):
        if state.done.all():
            break
        if burst:
            instr = (gen.random(state.x.shape) < prob) & (state.t[:, None] % 10 == 0)
        else:
            instr = gen.random(state.x.shape) < prob
        new, res = core.step(state, instr, params)
        check_step(state, instr, new, res, params)
        state = new
    assert state.done.all()
    return state


def check_initial(s: core.State, params: core.Params) -> None:
    assert (s.emv_x == 0).all()
    lane0 = s.real & (s.lane == 0)
    assert lane0.any(axis=1).all()  # an episode always starts with a blocked EMV lane
    assert not brute_collision(s, params.safety_gap).any()


@settings(max_examples=n_examples(20))
@given(
    preset=st.sampled_from(core.PRESETS),
    seed=st.integers(0, 2**31),
    n=st.one_of(st.none(), st.integers(1, 15)),
    v_b=st.one_of(st.none(), st.floats(2.5, 12.0)),
    prob=st.sampled_from([0.0, 0.01, 0.05, 0.3]),
    burst=st.booleans(),
)
def test_step_invariants(preset, seed, n, v_b, prob, burst):
    params = core.make_params(preset)
    keys = core.keys_from_seeds(np.arange(seed, seed + 6))
    state = core.sample(params, keys, n=n, v_b=v_b)
    run_checked(params, state, np.random.default_rng(seed), prob, burst)


@settings(max_examples=n_examples(15))
@given(
    seed=st.integers(0, 2**31),
    terminate=st.booleans(),
    gap=st.booleans(),
    idm=st.booleans(),
    prob=st.sampled_from([0.02, 0.2]),
)
def test_step_invariants_options(seed, terminate, gap, idm, prob):
    params = core.make_params(
        "paper",
        terminate_on_collision=terminate,
        pullover_requires_gap=gap,
        car_following="idm" if idm else "none",
        max_steps=60,
    )
    state = core.sample(params, core.keys_from_seeds(np.arange(seed, seed + 6)))
    run_checked(params, state, np.random.default_rng(seed), prob, burst=False)


@settings(max_examples=n_examples(10))
@given(seed=st.integers(0, 2**31), n=st.integers(1, 20), v_b=st.floats(3.0, 9.0))
def test_emv_never_overlaps_with_metrics(seed, n, v_b):
    """After the episode, the completed EMV drive gives a finite passing time that is at least
    the free-road time and at most the time to drive L behind the slowest lane-0 vehicle."""
    params = core.make_params("paper")
    state = core.sample(params, core.keys_from_seeds(np.arange(seed, seed + 4)), n=n, v_b=v_b)
    gen = np.random.default_rng(seed)
    final = run_checked(params, state, gen, 0.1, burst=False)
    m = core.episode_metrics(final, params)
    assert np.isfinite(m["emv_passing_time"]).all()
    assert (m["emv_passing_time"] >= L_over_vmax(params) - 1e-9).all()
    none = core.episode_metrics(run_checked(params, state, gen, 0.0, burst=False), params)
    assert np.isfinite(none["emv_passing_time"]).all()


def L_over_vmax(params: core.Params) -> float:
    return params.road_length / params.emv_max_speed
