"""Episode metrics and their aggregation (docs/model.md §7), against hand calculations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dqjl_marl import core


def test_metric_keys_and_shapes(paper):
    s = core.sample(paper, core.keys_from_seeds(np.arange(5)), n=6, v_b=5.0)
    m = core.episode_metrics(s, paper)
    assert tuple(m) == core.METRICS
    assert all(v.shape == (5,) for v in m.values())


def test_metrics_match_a_hand_run_loop(paper, helpers):
    B = 40
    s0 = core.sample(paper, core.keys_from_seeds(np.arange(B)), n=10, v_b=4.0)
    gen = np.random.default_rng(5)
    s = s0
    rewards = np.zeros(B)
    clear = np.full(B, np.nan)
    collided = np.zeros(B, bool)
    instructed = np.zeros(s.x.shape, bool)
    lost = np.zeros(s.x.shape)
    while not s.done.all():
        instr = gen.random(s.x.shape) < 0.03
        prev = s
        s, res = core.step(s, instr, paper)
        rewards += res.reward
        collided |= res.collision
        instructed |= res.instructed
        live = ~prev.done
        lost += np.where(prev.active & live[:, None], prev.v_b[:, None] * 0.2
                         - (s.x - prev.x), 0.0)
        newly = live & (s.n_lane0 == 0) & np.isnan(clear)
        clear[newly] = s.t[newly] * paper.dt
    m = core.episode_metrics(s, paper)
    np.testing.assert_allclose(m["return"], rewards)
    np.testing.assert_array_equal(m["collided"], collided)
    np.testing.assert_array_equal(m["n_instructed"], instructed.sum(axis=1))
    np.testing.assert_allclose(m["clear_time"], clear)
    np.testing.assert_array_equal(m["length"], s.t)
    np.testing.assert_array_equal(m["n_vehicles"], 10)
    np.testing.assert_array_equal(m["spacing"], 15.0)
    np.testing.assert_array_equal(m["v_b"], 4.0)
    np.testing.assert_array_equal(m["terminated"], s.terminated)
    np.testing.assert_array_equal(m["truncated"], s.truncated)
    np.testing.assert_allclose(m["vehicle_delay"], lost.sum(axis=1) / 4.0 / 10, atol=1e-9)
    assert (m["vehicle_delay"][m["n_instructed"] > 0] > 0).any()
    assert np.isfinite(m["emv_passing_time"]).all()


def test_clear_time_nan_if_never(paper, helpers):
    params = core.make_params("paper", max_steps=3)
    s = core.exact(params, helpers.scenario([20.0], [0], v_b=5.0))
    for _ in range(3):
        s, _ = core.step(s, core.no_instructions(s), params)
    m = core.episode_metrics(s, params)
    assert np.isnan(m["clear_time"][0]) and m["truncated"][0] and not m["terminated"][0]
    assert m["return"][0] == -3.0
    assert np.isfinite(m["emv_passing_time"][0])  # its drive is completed after truncation


def test_vehicle_delay_none_is_zero_and_braking_positive(paper, helpers):
    s = core.sample(paper, core.keys_from_seeds(np.arange(50)), n=12, v_b=6.0)
    f = s
    while not f.done.all():
        f, _ = core.step(f, core.no_instructions(f), paper)
    assert (core.episode_metrics(f, paper)["vehicle_delay"] == 0.0).all()
    # one vehicle, braking from the first step (reacted): hand calculation of the lost time
    s = core.exact(paper, helpers.scenario([100.0, 30.0], [0, 0], v_b=5.0))
    z = np.zeros_like(s.z)
    z[0, 1] = True
    s = s.replace(z=z)
    x0 = s.x[0, 1]
    n = 0
    while not s.done[0]:
        s, _ = core.step(s, core.no_instructions(s), paper)
        n += 1
    # vehicle 0 drives at v_b until it departs; vehicle 1 stops and pulls over
    assert s.lane[0, 1] == 1 and s.v[0, 1] == 0
    lost1 = 5.0 * 0.2 * n - (s.x[0, 1] - x0)
    m = core.episode_metrics(s, paper)
    assert m["vehicle_delay"][0] == pytest.approx(lost1 / 5.0 / 2)
    assert m["vehicle_delay"][0] > 0


def test_mean_ci_hand():
    mean, hw, n = core.mean_ci(np.array([1.0, 2.0, 3.0, 4.0, 5.0, np.nan, np.inf]))
    assert n == 5 and mean == 3.0
    assert hw == pytest.approx(2.776 * math.sqrt(2.5) / math.sqrt(5), rel=1e-3)
    m1, h1, n1 = core.mean_ci([7.0])
    assert (m1, n1) == (7.0, 1) and math.isnan(h1)
    m0, h0, n0 = core.mean_ci([np.nan])
    assert n0 == 0 and math.isnan(m0) and math.isnan(h0)
    # large samples: about 1.96 standard errors
    vals = np.random.default_rng(0).normal(10, 2, 10_000)
    mean, hw, _ = core.mean_ci(vals)
    assert hw == pytest.approx(1.96 * vals.std(ddof=1) / 100, rel=1e-3)


@pytest.mark.parametrize("df, q", [(1, 12.706), (2, 4.303), (4, 2.776), (5, 2.5706),
                                   (6, 2.4469), (8, 2.3060), (10, 2.2281), (29, 2.0452),
                                   (100, 1.9840), (10**6, 1.9600)])
def test_t_quantile(df, q):
    from dqjl_marl.core.metrics import _t975

    assert _t975(df) == pytest.approx(q, abs=5e-4)


def test_paired_reduction_hand():
    base = np.array([10.0, 20.0, 30.0, np.nan])
    cand = np.array([8.0, 15.0, 27.0, 5.0])
    red, hw, n = core.paired_reduction(base, cand)
    assert n == 3
    mb, mc = 20.0, 50.0 / 3
    assert red == pytest.approx(100 * (mb - mc) / mb)
    # delta method by hand: Var(mc/mb) ~ (var_c - 2 r cov + r^2 var_b) / (n mb^2), r = mc/mb
    b, c = base[:3], cand[:3]
    var_b = sum((v - mb) ** 2 for v in b) / 2
    var_c = sum((v - mc) ** 2 for v in c) / 2
    cov = sum((u - mb) * (v - mc) for u, v in zip(b, c, strict=True)) / 2
    r = mc / mb
    se = math.sqrt((var_c - 2 * r * cov + r * r * var_b) / (3 * mb * mb))
    assert hw == pytest.approx(100 * 4.303 * se, rel=1e-3)
    # identical systems: 0% with zero width; faster candidate: positive
    red0, hw0, _ = core.paired_reduction(b, b)
    assert red0 == 0.0 and hw0 == pytest.approx(0.0, abs=1e-12)
    assert core.paired_reduction([10.0], [9.0])[0] == pytest.approx(10.0)
    assert math.isnan(core.paired_reduction([10.0], [9.0])[1])
    assert math.isnan(core.paired_reduction([np.nan], [1.0])[0])


def test_metrics_row_plain_values(paper):
    from dqjl_marl.core.metrics import row

    s = core.sample(paper, core.keys_from_seeds([0]), n=4, v_b=5.0)
    m = core.episode_metrics(s, paper, complete_emv=False)
    r = row(m, 0)
    assert set(r) == set(core.METRICS)
    assert all(isinstance(v, int | float | bool) for v in r.values())
