"""The demonstrators of the learning recipes (``demo_policy``): ``safe_sequential`` as a pure
function, and the Monte Carlo planner as a teacher (:data:`PLANNER_TEACHER`, updated by a
recipe's ``teacher`` options); the planner's pipelined pull-over as a scalar action; and the
exploration sets built from them (``explore``: :func:`exploratory_actions`). Split from
:mod:`dqjl_marl.train.dqfd`, which re-exports every name."""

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


def make_teacher(name: str, rng: np.random.Generator, options: dict[str, Any] | None = None,
                 record: bool = False):
    """``(state, params) -> (B,)`` demonstrator actions of ``demo_policy`` ``name``.

    ``safe_sequential`` (and ``none``, whose labels are never used) is the pure function
    :func:`demonstrator_actions`; ``planner`` is a :class:`PlannerTeacher`: the Monte Carlo
    planner with :data:`PLANNER_TEACHER` updated by ``options`` (the recipe's ``teacher``),
    drawing its rollouts from ``rng`` (the run's ``teacher`` stream, saved in checkpoints, so
    that a resumed run makes the same decisions); ``record``: its :attr:`PlannerTeacher.counts`
    after each call.
    """
    if name != "planner":
        return demonstrator_actions
    return PlannerTeacher(rng, options, record)


class PlannerTeacher:
    """The planner as a demonstrator: ``(state, params) -> (B,)`` scalar actions.

    With ``record=True`` each call also leaves :attr:`counts`: ``(n, k)``, both ``(B, K + 1)``,
    the rollouts the planner ran from each row after each action and how many of them ended in
    a collision (zeros where it ran none: rows with one distinct candidate, or actions it did
    not consider). They are the labels of the recipe's risk head (``risk_head``).
    """

    def __init__(self, rng: np.random.Generator, options: dict[str, Any] | None = None,
                 record: bool = False) -> None:
        from dqjl_marl.policies.planner import Planner

        self.planner = Planner(**{**PLANNER_TEACHER, **(options or {})})
        self.planner.rng = rng
        self.record = record
        self.counts: tuple[np.ndarray, np.ndarray] | None = None

    def __call__(self, state: State, params: Params) -> np.ndarray:
        self.planner.hit_log = [] if self.record else None
        instr = self.planner(state, params)
        if self.record:
            self.counts = rollout_counts(state, self.planner.hit_log)
        return to_central_action(state, instr)

    def verify(self, state: State, params: Params, actions: np.ndarray, samples: int) -> None:
        """Add ``samples`` rollouts to :attr:`counts` (of the last call, on the same ``state``)
        for every live row's scalar action in ``actions`` ``(J, B)`` that is not nobody and has
        fewer than ``samples`` rollouts there yet (the recipe's ``risk_verify``: the student's
        own greedy actions, which the teacher's first stage rolls out 8 times or not at all)."""
        n, k = self.counts
        K = state.n_slots
        pairs = {(b, int(a)) for row in np.atleast_2d(actions) for b, a in enumerate(row)
                 if a != K and not state.done[b] and n[b, a] < samples}
        if not pairs:
            return
        rows, acts = (np.array(v, dtype=np.int64) for v in zip(*sorted(pairs), strict=True))
        instr = np.zeros((rows.size, K), dtype=bool)
        instr[np.arange(rows.size), acts] = True
        hits = self.planner.collision_hits(state, params, rows, instr, samples)
        np.add.at(n, (rows, acts), samples)
        np.add.at(k, (rows, acts), hits.sum(axis=1))


def rollout_counts(state: State, hit_log: list) -> tuple[np.ndarray, np.ndarray]:
    """``(n, k)`` ``(B, K + 1)`` rollouts and collisions per row and scalar action from a
    planner's :attr:`~dqjl_marl.policies.planner.Planner.hit_log` (a candidate's instruction
    set is one scalar action here: the teacher's candidates instruct at most one vehicle)."""
    B, K = state.batch_size, state.n_slots
    n = np.zeros((B, K + 1))
    k = np.zeros((B, K + 1))
    for rows, cands, hits in hit_log:
        for c in range(cands.shape[0]):
            full = np.zeros((B, K), dtype=bool)
            full[rows] = cands[c]
            a = to_central_action(state, full)[rows]
            np.add.at(n, (rows, a), hits.shape[2])
            np.add.at(k, (rows, a), hits[:, c].sum(axis=1))
    return n, k


def next_lane0_actions(state: State) -> np.ndarray:
    """``(B,)`` the rearmost instructable lane-0 vehicle, or ``K`` (nobody) if there is none."""
    can = core.observation.instructable(state) & (state.lane == 0)
    score = np.where(can, state.x, np.inf)
    return np.where(can.any(axis=1), score.argmin(axis=1), state.n_slots)


EXPLORE_SETS = ("valid", "shield", "candidates")


def exploratory_actions(
    kind: str, state: State, params: Params, mask: np.ndarray, rng: np.random.Generator,
    demo: np.ndarray | None = None,
) -> np.ndarray:
    """``(B,)`` exploratory actions drawn uniformly from the set ``kind``:

    - ``valid``: every valid action (the plain validity mask);
    - ``shield``: what the rule shield passes: nobody, or the ``safe_sequential`` action;
    - ``candidates``: nobody, the ``safe_sequential`` action or the rearmost uninstructed lane-0
      vehicle (duplicates collapse: the draw is uniform over the distinct ones).

    Every returned action is valid (``mask`` true): the shield set is a subset of the valid
    actions by construction, and ``K`` (nobody) is always valid. ``demo``: the
    ``safe_sequential`` actions of ``state`` when the caller has them already.
    """
    # here, not at the top: this module stays free of torch, which central_dqn imports
    from dqjl_marl.train.central_dqn import random_valid_actions

    K = state.n_slots
    if kind == "valid":
        return random_valid_actions(rng, mask)
    if demo is None:
        demo = demonstrator_actions(state, params)
    cands = [np.full(state.batch_size, K), demo]
    if kind == "candidates":
        cands.append(next_lane0_actions(state))
    elif kind != "shield":
        raise ValueError(f"explore {kind!r} is invalid; valid: {', '.join(EXPLORE_SETS)}")
    c = np.stack(cands, axis=1)  # (B, C)
    distinct = np.ones(c.shape, dtype=bool)
    for j in range(1, c.shape[1]):
        distinct[:, j] = (c[:, j : j + 1] != c[:, :j]).all(axis=1)
    pick = random_valid_actions(rng, distinct)
    return c[np.arange(len(c)), pick]
