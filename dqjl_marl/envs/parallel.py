"""PettingZoo ParallelEnv ``dqjl_v0``: one agent per vehicle (docs/model.md §3, §6) over the core.

Module-level constructors follow PettingZoo's convention::

    from dqjl_marl.envs import dqjl_v0

    env = dqjl_v0.parallel_env(observation="local")   # ParallelEnv
    aec = dqjl_v0.env()                                # AEC (parallel_to_aec + OrderEnforcing)
    raw = dqjl_v0.raw_env()                            # AEC, no wrapper

See :class:`DQJLParallelEnv` for spaces, rewards, masks and episode end.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv
from pettingzoo.utils import wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from dqjl_marl import core
from dqjl_marl.core.dynamics import collisions
from dqjl_marl.envs.central import (
    RENDER_MODES,
    RoadRendering,
    central_observation_space,
    check_action,
    env_params,
    final_metrics,
    initial_state,
)

OBSERVATIONS = ("local", "global")
REWARDS = ("team", "individual")
INFO_KEYS = (
    "action_mask",
    "invalid_action",
    "instructed",
    "reward_lane0",
    "reward_collision",
    "n_lane0",
    "t",
)
"""Keys of every agent's info dict, at reset and at every step (constant, for TorchRL)."""


class _ResetDict(dict):
    """A dict keyed by the live agents that also answers for the other possible agents.

    ``reset`` returns observations and infos keyed by ``agents`` (PettingZoo's AEC conversion
    insists on exactly those keys), but TorchRL's ``PettingZooWrapper`` reads the reset output
    of *every* possible agent. The entries of padding slots live in ``extra``: ``d[name]`` and
    ``name in d`` see them, iteration, ``keys()`` and ``len`` see the live agents only.
    """

    __slots__ = ("extra",)

    def __missing__(self, key: Any) -> Any:
        return self.extra[key]

    def __contains__(self, key: object) -> bool:
        return dict.__contains__(self, key) or key in self.extra

    def get(self, key: Any, default: Any = None) -> Any:
        return self[key] if key in self else default


