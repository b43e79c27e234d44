"""Rule-based reference policies (docs/model.md §8), batched over the core state.

A policy maps a batched :class:`~dqjl_marl.core.State` to a ``(B, K)`` bool array of yield
instructions for this step. It is written against the core state only, so the Gymnasium and
PettingZoo envs, the evaluation runner and the SUMO harness all use the same code. Policies may
instruct several vehicles in one step (the multi-agent action); the centralized env, whose action
instructs one vehicle at a time, uses :func:`to_central_action`.
"""

from __future__ import annotations

import numpy as np

from dqjl_marl.core.emv import siren_instructions
from dqjl_marl.core.observation import action_mask
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State


class Policy:
    """Base class: ``reset`` at the start of a batch of episodes, then call once per step."""

    name = "policy"

    def reset(self, state: State, params: Params, seed: int | None = None) -> None:
        """Prepare for the episodes of ``state`` (its rows). Stateless policies ignore this."""

    def __call__(self, state: State, params: Params) -> np.ndarray:
        raise NotImplementedError


class NonePolicy(Policy):
    """Never instruct anybody."""

    name = "none"

    def __call__(self, state: State, params: Params) -> np.ndarray:
        return np.zeros(state.x.shape, dtype=bool)


class AllNow(Policy):
    """Instruct every (connected) vehicle at ``t = 0``."""

    name = "all_now"

    def __call__(self, state: State, params: Params) -> np.ndarray:
        can = state.real & state.connected & ~state.departed & ~state.z
        return can & (state.t[:, None] == 0)


class Siren(Policy):
    """The paper's benchmark (docs/model.md §8): a vehicle is instructed at the first step in
    which it is
    ahead of the EMV (front beyond the EMV front), in either lane, with its rear within
    ``params.siren_range`` of the EMV's front. Lane 0 pulls over, lane 1 brakes.
    The rule is :func:`dqjl_marl.core.emv.siren_instructions`, which the dynamics also apply to
    unconnected vehicles (``rho < 1``), so the policy and those vehicles behave alike.

    Args:
        siren_range: overrides ``params.siren_range`` [m] when given.
    """

    name = "siren"

    def __init__(self, siren_range: float | None = None) -> None:
        if siren_range is not None and not siren_range >= 0:
            raise ValueError(f"siren_range = {siren_range!r} is invalid; valid: >= 0 m")
        self.siren_range = siren_range

    def __call__(self, state: State, params: Params) -> np.ndarray:
        return siren_instructions(state, params, self.siren_range)


class RandomPolicy(Policy):
    """Each step, a uniformly random valid centralized action (one vehicle or nobody).

    Args:
        seed: seed of the policy's own Generator (re-seeded by ``reset(seed=...)``).
    """

    name = "random"

    def __init__(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, state: State, params: Params, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def __call__(self, state: State, params: Params) -> np.ndarray:
        mask = action_mask(state)
        # Gumbel-max over the valid actions: uniform among them, vectorised over the batch.
        score = np.where(mask, self.rng.random(mask.shape), -1.0)
        a = score.argmax(axis=1)
        K = state.n_slots
        return (np.arange(K)[None, :] == a[:, None]) & (a[:, None] < K)


def to_central_action(state: State, instructions: np.ndarray) -> np.ndarray:
    """``(B,)`` centralized actions from instruction masks: the most downstream instructed
    vehicle that can still be instructed (on the segment, not yielding, connected), or ``K``
    (nobody)."""
    valid = instructions & action_mask(state)[:, : state.n_slots]
    score = np.where(valid, state.x, -np.inf)
    a = score.argmax(axis=1)
    return np.where(valid.any(axis=1), a, state.n_slots)


REGISTRY: dict[str, type[Policy]] = {
    "none": NonePolicy,
    "all_now": AllNow,
    "siren": Siren,
    "random": RandomPolicy,
}


def register(name: str, cls: type[Policy]) -> None:
    """Add a policy class to the registry (later issues: planner, safe_sequential, ...)."""
    REGISTRY[name] = cls


def make_policy(name: str, **kwargs) -> Policy:
    """A policy by name; an unknown name is a ValueError listing the available ones."""
    try:
        cls = REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown policy {name!r}; available: {', '.join(sorted(REGISTRY))}"
        ) from None
    return cls(**kwargs)
