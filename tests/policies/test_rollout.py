"""``rollout``: runs every episode to its end; its metrics and trajectory match a hand loop."""

from __future__ import annotations

import numpy as np
import pytest

from dqjl_marl import core
from dqjl_marl.policies import make_policy, rollout


@pytest.mark.parametrize("preset", ["paper", "realistic"])
@pytest.mark.parametrize("name", ["none", "all_now", "siren", "random"])
def test_rollout_matches_hand_loop(preset, name):
    params = core.make_params(preset)
    s0 = core.sample(params, core.keys_from_seeds(np.arange(12)))
    final, metrics, traj = rollout(params, make_policy(name), s0, seed=1)
    assert traj is None and final.done.all()

    pol = make_policy(name)
    pol.reset(s0, params, seed=1)
    s = s0
    while not s.done.all():
        s, _ = core.step(s, pol(s, params), params)
    for f in core.state.FIELDS:
        np.testing.assert_array_equal(getattr(final, f), getattr(s, f), err_msg=f)
    hand = core.episode_metrics(s, params)
    assert tuple(metrics) == core.METRICS
    for k in core.METRICS:
        np.testing.assert_array_equal(metrics[k], hand[k], err_msg=k)


def test_rollout_record(paper):
    s0 = core.sample(paper, core.keys_from_seeds(np.arange(4)), n=10, v_b=5.0)
    final, m, traj = rollout(paper, make_policy("siren"), s0, record=True)
    arr = traj.arrays()
    T = int(final.t.max())
    for k in ("x", "lane", "v", "z", "active", "instructed"):
        assert arr[k].shape == (T + 1, 4, paper.K), k
    assert arr["emv_x"].shape == (T + 1, 4) and arr["done"].shape == (T + 1, 4)
    np.testing.assert_allclose(arr["time"], np.arange(T + 1) * paper.dt)
    np.testing.assert_array_equal(arr["x"][0], s0.x)
    np.testing.assert_array_equal(arr["x"][-1], final.x)
    assert not arr["instructed"][-1].any()
    # instructed[t] marks the step of each vehicle's instruction
    t_idx, b_idx, k_idx = np.nonzero(arr["instructed"])
    np.testing.assert_array_equal(final.instructed_at[b_idx, k_idx], t_idx)
    assert arr["instructed"].sum() == m["n_instructed"].sum()
    # finished rows repeat their final state
    for b in range(4):
        end = int(final.t[b])
        assert (arr["x"][end:, b] == final.x[b]).all() and arr["done"][end:, b].all()
        assert not arr["done"][:end, b].any()


def test_rollout_complete_emv_flag(paper):
    s0 = core.sample(paper, core.keys_from_seeds(np.arange(6)), n=12, v_b=5.0)
    _, m, _ = rollout(paper, make_policy("none"), s0, complete_emv=False)
    _, m2, _ = rollout(paper, make_policy("none"), s0)
    assert np.isfinite(m2["emv_passing_time"]).all()
    assert np.isnan(m["emv_passing_time"]).any()
