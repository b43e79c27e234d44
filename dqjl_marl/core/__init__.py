"""Pure-numpy DQJL simulator, batched over ``(B, K)`` (docs/model.md §1-9).

Never imports torch, gymnasium, pettingzoo, traci or matplotlib.

Typical use::

    from dqjl_marl import core
    params = core.make_params("paper")
    state = core.sample(params, core.keys_from_seeds(range(64)), n=12, v_b=5.0)
    while not state.done.all():
        state, result = core.step(state, core.no_instructions(state), params)
    metrics = core.episode_metrics(state, params)
"""

from __future__ import annotations

from dqjl_marl.core import observation, rng
from dqjl_marl.core.bounds import one_vehicle_passing_time
from dqjl_marl.core.dynamics import (
    StepResult,
    central_instructions,
    limit_yields,
    no_instructions,
    rollout_emv,
    step,
)
from dqjl_marl.core.emv import free_road_passing_time
from dqjl_marl.core.metrics import (
    METRICS,
    MeanCI,
    episode_metrics,
    format_mean_ci,
    mean_ci,
    paired_reduction,
)
from dqjl_marl.core.params import PRESETS, Params, load_params, load_preset, make_params
from dqjl_marl.core.rng import keys_from_generator, keys_from_seeds
from dqjl_marl.core.scenario import (
    ScenarioError,
    exact,
    load_scenario,
    load_scenarios,
    n_from_spacing,
    sample,
    to_exact,
)
from dqjl_marl.core.state import State, concat, replace_rows, take, where

__all__ = [
    "METRICS",
    "PRESETS",
    "MeanCI",
    "Params",
    "ScenarioError",
    "State",
    "StepResult",
    "central_instructions",
    "concat",
    "episode_metrics",
    "exact",
    "format_mean_ci",
    "free_road_passing_time",
    "keys_from_generator",
    "keys_from_seeds",
    "limit_yields",
    "load_params",
    "load_preset",
    "load_scenario",
    "load_scenarios",
    "make_params",
    "mean_ci",
    "n_from_spacing",
    "no_instructions",
    "observation",
    "one_vehicle_passing_time",
    "paired_reduction",
    "replace_rows",
    "rng",
    "rollout_emv",
    "sample",
    "step",
    "take",
    "to_exact",
    "where",
]
