"""The demonstrators of the learning recipes (``demo_policy``): ``safe_sequential`` as a pure
function, and the Monte Carlo planner as a teacher (:data:`PLANNER_TEACHER`, updated by a
recipe's ``teacher`` options); and the planner's pipelined pull-over as a scalar action (the
``candidates`` exploration set). Split from :mod:`dqjl_marl.train.dqfd`, which re-exports every
name."""

from __future__ import annotations

from typing import Any

import numpy as np

from dqjl_marl import core
from dqjl_marl.config import ConfigError
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.policies.rules import to_central_action
from dqjl_marl.policies.safe_sequential import safe_instructions


def demonstrator_actions(state: State, params: Params) -> np.ndarray:
    """``(B,)`` centralized actions of ``safe_sequential`` (it instructs at most one vehicle
    per step, so the conversion is exact)."""
    return to_central_action(state, safe_instructions(state, params))


PLANNER_TEACHER = {"candidates": ("none", "safe", "next"), "belief": "reported",
                   "deadlock_cost": 2000.0}
"""The planner as a demonstrator (``demo_policy: planner``): the candidates that instruct at
most one vehicle per step, so that its choice is exactly one scalar action (``next_block``
instructs several), the belief a connected vehicle can report, and a blocked EMV charged like a
collision (only under ``pullover_requires_gap``: on ``realistic`` the return alone rewards
pull-overs that block the EMV for good; docs/results_learning.md)."""


def _teacher_options() -> tuple[str, ...]:
    """The planner options a recipe's ``teacher`` may set (every constructor argument but
    ``seed``: the rollouts draw from the run's ``teacher`` stream)."""
    import inspect

    from dqjl_marl.policies.planner import Planner

    return tuple(n for n in inspect.signature(Planner).parameters if n != "seed")


def check_teacher(value: Any, demo_policy: str) -> None:
    """``teacher``: planner options on top of :data:`PLANNER_TEACHER` (``demo_policy: planner``
    only; ``{}`` otherwise). Every value is checked by building the planner once."""
    valid = _teacher_options()
    if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
        raise ConfigError(f"config key 'teacher' = {value!r} is invalid; valid: a mapping of "
                          f"planner options ({', '.join(valid)}), e.g. {{collision_cost: 10000}}, "
                          "or {}")
    if value and demo_policy != "planner":
        raise ConfigError(f"config key 'teacher' = {value!r} is invalid with demo_policy "
                          f"{demo_policy!r}; valid: {{}} (the options are the planner's)")
    bad = [k for k in value if k not in valid]
    if bad:
        raise ConfigError(f"config key 'teacher' has unknown planner option {bad[0]!r}; valid: "
                          f"{', '.join(valid)}")
    if value:
        from dqjl_marl.policies.planner import Planner

        try:
            Planner(**{**PLANNER_TEACHER, **value})
        except (TypeError, ValueError) as err:
            raise ConfigError(f"config key 'teacher' = {value!r} is invalid: {err}") from None


def make_teacher(name: str, rng: np.random.Generator, options: dict[str, Any] | None = None):
    """``(state, params) -> (B,)`` demonstrator actions of ``demo_policy`` ``name``.

    ``safe_sequential`` (and ``none``, whose labels are never used) is the pure function
    :func:`demonstrator_actions`; ``planner`` is the Monte Carlo planner with
    :data:`PLANNER_TEACHER` updated by ``options`` (the recipe's ``teacher``), drawing its
    rollouts from ``rng`` (the run's ``teacher`` stream, saved in checkpoints, so that a
    resumed run makes the same decisions).
    """
    if name != "planner":
        return demonstrator_actions
    from dqjl_marl.policies.planner import Planner

    planner = Planner(**{**PLANNER_TEACHER, **(options or {})})
    planner.rng = rng

    def planner_actions(state: State, params: Params) -> np.ndarray:
        return to_central_action(state, planner(state, params))

    return planner_actions


def next_lane0_actions(state: State) -> np.ndarray:
    """``(B,)`` the rearmost instructable lane-0 vehicle, or ``K`` (nobody) if there is none."""
    can = core.observation.instructable(state) & (state.lane == 0)
    score = np.where(can, state.x, np.inf)
    return np.where(can.any(axis=1), score.argmin(axis=1), state.n_slots)
