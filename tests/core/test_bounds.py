"""The one-vehicle bound of the EMV passing time (docs/model.md §7, ``core.bounds``)."""

from __future__ import annotations

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.core.bounds import NEVER, rearmost_lane0_only
from dqjl_marl.policies import make_policy, rollout


def test_rearmost_lane0_only_keeps_that_vehicle(paper, helpers):
    s = core.exact(paper, helpers.scenario([60.0, 20.0, 30.0, 90.0], [0, 1, 0, 1]))
    one = rearmost_lane0_only(s, paper)
    assert one.real.sum() == 1
    (k,) = np.nonzero(one.real[0])
    assert s.x[0, k] == 30.0 and s.lane[0, k] == 0
    assert np.array_equal(one.x, s.x) and np.array_equal(one.lane, s.lane)
    assert one.order[0, 0] == k  # the neighbour lookup sees the one vehicle only, first
    # a row without a lane-0 vehicle keeps none (and its EMV drives the free road)
    s1 = core.exact(paper, helpers.scenario([60.0], [1]))
    assert not rearmost_lane0_only(s1, paper).real.any()
    b, _ = core.one_vehicle_passing_time(s1, paper, samples=2)
    assert b[0] == pytest.approx(core.free_road_passing_time(paper, 5.0)[0], abs=1e-9)


def test_never_is_the_uninstructed_drive(realistic, helpers):
    """With only "never" the bound is the deterministic passing time of the reduced scenario
    when nobody is instructed (the EMV behind the vehicle at v_b to the end of the segment)."""
    s = core.exact(realistic, helpers.scenario([40.0, 55.0, 20.0], [0, 0, 1], v_b=6.0))
    b, best = core.one_vehicle_passing_time(s, realistic, samples=3, steps=(NEVER,))
    _, m, _ = rollout(realistic, make_policy("none"), rearmost_lane0_only(s, realistic))
    assert best[0] == NEVER and b[0] == pytest.approx(m["emv_passing_time"][0], abs=1e-12)
    # the EMV catches up with the vehicle and follows it at v_b: slower than the free road by
    # seconds, faster than covering all of L at v_b
    assert core.free_road_passing_time(realistic, 6.0)[0] + 4.0 < b[0] < realistic.road_length / 6.0


@pytest.mark.parametrize("preset", ["paper", "realistic"])
def test_bound_between_free_road_and_never(preset):
    params = core.load_preset(preset)
    v_b = np.array([2, 3, 5, 6, 8, 9.0])
    s = core.sample(params, core.keys_from_seeds(range(6)), n=12, v_b=v_b)
    b, best = core.one_vehicle_passing_time(s, params, samples=4)
    never, _ = core.one_vehicle_passing_time(s, params, samples=4, steps=(NEVER,))
    assert np.all(b >= core.free_road_passing_time(params, s.v_b) - 1e-9)
    assert np.all(b <= never + 1e-12) and set(best.tolist()) <= set(core.bounds.BOUND_STEPS)
    # the same seed gives the same bound; the minimum over fewer steps is never lower
    again, _ = core.one_vehicle_passing_time(s, params, samples=4)
    assert np.array_equal(b, again)
    first, _ = core.one_vehicle_passing_time(s, params, samples=4, steps=(0,))
    assert np.all(first >= b - 1e-12)
    # processed in chunks of scenarios, the same draws and the same result
    small, _ = core.one_vehicle_passing_time(s, params, samples=4, chunk=4)
    assert np.array_equal(small, b)


@pytest.mark.parametrize(("preset", "policy"), [("paper", "all_now"), ("paper", "siren"),
                                                ("realistic", "siren"),
                                                ("realistic", "safe_sequential")])
def test_no_policy_beats_the_bound_on_average(preset, policy):
    """The physical claim: a policy's EMV, over many draws of the random reactions and braking
    of the same scenarios, is on average no faster than the bound (all_now instructs the
    rearmost lane-0 vehicle at step 0, the bound's usual best step, and is the closest). Not
    realistic's all_now: it passes in a few of the draws only, and over 400 draws per scenario
    its passing episodes sit within 0.1 s of the bound either way (the noise of 48 draws, and
    of which draws pass, is larger than the margin)."""
    params = core.load_preset(preset)
    B, M = 4, 48
    s = core.sample(params, core.keys_from_seeds(range(B)), n=8, v_b=np.array([3, 5, 7, 8.0]))
    b, _ = core.one_vehicle_passing_time(s, params, samples=32, seed=1)
    rep = core.take(s, np.repeat(np.arange(B), M))
    rep = rep.replace(key=core.keys_from_generator(np.random.default_rng(2), B * M))
    _, m, _ = rollout(params, make_policy(policy), rep)
    e = m["emv_passing_time"].reshape(B, M)
    ok = np.isfinite(e)  # under realistic a blocked EMV never passes: its time is undefined
    rows = np.nonzero(ok.any(axis=1))[0]
    assert rows.size >= 2
    per_scenario = np.array([e[i, ok[i]].mean() for i in rows])
    assert per_scenario.mean() >= b[rows].mean() - 0.05


def test_bad_arguments_are_named(paper, helpers):
    s = core.exact(paper, helpers.scenario([60.0], [0]))
    with pytest.raises(ValueError, match=r"samples = 0 is invalid; valid: >= 1"):
        core.one_vehicle_passing_time(s, paper, samples=0)
    with pytest.raises(ValueError, match=r"steps = \(-2,\) is invalid; valid: a non-empty"):
        core.one_vehicle_passing_time(s, paper, steps=(-2,))
    with pytest.raises(ValueError, match=r"steps = \(\) is invalid"):
        core.one_vehicle_passing_time(s, paper, steps=())