class DQJLParallelEnv(RoadRendering, ParallelEnv, EzPickle):
    """The DQJL problem with one decentralized agent per vehicle (PettingZoo Parallel API).

    ## Description

    The road, vehicles, EMV, dynamics and reward are those of the paper's MDP (docs/model.md,
    :class:`dqjl_marl.envs.central.CentralEnv`), but instead of one controller choosing one
    vehicle per step, every vehicle is an agent that decides for itself whether to yield, and
    several vehicles may start yielding in the same step.

    Agents are named ``vehicle_<i>`` for slot ``i`` (slots: lane 0 front to back, then lane 1
    front to back at reset). ``possible_agents`` lists all ``K`` slots; ``agents`` holds the
    connected real vehicles still taking part.

    With a penetration rate ``rho < 1`` only connected vehicles are agents: an unconnected
    vehicle is never in ``agents`` (like a padding slot) and yields by the siren rule
    (:func:`dqjl_marl.core.emv.siren_instructions`), but it is still a vehicle in :meth:`state`
    and in the agents' observations (as a neighbour).

    ## Action Space

    ``Discrete(2)`` per agent: 0 continue, 1 yield (irreversible). All yields of a step are
    applied in one core step; with ``max_yields_per_step`` only the most downstream requests
    are kept (:func:`dqjl_marl.core.limit_yields`). ``info[agent]["action_mask"]`` (int8 0/1,
    length 2: the dtype ``Discrete.sample(mask=...)`` and PettingZoo's test tools require) allows
    1 only while the vehicle is on the segment and not yet yielding; a masked yield is a
    no-op with ``info[agent]["invalid_action"] = True``. Actions of possible agents that are not
    in ``agents`` are ignored (TorchRL sends one for every agent); a live agent without an
    action continues. An unknown agent name, or an action that is not an integer 0/1 (a bool,
    a float, 2), raises ``ValueError``; ``actions`` that are not a mapping (a list) raise
    ``TypeError``.

    ## Observation Space

    ``observation="local"`` (default): ``Box(20,)`` float32 with
    :data:`dqjl_marl.core.observation.LOCAL_FEATURES`: own ``[x, y, v, z, b*, l]``; gap, speed
    difference and ``z`` of the leader and follower in each lane; the EMV's gap and speed.
    ``observation="global"``: ``Box(7K,)``: the flattened ``K x 6`` centralized matrix plus a
    one-hot slot index. The action mask is not part of the observation (it is in ``info``,
    where TorchRL's ``PettingZooWrapper(use_mask=True)`` and PettingZoo's test tools read it).
    :meth:`state` returns the centralized ``(K, 6)`` float32 matrix (not flattened);
    ``state_space`` is its ``Box(K, 6)``. Spaces come from dicts built once, so
    ``observation_space(agent)`` returns the same object each call.

    ## Rewards

    ``reward="team"`` (default): every live agent receives the reward of the step (docs/model.md §5)
    (``-N_0``, or ``-2000`` in a step with a collision). ``reward="individual"``: agent ``i``
    receives ``lane0_reward`` (-1) for each step it ends on the segment in lane 0, or
    ``collision_reward`` (-2000) instead if it is part of a collision in that step; summed over
    agents the lane-0 part equals the team's lane-0 term. ``info[agent]["reward_lane0"]`` and
    ``["reward_collision"]`` are the components of the agent's own reward.

    ## Starting State

    As :class:`~dqjl_marl.envs.central.CentralEnv`: ``reset(seed=...)`` seeds ``np_random`` and
    draws the episode key from it; ``options`` ``{"n", "v_b"}`` / ``{"spacing", "v_b"}`` /
    ``{"scenario": {...}}`` choose the cell or the exact scenario; a misspelt key (``"vb"``)
    raises ``ValueError``, another unknown key is ignored with a ``UserWarning`` (PettingZoo's
    ``parallel_api_test`` and ``api_test`` probe with ``{"options": 1}``).
    The reset observation and info dicts are keyed by ``agents``; looking up a padding slot's
    name in them also works (its zero observation and info), which TorchRL needs.

    ## Episode End

    A vehicle whose rear passes ``L`` terminates: its last observation and reward come once,
    then it leaves ``agents``. When lane 0 clears or a collision ends the episode every
    remaining agent terminates; at ``T_max`` or after ``max_cycles`` steps every remaining agent
    (except one departing in that step) truncates. With ``rho < 1`` the episode can outlive its
    agents (the last connected vehicle departs, or none is connected at reset, when ``reset``
    returns empty dicts): the env then runs it to its end at once with no instructions (the
    unconnected vehicles still follow the siren rule), so that the metrics cover the whole
    episode; the rewards of those steps reach no agent. Then ``agents == []`` and
    :attr:`episode_metrics` holds the docs/model.md §7 metrics (a plain dict as in ``CentralEnv``,
    computed on first access; ``None`` during an episode). They are not put in ``infos``,
    whose keys (:data:`INFO_KEYS`) and shapes never change after the first reset. Every agent's
    info has ``action_mask``, ``invalid_action``, ``instructed`` (a new yield instruction took
    effect this step), ``reward_lane0``, ``reward_collision``, ``n_lane0`` and ``t``.
    :meth:`step` with no live agent (after the end, or before a reset) raises ``RuntimeError``.

    ## Arguments

    - ``preset`` and ``**overrides``: the scenario family, as for ``CentralEnv``.
    - ``observation``: ``"local"`` or ``"global"``.
    - ``reward``: ``"team"`` or ``"individual"``.
    - ``max_yields_per_step``: ``None`` (no limit) or an integer >= 0.
    - ``max_cycles``: ``None`` (only ``T_max``) or a step limit >= 1.
    - ``render_mode``: ``None``, ``"rgb_array"`` or ``"human"``.
    - ``complete_emv``: complete the EMV's drive for ``emv_passing_time`` (default True).
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "dqjl_v0",
        "render_modes": list(RENDER_MODES),
        "render_fps": 5.0,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        preset: str | core.Params = "paper",
        observation: str = "local",
        reward: str = "team",
        max_yields_per_step: int | None = None,
        max_cycles: int | None = None,
        render_mode: str | None = None,
        complete_emv: bool = True,
        **overrides: Any,
    ) -> None:
        EzPickle.__init__(
            self,
            preset=preset,
            observation=observation,
            reward=reward,
            max_yields_per_step=max_yields_per_step,
            max_cycles=max_cycles,
            render_mode=render_mode,
            complete_emv=complete_emv,
            **overrides,
        )
        self.params = params = env_params(
            "DQJLParallelEnv",
            ("preset", "observation", "reward", "max_yields_per_step", "max_cycles",
             "render_mode", "complete_emv"),
            preset, overrides,
        )
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation = {observation!r} is invalid; valid: {OBSERVATIONS}")
        if reward not in REWARDS:
            raise ValueError(f"reward = {reward!r} is invalid; valid: {REWARDS}")
        for name, value, low in (
            ("max_yields_per_step", max_yields_per_step, 0),
            ("max_cycles", max_cycles, 1),
        ):
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low
            ):
                raise ValueError(
                    f"{name} = {value!r} is invalid; valid: None or an integer >= {low}"
                )
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode = {render_mode!r} is invalid; valid: None, {', '.join(RENDER_MODES)}"
            )
        self.observation = observation
        self.reward = reward
        self.max_yields_per_step = max_yields_per_step
        self.max_cycles = max_cycles
        self.render_mode = render_mode
        self.complete_emv = bool(complete_emv)
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / params.dt}

        K = self.K = params.K
        self.possible_agents = [f"vehicle_{i}" for i in range(K)]
        self._slot = {name: i for i, name in enumerate(self.possible_agents)}
        if observation == "local":
            obs_space = spaces.Box(-np.inf, np.inf, (core.observation.LOCAL_DIM,), np.float32)
        else:
            central = central_observation_space(params)
            low = np.concatenate((central.low.reshape(-1), np.zeros(K, np.float32)))
            high = np.concatenate((central.high.reshape(-1), np.ones(K, np.float32)))
            obs_space = spaces.Box(low, high, dtype=np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(2) for a in self.possible_agents}
        self.state_space = central_observation_space(params)

        self.agents: list[str] = []
        self._final: core.State | None = None
        self._metrics: dict[str, Any] | None = None
        self._state: core.State | None = None
        self._live = np.zeros(K, dtype=bool)
        self._can_yield = np.zeros(K, dtype=bool)
        self._viewer = None
        self.np_random: np.random.Generator | None = None
        self.np_random_seed: int | None = None

    # Spaces ---------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    # PettingZoo API -------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None or self.np_random_seed is None:
            from gymnasium.utils import seeding

            self.np_random, self.np_random_seed = seeding.np_random(seed)
        key = core.keys_from_generator(self.np_random, 1)
        state = initial_state(self.params, key, options)
        self._state = state
        self._final = self._metrics = None
        self._live = live = state.real[0] & state.connected[0]
        obs_all = self._observe(state)
        self._can_yield, mask_all = _yield_masks(state, self.K)
        n0 = int(state.n_lane0[0])
        obs, infos = _ResetDict(), _ResetDict()
        obs.extra, infos.extra = {}, {}
        for i, name in enumerate(self.possible_agents):
            o, inf = (obs, infos) if live[i] else (obs.extra, infos.extra)
            o[name] = obs_all[i]
            inf[name] = {
                "action_mask": mask_all[i],
                "invalid_action": False,
                "instructed": False,
                "reward_lane0": 0.0,
                "reward_collision": 0.0,
                "n_lane0": n0,
                "t": 0,
            }
        self.agents = [a for i, a in enumerate(self.possible_agents) if live[i]]
        if not self.agents:  # rho < 1 and no vehicle connected: nobody can act
            self._state = self._final = self._run_out(state)
        if self.render_mode == "human":
            self._show()
        return obs, infos

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        state = self._state
        if state is None:
            raise RuntimeError("step() called before reset(); call reset() first")
        if not self.agents:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        K, slot = self.K, self._slot
        if not isinstance(actions, dict):
            if not isinstance(actions, Mapping):
                raise TypeError(
                    f"actions must be a dict {{agent name: 0 or 1}} (e.g. {{'vehicle_0': 1}}), "
                    f"got {type(actions).__name__}; live agents: {self.agents}"
                )
        yes = []
        for name, action in actions.items():
            i = slot.get(name)
            if i is None:
                raise ValueError(
                    f"unknown agent {name!r}; valid: vehicle_0 .. vehicle_{K - 1} "
                    f"(live now: {self.agents})"
                )
            # a Python int 0 or 1 (not a bool) is what check_action accepts as it is; anything
            # else goes through it (and its error message is only formatted then)
            if not (type(action) is int and (action == 0 or action == 1)):
                action = check_action(action, 2, f"action of {name}")
            if action:
                yes.append(i)
        req = np.zeros(K, dtype=bool)
        if yes:
            req[yes] = True
        live = self._live
        req &= live
        invalid = req & ~self._can_yield
        instr = (req & self._can_yield)[None]
        if self.max_yields_per_step is not None:
            instr = core.limit_yields(state, instr, self.max_yields_per_step)
        new, res = core.step(state, instr, self.params)

        t = int(new.t[0])
        terminated = bool(res.terminated[0])
        truncated = bool(res.truncated[0])
        if not (terminated or truncated) and self.max_cycles is not None and t >= self.max_cycles:
            truncated = True
            new = new.replace(truncated=np.ones(1, dtype=bool))
        self._state = new
        departing = new.departed[0] & live

        obs_all = self._observe(new)
        self._can_yield, mask_all = _yield_masks(new, self.K)
        n0 = int(res.n_lane0[0])  # the step's N_0 (as new.n_lane0, without recomputing it)
        # Output dicts over the agents live at the start of the step (``agents`` is in slot
        # order, as ``idx``); built with C-level loops, this runs every step.
        names = self.agents
        idx = live.nonzero()[0]
        m = len(names)
        obs = dict(zip(names, obs_all[idx], strict=True))
        if self.reward == "team":
            rewards = dict.fromkeys(names, float(res.reward[0]))
            lane0 = [float(res.components["lane0"][0])] * m
            coll = [float(res.components["collision"][0])] * m
        else:
            lane0_a, coll_a, rew_a = self._individual(new, bool(res.collision[0]))
            rewards = dict(zip(names, rew_a[idx].tolist(), strict=True))
            lane0, coll = lane0_a[idx].tolist(), coll_a[idx].tolist()
        any_departing = np.count_nonzero(departing) > 0
        if any_departing:
            dep = departing[idx].tolist()
            terms = {a: terminated or d for a, d in zip(names, dep, strict=True)}
            truncs = {a: truncated and not d for a, d in zip(names, dep, strict=True)}
        else:
            terms = dict.fromkeys(names, terminated)
            truncs = dict.fromkeys(names, truncated)
        infos = {
            a: {
                "action_mask": mk,
                "invalid_action": iv,
                "instructed": it,
                "reward_lane0": l0,
                "reward_collision": co,
                "n_lane0": n0,
                "t": t,
            }
            for a, mk, iv, it, l0, co in zip(
                names,
                mask_all[idx],
                invalid[idx].tolist(),
                res.instructed[0, idx].tolist(),
                lane0,
                coll,
                strict=True,
            )
        }
        if terminated or truncated:
            self._live = np.zeros(K, dtype=bool)
            self.agents = []
            self._final = new
        elif any_departing:
            self._live = live & ~departing
            self.agents = [a for a, d in zip(names, dep, strict=True) if not d]
            if not self.agents:  # rho < 1: only unconnected vehicles are left
                self._state = self._final = self._run_out(new)
        if self.render_mode == "human":
            self._show()
        return obs, rewards, terms, truncs, infos

    @property
    def episode_metrics(self) -> dict[str, Any] | None:
        """docs/model.md §7 metrics of the episode that just ended (plain dict; ``None`` while
        running).

        Computed on first access after the end (completing the EMV's drive can cost as much as
        dozens of steps), then cached until the next reset.
        """
        if self._metrics is None and self._final is not None:
            self._metrics = final_metrics(self._final, self.params, self.complete_emv)
        return self._metrics

    def state(self) -> np.ndarray:
        """The centralized ``(K, 6)`` float32 matrix ``[x, y, v, z, b*, l]`` (docs/model.md §6)."""
        if self._state is None:
            raise RuntimeError("state() called before reset(); call reset() first")
        return core.observation.central(self._state)[0]

    # Helpers --------------------------------------------------------------------------------
    def _run_out(self, state: core.State) -> core.State:
        """``state`` advanced to its episode's end with no instructions (unconnected vehicles
        still yield by the siren rule): an episode whose agents are all gone (``rho < 1``)."""
        while not state.done[0]:
            if self.max_cycles is not None and int(state.t[0]) >= self.max_cycles:
                return state.replace(truncated=np.ones(1, dtype=bool))
            state, _ = core.step(state, core.no_instructions(state), self.params)
        return state

    def _observe(self, state: core.State) -> np.ndarray:
        if self.observation == "local":
            return core.observation.local(state, self.params)[0]
        return core.observation.global_(state)[0]

    def _individual(self, new: core.State, collision: bool):
        """Per-slot ``(K,)`` lane-0 component, collision component and reward."""
        p = self.params
        in0 = new.active[0] & (new.lane[0] == 0)
        lane0 = np.where(in0, p.lane0_reward, 0.0)
        coll = np.zeros(self.K)
        reward = lane0.copy()
        if collision:
            _, crashed = collisions(
                new.order, new.x, new.length, new.lane, new.active, p.safety_gap
            )
            if crashed is not None:
                hit = crashed[0]
                coll = np.where(hit, p.collision_reward, 0.0)
                reward = np.where(hit, coll, lane0)
        return lane0, coll, reward

    def _render_state(self) -> core.State | None:
        return self._state


def _yield_masks(state: core.State, K: int) -> tuple[np.ndarray, np.ndarray]:
    """Row 0's ``(K,)`` bool "can yield" and the ``(K, 2)`` int8 per-agent action masks: the
    values of ``core.observation.yield_mask(state)[0]`` (and its ``astype(np.int8)``), filled
    into one array (``np.stack`` plus a cast cost ~3x more for one env, every step)."""
    can = core.observation.instructable(state)[0]
    masks = np.ones((K, 2), dtype=np.int8)
    masks[:, 1] = can
    return can, masks


def parallel_env(**kwargs: Any) -> DQJLParallelEnv:
    """The ParallelEnv; keyword arguments as :class:`DQJLParallelEnv`."""
    return DQJLParallelEnv(**kwargs)


def raw_env(**kwargs: Any):
    """The AEC version (``parallel_to_aec``), without wrappers."""
    return parallel_to_aec(DQJLParallelEnv(**kwargs))


def env(**kwargs: Any):
    """The AEC version with PettingZoo's ``OrderEnforcingWrapper``."""
    return wrappers.OrderEnforcingWrapper(raw_env(**kwargs))
