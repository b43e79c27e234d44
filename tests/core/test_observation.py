"""Observation builders and masks (docs/model.md §6): shapes, feature order, padding, a hand
example."""

from __future__ import annotations

import numpy as np

from dqjl_marl import core
from dqjl_marl.core import observation as obs


def test_central_and_masks(paper, helpers):
    s = core.exact(paper, helpers.scenario([150.0, 40.0, 60.0], [0, 0, 1], v_b=5.0,
                                           length=[5.0, 4.0, 4.5], b_star=[2.0, 3.0, 4.0]))
    c = obs.central(s)
    assert c.shape == (1, 20, obs.CENTRAL_DIM) and c.dtype == np.float32
    np.testing.assert_allclose(c[0, 1], [40.0, 0, 5.0, 0, 3.0, 4.0])
    np.testing.assert_allclose(c[0, 2], [60.0, 1, 5.0, 0, 4.0, 4.5])
    assert (c[0, 3:] == 0).all()
    m = obs.action_mask(s)
    assert m.shape == (1, 21) and m[0, :3].all() and not m[0, 3:20].any() and m[0, 20]
    y = obs.yield_mask(s)
    assert y.shape == (1, 20, 2) and y[0, :, 0].all() and (y[0, :, 1] == m[0, :20]).all()
    # after instructing slot 1 and the departure of slot 0
    for _ in range(6):
        s, _ = core.step(s, core.central_instructions(s, np.array([1])), paper)
    assert s.departed[0, 0] and s.z[0, 1]
    c = obs.central(s)
    assert (c[0, 0] == 0).all() and c[0, 1, 3] == 1.0
    m = obs.action_mask(s)
    assert not m[0, 0] and not m[0, 1] and m[0, 2] and m[0, 20]
    g = obs.global_(s)
    assert g.shape == (1, 20, obs.global_dim(20))
    np.testing.assert_array_equal(g[0, 5, :120], c[0].reshape(-1))
    np.testing.assert_array_equal(g[0, :, 120:], np.eye(20, dtype=np.float32))


def test_local_hand_example(paper, helpers):
    # lane 0: 100 (slot 0), 50 (slot 1); lane 1: 80 (slot 2); lengths 5
    s = core.exact(paper, helpers.scenario([100.0, 50.0, 80.0], [0, 0, 1], v_b=5.0))
    lo = obs.local(s, paper)
    assert lo.shape == (1, 20, obs.LOCAL_DIM) and lo.dtype == np.float32
    f = {name: i for i, name in enumerate(obs.LOCAL_FEATURES)}
    row = lo[0, 1]  # the vehicle at 50 in lane 0
    assert row[f["lead0_gap"]] == 100 - 5 - 50
    assert row[f["follow0_gap"]] == paper.road_length  # nobody behind
    assert row[f["lead1_gap"]] == 80 - 5 - 50
    assert row[f["follow1_gap"]] == paper.road_length
    assert row[f["emv_gap"]] == 45.0 and row[f["emv_v"]] == 5.0
    row = lo[0, 0]  # the front vehicle at 100
    assert row[f["follow0_gap"]] == 100 - 5 - 50
    assert row[f["follow1_gap"]] == 100 - 5 - 80
    assert row[f["lead0_gap"]] == paper.road_length
    assert (lo[0, 3:] == 0).all()
