"""Run a policy on a batch of episodes of the core, optionally recording the trajectories."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dqjl_marl.core.dynamics import step
from dqjl_marl.core.metrics import episode_metrics
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.policies.rules import Policy


@dataclass
class Trajectory:
    """Per-step arrays ``(T + 1, B, K)`` (vehicles) and ``(T + 1, B)`` (EMV), step 0 first.

    ``instructed[t]`` marks the instructions given in step ``t`` (so row ``T`` is all False).
    Rows of an episode that ended before ``T`` repeat its final state.
    """

    dt: float
    x: list[np.ndarray] = field(default_factory=list)
    lane: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)
    z: list[np.ndarray] = field(default_factory=list)
    active: list[np.ndarray] = field(default_factory=list)
    instructed: list[np.ndarray] = field(default_factory=list)
    emv_x: list[np.ndarray] = field(default_factory=list)
    done: list[np.ndarray] = field(default_factory=list)

    def record(self, s: State) -> None:
        self.x.append(s.x)
        self.lane.append(s.lane)
        self.v.append(s.v)
        self.z.append(s.z)
        self.active.append(s.real & ~s.departed)
        self.emv_x.append(s.emv_x)
        self.done.append(s.terminated | s.truncated)

    def arrays(self) -> dict[str, np.ndarray]:
        """Everything stacked along a leading time axis."""
        inst = [*self.instructed, np.zeros_like(self.x[0], dtype=bool)]
        return {
            "x": np.stack(self.x),
            "lane": np.stack(self.lane),
            "v": np.stack(self.v),
            "z": np.stack(self.z),
            "active": np.stack(self.active),
            "instructed": np.stack(inst[: len(self.x)]),
            "emv_x": np.stack(self.emv_x),
            "done": np.stack(self.done),
            "time": np.arange(len(self.x)) * self.dt,
        }


def rollout(
    params: Params,
    policy: Policy,
    state: State,
    seed: int | None = None,
    record: bool = False,
    complete_emv: bool = True,
) -> tuple[State, dict[str, np.ndarray], Trajectory | None]:
    """Run ``policy`` on every episode of ``state`` until all have ended.

    Returns the final state, the docs/model.md §7 metrics ``(B,)`` and, with ``record``, the
    trajectory.
    """
    policy.reset(state, params, seed=seed)
    traj = Trajectory(params.dt) if record else None
    if traj is not None:
        traj.record(state)
    limit = int(state.t_max.max()) + 1
    for _ in range(limit):
        if (state.terminated | state.truncated).all():
            break
        instr = policy(state, params)
        state, res = step(state, instr, params)
        if traj is not None:
            traj.instructed.append(res.instructed)
            traj.record(state)
    return state, episode_metrics(state, params, complete_emv=complete_emv), traj
