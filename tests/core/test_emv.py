"""The emergency vehicle (docs/model.md §7): start, top speed, IDM drive, clamping, passing time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dqjl_marl import core


def free_road_passing_time(params: core.Params, v0: float) -> float:
    """Independent scalar re-computation: IDM free road (delta 4), explicit Euler, front from 0
    to L, interpolated linearly within the crossing step."""
    x, v, t = 0.0, min(v0, params.emv_max_speed), 0
    while True:
        acc = params.emv_accel * (1.0 - (v / params.emv_max_speed) ** 4)
        x_new = x + v * params.dt
        v = min(max(v + acc * params.dt, 0.0), params.emv_max_speed)
        if x_new >= params.road_length:
            return (t + (params.road_length - x) / (x_new - x)) * params.dt
        x, t = x_new, t + 1


@pytest.mark.parametrize("v_b", [2.0, 5.0, 9.0, 12.0])
def test_free_road_passing_time(paper, helpers, v_b):
    # one lane-1 vehicle: lane 0 is empty, the episode ends after one step
    s = core.exact(paper, helpers.scenario([60.0], [1], v_b=v_b))
    assert s.emv_v[0] == min(v_b, 10.0)  # starts at v_b, never above its top speed
    s, res = core.step(s, core.no_instructions(s), paper)
    assert s.terminated[0] and res.reward[0] == 0.0 and s.clear_time[0] == pytest.approx(0.2)
    assert np.isnan(s.emv_pass_time[0])
    m = core.episode_metrics(s, paper)
    assert m["emv_passing_time"][0] == pytest.approx(free_road_passing_time(paper, v_b), abs=1e-9)
    assert np.isnan(core.episode_metrics(s, paper, complete_emv=False)["emv_passing_time"][0])
    # a bound: the EMV can't beat L / v_max, nor be slower than L / v_start
    t_pass = m["emv_passing_time"][0]
    assert paper.road_length / 10.0 <= t_pass <= paper.road_length / min(v_b, 10.0)


def test_core_free_road_passing_time_is_the_empty_lane_metric(paper, helpers):
    v_b = np.array([0.5, 2.0, 5.0, 9.0, 10.0, 12.0])
    t = core.free_road_passing_time(paper, v_b)
    assert t.shape == v_b.shape
    for vb, tb in zip(v_b, t, strict=True):
        assert tb == pytest.approx(free_road_passing_time(paper, vb), abs=1e-9)
        s = core.exact(paper, helpers.scenario([60.0], [1], v_b=float(vb)))
        s, _ = core.step(s, core.no_instructions(s), paper)
        assert core.episode_metrics(s, paper)["emv_passing_time"][0] == pytest.approx(tb, abs=1e-9)
    assert t[-2] == t[-1] == pytest.approx(paper.road_length / paper.emv_max_speed)
    assert np.all(np.diff(t[:-1]) < 0)  # faster from a faster start
    assert core.free_road_passing_time(paper, 5.0).shape == (1,)
    with pytest.raises(ValueError, match=r"v_b = \[-1.0\] is invalid; valid: finite"):
        core.free_road_passing_time(paper, [3.0, -1.0])


def test_free_road_in_episode_matches_rollout(paper, helpers):
    """Driving the episode on (freeze_done=False) gives the same passing time as the rollout."""
    s0 = core.exact(paper, helpers.scenario([60.0], [1], v_b=5.0))
    s = s0
    while np.isnan(s.emv_pass_time[0]):
        s, _ = core.step(s, core.no_instructions(s), paper, freeze_done=False)
        assert s.emv_v[0] <= 10.0
    first, _ = core.step(s0, core.no_instructions(s0), paper)
    m = core.episode_metrics(first, paper)
    assert m["emv_passing_time"][0] == pytest.approx(s.emv_pass_time[0], abs=1e-12)
    # interpolated within the step
    t_cross = s.t[0]
    assert (t_cross - 1) * 0.2 < s.emv_pass_time[0] <= t_cross * 0.2


def test_passing_time_interpolation():
    from dqjl_marl.core.emv import passing_time

    params = core.make_params("paper")
    out = passing_time(params, np.array([10, 10, 10]), np.array([149.0, 140.0, 150.5]),
                       np.array([151.0, 149.0, 152.0]), np.full(3, np.nan))
    assert out[0] == pytest.approx((10 + 0.5) * 0.2)
    assert np.isnan(out[1]) and np.isnan(out[2])
    kept = passing_time(params, np.array([3]), np.array([149.0]), np.array([151.0]),
                        np.array([1.23]))
    assert kept[0] == 1.23


def test_emv_stops_behind_a_stopped_vehicle(helpers):
    """A lane-0 vehicle that cannot pull over blocks the EMV: it stops behind it, never
    overlapping, and its passing time stays NaN (the rollout gives up)."""
    params = core.make_params("paper", pullover_requires_gap=True)
    s = core.exact(params, helpers.scenario([40.0, 40.0], [0, 1], v_b=5.0))
    s = s.replace(z=s.real.copy())  # both yielding and reacted: both stop side by side
    for _ in range(400):
        s, _ = core.step(s, core.no_instructions(s), params, freeze_done=False)
        assert s.emv_x[0] <= s.x[0, 0] - s.length[0, 0] + 1e-12
        assert 0 <= s.emv_v[0] <= 10.0
    assert s.lane[0, 0] == 0 and s.v[0, 0] == 0 and s.v[0, 1] == 0
    lead_rear = s.x[0, 0] - s.length[0, 0]
    assert lead_rear - s.emv_x[0] < 5.0 and s.emv_v[0] < 0.1
    m = core.episode_metrics(s, params)
    assert np.isnan(m["emv_passing_time"][0])


def test_emv_follows_and_is_clamped(paper, helpers):
    # a slow lane-0 vehicle just ahead of the EMV; the EMV is faster: it must not overlap
    s = core.exact(paper, helpers.scenario([8.0, 60.0], [0, 1], v_b=5.0))
    v = s.v.copy()
    v[0, 0] = 0.5
    s = s.replace(v=v)
    for _ in range(200):
        prev = s
        s, _ = core.step(s, core.no_instructions(s), paper, freeze_done=False)
        if s.departed[0, 0]:
            break
        rear = s.x[0, 0] - s.length[0, 0]
        assert s.emv_x[0] <= rear
        assert s.emv_x[0] >= prev.emv_x[0]
    assert s.emv_v[0] <= 10.0


def test_emv_does_not_see_lane1(paper, helpers):
    """Lane-1 vehicles never hold the EMV up: with lane 0 empty it drives free."""
    spec = helpers.scenario([10.0, 20.0, 40.0], [1, 1, 1], v_b=5.0)
    s = core.exact(paper, spec)
    assert math.isinf(s.emv_lead_rear[0]) and s.emv_lead_v[0] == 0.0
    s, _ = core.step(s, core.no_instructions(s), paper)
    m = core.episode_metrics(s, paper)
    assert m["emv_passing_time"][0] == pytest.approx(free_road_passing_time(paper, 5.0))


def test_rollout_emv_blocked_completes(paper):
    """Truncated and collided episodes get their EMV drive completed by the dynamics."""
    s = core.sample(paper, core.keys_from_seeds(np.arange(30)), n=14, v_b=4.0)
    s = s.replace(z=s.real & (s.lane == 1))  # lane 1 brakes; lane 0 rolls on: collisions
    while not s.done.all():
        s, _ = core.step(s, core.no_instructions(s), paper)
    m = core.episode_metrics(s, paper)
    assert np.isfinite(m["emv_passing_time"]).all()
    assert (m["emv_passing_time"] >= paper.road_length / 10.0).all()
    out = core.rollout_emv(s, paper)
    for name in core.state.FIELDS:
        if name != "emv_pass_time":
            np.testing.assert_array_equal(getattr(out, name), getattr(s, name), err_msg=name)
