"""Shared fixtures and helpers of the test suite.

Hypothesis runs with a modest number of examples and no deadline (the core is batched, so a
single example may take a few milliseconds of numpy set-up); ``HYPOTHESIS_PROFILE=thorough``
runs more examples by hand.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

from dqjl_marl import core

# The default profile is derandomized so that CI and every developer run the same examples (a
# property failure is then reproducible, never a flake); `HYPOTHESIS_PROFILE=thorough` explores.
settings.register_profile(
    "default",
    max_examples=25,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.register_profile("thorough", max_examples=300, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture(scope="session")
def paper() -> core.Params:
    return core.make_params("paper")


@pytest.fixture(scope="session")
def realistic() -> core.Params:
    return core.make_params("realistic")


Instructor = Callable[[core.State, int], np.ndarray]


def run_episode(
    state: core.State,
    params: core.Params,
    instruct: Instructor | None = None,
    max_steps: int | None = None,
) -> tuple[list[core.State], list[core.StepResult]]:
    """Step ``state`` until every row is done; ``instruct(state, t)`` gives the (B, K) mask.

    Returns the visited states (initial first) and the step results.
    """
    states, results = [state], []
    limit = int(state.t_max.max()) + 1 if max_steps is None else max_steps
    for t in range(limit):
        if state.done.all():
            break
        instr = core.no_instructions(state) if instruct is None else instruct(state, t)
        state, res = core.step(state, instr, params)
        states.append(state)
        results.append(res)
    return states, results


def random_instructor(seed: int, prob: float) -> Instructor:
    """Instruct each slot with probability ``prob`` per step (padding included, to test that
    instructions to padding, departed and yielding vehicles do nothing)."""
    gen = np.random.default_rng(seed)

    def instruct(state: core.State, t: int) -> np.ndarray:
        return gen.random(state.x.shape) < prob

    return instruct


def scenario(
    x: list[float],
    lane: list[int],
    v_b: float = 5.0,
    length: list[float] | None = None,
    b_star: list[float] | None = None,
) -> dict:
    """An exact scenario mapping with default lengths 5 m and b* 3.5 m/s^2."""
    n = len(x)
    return {
        "x": list(x),
        "lane": list(lane),
        "length": [5.0] * n if length is None else list(length),
        "b_star": [3.5] * n if b_star is None else list(b_star),
        "v_b": v_b,
    }


class Helpers:
    """The helpers above as a fixture (no ``import conftest`` across test folders)."""

    run_episode = staticmethod(run_episode)
    random_instructor = staticmethod(random_instructor)
    scenario = staticmethod(scenario)


@pytest.fixture(scope="session")
def helpers() -> type[Helpers]:
    return Helpers
