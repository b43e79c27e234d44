"""Reward components (docs/model.md §5) as named arrays, and how the preset combines them.

The paper's reward is not a weighted sum: a step with a collision is worth ``collision_reward``
(-2000) *instead of* the lane-0 term ``lane0_reward * N_0``. Both components are reported in
``info`` so they can be logged separately.
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.params import Params

COMPONENTS = ("lane0", "collision")


def components(params: Params, n_lane0: np.ndarray, collision: np.ndarray) -> dict[str, np.ndarray]:
    """``lane0``: ``lane0_reward * N_0``; ``collision``: ``collision_reward`` where a collision
    happened this step, else 0. Both ``(B,)`` float64."""
    return {
        "lane0": params.lane0_reward * n_lane0.astype(np.float64),
        "collision": np.where(collision, params.collision_reward, 0.0),
    }


def combine(params: Params, comps: dict[str, np.ndarray], collision: np.ndarray) -> np.ndarray:
    """The step reward: the collision penalty where a collision happened, else the lane-0 term."""
    return np.where(collision, comps["collision"], comps["lane0"])
