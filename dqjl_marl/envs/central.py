"""The paper's centralized controller as a Gymnasium env: ``dqjl/Central-v0`` (docs/model.md §3,
§5, §6).

A thin shell over :mod:`dqjl_marl.core`: the env holds a batch-of-one core state, turns the
scalar action into an instruction mask, steps the core, and hands out the core's observation,
reward, flags and metrics. The helpers :func:`check_action` and :func:`initial_state` are shared
with the PettingZoo env (:mod:`dqjl_marl.envs.parallel`).
"""

from __future__ import annotations

import dataclasses
import difflib
import warnings
from collections.abc import Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from dqjl_marl import core
from dqjl_marl.config import ConfigError
from dqjl_marl.core.metrics import row as metrics_row
from dqjl_marl.core.scenario import ScenarioError

#: Keys ``reset(options=...)`` understands (both envs).
RESET_OPTIONS = ("n", "v_b", "spacing", "scenario")

RENDER_MODES = ("human", "rgb_array")


class UnknownArgumentError(ConfigError, TypeError):
    """An env constructor got a keyword that is neither its own argument nor a scenario
    parameter. A ``TypeError`` as Python's own "unexpected keyword argument" (TorchRL's
    ``GymEnv`` probes with ``frameskip`` and drops it on exactly that error), and a
    ``ConfigError`` (a ``ValueError``) as every other bad scenario input."""


def env_params(env: str, own: tuple[str, ...], preset: Any, overrides: Mapping[str, Any]):
    """``core.make_params(preset, **overrides)``; an override that is not a scenario parameter
    is an :class:`UnknownArgumentError` naming it and what is valid."""
    fields = {f.name for f in dataclasses.fields(core.Params) if f.init}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        close = difflib.get_close_matches(unknown[0], [*own, *fields], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise UnknownArgumentError(
            f"{env}() got an unexpected keyword argument {unknown[0]!r}{hint}"
            + (f" and {unknown[1:]}" if len(unknown) > 1 else "")
            + f"; valid: {', '.join(own)} and the scenario parameters of core.Params"
            f" ({', '.join(sorted(fields))})"
        )
    return core.make_params(preset, **overrides)


def split_reset_options(options: Mapping[str, Any]) -> dict[str, Any]:
    """The ``options`` keys a reset understands (:data:`RESET_OPTIONS`). An unknown key close
    to a valid one (``"vb"``, ``"V_b"``, ``"scenarios"``) is a misspelling: ``ValueError``
    naming it and the valid keys. Any other unknown key (PettingZoo's checkers probe with
    ``{"options": 1}``) is ignored with a warning."""
    unknown = sorted(set(options) - set(RESET_OPTIONS), key=str)
    if not unknown:
        return dict(options)
    lower = {k.lower(): k for k in RESET_OPTIONS}
    for key in unknown:
        text = str(key)
        close = difflib.get_close_matches(text, RESET_OPTIONS, n=1, cutoff=0.6)
        guess = close[0] if close else lower.get(text.lower().replace("-", "_"))
        if guess is not None:
            raise ValueError(
                f"unknown reset option {key!r} (did you mean {guess!r}?); valid: "
                f"{list(RESET_OPTIONS)}"
            )
    warnings.warn(
        f"ignoring unknown reset option(s) {unknown}; valid: {list(RESET_OPTIONS)}",
        UserWarning, stacklevel=4,
    )
    return {k: v for k, v in options.items() if k in RESET_OPTIONS}


def check_action(action: Any, n: int, what: str = "action") -> int:
    """``action`` as a Python int in ``0..n-1``.

    Accepts Python ints, numpy integer scalars and 0-d integer arrays. Bools, floats, strings,
    other shapes and out-of-range values raise ``ValueError`` naming the valid range.
    """
    kind = type(action)
    if kind is int:
        a = action
    elif isinstance(action, np.integer):
        a = int(action)
    elif isinstance(action, np.ndarray) and action.ndim == 0 and action.dtype.kind in "iu":
        a = int(action)
    else:
        raise ValueError(
            f"{what} must be an integer in 0..{n - 1}, got {action!r} ({kind.__name__})"
        )
    if not 0 <= a < n:
        raise ValueError(f"{what} = {a} is out of range; valid: an integer in 0..{n - 1}")
    return a


def initial_state(
    params: core.Params, key: np.ndarray, options: Mapping[str, Any] | None
) -> core.State:
    """The batch-of-one initial state for ``reset(options=...)``.

    ``options``: ``None`` or ``{}`` draws from the training distribution; ``{"n": 12,
    "v_b": 5.0}`` (either or both, or ``"spacing"`` [m/veh] instead of ``"n"``) draws at that
    cell; ``{"scenario": {"x", "lane", "length", "b_star", "v_b"}}`` sets an exact scenario
    (the episode key still seeds the reaction and braking noise).

    Raises:
        ValueError: a misspelt option key (:func:`split_reset_options`; other unknown keys
            are ignored with a warning), ``scenario`` combined with a cell, or an infeasible or
            invalid scenario (:class:`dqjl_marl.core.ScenarioError`).
    """
    if not options:
        return core.sample(params, key)
    if not isinstance(options, Mapping):
        raise ValueError(f"reset options must be a mapping, got {type(options).__name__}")
    options = split_reset_options(options)
    if not options:
        return core.sample(params, key)
    if "scenario" in options:
        extra = sorted(set(options) - {"scenario"})
        if extra:
            raise ValueError(
                "reset option 'scenario' sets an exact scenario and cannot be combined with "
                f"{extra}"
            )
        scenario = options["scenario"]
        if not isinstance(scenario, Mapping):
            raise ScenarioError(
                "reset option 'scenario' must be one mapping with keys "
                f"{list(core.scenario.EXACT_KEYS)}, got {type(scenario).__name__}"
            )
        return core.exact(params, scenario, keys=key)
    for name in ("n", "v_b", "spacing"):
        value = options.get(name)
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating)
        ):
            raise ValueError(f"reset option {name!r} must be a number, got {value!r}")
    return core.sample(
        params, key, n=options.get("n"), v_b=options.get("v_b"), spacing=options.get("spacing")
    )


def final_metrics(state: core.State, params: core.Params, complete_emv: bool = True) -> dict:
    """The docs/model.md §7 metrics of batch row 0 as a plain dict of Python scalars (NaN if
    undefined).

    With ``complete_emv`` the EMV's drive is simulated on after the episode
    (:func:`dqjl_marl.core.rollout_emv`); after a collision or a truncation that runs the whole
    road on and can cost as much as dozens of env steps.
    """
    return metrics_row(core.episode_metrics(state, params, complete_emv=complete_emv), 0)


def central_observation_space(params: core.Params) -> spaces.Box:
    """``Box(K, 6)`` float32 with columns ``[x, y, v, z, b*, l]`` (SI units, padding rows 0)."""
    K = params.K
    high = np.array([np.inf, 1.0, np.inf, 1.0, np.inf, np.inf], dtype=np.float32)
    return spaces.Box(
        low=np.zeros((K, core.observation.CENTRAL_DIM), dtype=np.float32),
        high=np.broadcast_to(high, (K, core.observation.CENTRAL_DIM)).copy(),
        dtype=np.float32,
    )


def make_viewer():
    """A :class:`dqjl_marl.envs.render.HumanViewer` (matplotlib is imported only here)."""
    from dqjl_marl.envs.render import HumanViewer

    return HumanViewer()


def road_strip(state: core.State, params: core.Params) -> np.ndarray:
    """The ``rgb_array`` frame: :func:`dqjl_marl.envs.render.road_strip` of row 0."""
    from dqjl_marl.envs.render import road_strip as _road_strip

    return _road_strip(state, params, row=0)


class RoadRendering:
    """``render()``, ``close()`` and the human viewer, shared by both envs.

    A subclass sets ``render_mode``, ``params`` and ``_viewer = None`` and defines
    ``_render_state()`` (its batch-of-one core state, ``None`` before the first reset).
    """

    render_mode: str | None
    params: core.Params
    _viewer: Any

    def _render_state(self) -> core.State | None:
        raise NotImplementedError

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; pass render_mode='rgb_array' or 'human'"
            )
            return None
        if self._render_state() is None:
            raise RuntimeError("render() called before reset(); call reset() first")
        if self.render_mode == "rgb_array":
            return road_strip(self._render_state(), self.params)
        self._show()
        return None

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None

    def _show(self) -> None:
        if self._viewer is None:
            self._viewer = make_viewer()
        self._viewer.show(road_strip(self._render_state(), self.params))


class CentralEnv(RoadRendering, gym.Env):
    """The DQJL centralized controller of Su et al. (TRB 2021), the paper's MDP.

    ## Description

    An emergency vehicle (EMV) approaches a 150 m two-lane segment (``paper`` preset). Lane 0 is
    the EMV lane, lane 1 the curb lane. At every 0.2 s step a roadside unit may tell one
    vehicle to yield: a lane-0 vehicle then brakes to a stop and pulls over to lane 1, a lane-1
    vehicle brakes to a stop. The goal is to clear lane 0 (a dynamic queue-jump lane) quickly
    without collisions. Dynamics, reward and episode end are those of docs/model.md §3-7,
    computed by :mod:`dqjl_marl.core`; this class only adapts them to the Gymnasium API.

    ## Action Space

    ``Discrete(K + 1)`` (``K = 20`` in ``paper``): ``a < K`` tells the vehicle in slot ``a`` to
    yield; ``a = K`` tells nobody (the paper's ``-1``). ``info["action_mask"]`` (bool, ``K + 1``)
    and :meth:`action_masks` (the sb3-contrib MaskablePPO convention) mark the valid actions:
    ``K`` always, and every slot holding a connected on-segment vehicle that does not yield yet
    (for gymnasium's sampler: ``action_space.sample(mask=mask.astype(np.int8))``). With a
    penetration rate ``rho < 1`` (keyword ``rho``) unconnected vehicles are never selectable:
    they are observed like the others and yield by the siren rule. A masked
    action that is in range is a no-op and sets ``info["invalid_action"] = True``. Python ints,
    numpy integer scalars and 0-d integer arrays are accepted; a bool, float, string or a value
    outside ``0..K`` raises ``ValueError``.

    ## Observation Space

    ``Box(K, 6)`` float32, one row per slot, columns ``[x, y, v, z, b*, l]``: front position
    [m], lane, speed [m/s], yield status, comfortable deceleration [m/s^2] and length [m].
    Padding slots and departed vehicles are rows of zeros. Slots run lane 0 front to back, then
    lane 1 front to back, at reset. Values are raw SI units: normalise inside the model.

    ## Rewards

    ``-N_0`` per step (on-segment lane-0 vehicles), or ``-2000`` instead in a step with a
    collision (``paper``; the preset fields ``lane0_reward`` and ``collision_reward``). The
    components are in ``info["reward_lane0"]`` and ``info["reward_collision"]``.

    ## Starting State

    ``reset(seed=...)`` seeds ``self.np_random`` and draws one 64-bit episode key from it
    (:func:`dqjl_marl.core.keys_from_generator`); all randomness of the episode derives from
    that key, so an env reset with seed ``s`` plays exactly row ``i`` of a batched core run with
    the same key. Options:

    - none: ``n ~ UniformInt[n_min, n_max]``, ``v_b ~ U[speed_min, speed_max]`` (the training
      distribution of the preset);
    - ``{"n": 12, "v_b": 5.0}`` (either or both; ``"spacing"`` [m/veh] instead of ``"n"``): a
      random scenario at that cell;
    - ``{"scenario": {"x": [...], "lane": [...], "length": [...], "b_star": [...], "v_b": 5.0}}``:
      that exact scenario (stored in canonical slot order).

    A misspelt option key (``"vb"``, ``"N"``), infeasible scenarios and NaN/negative values
    raise ``ValueError``; any other unknown key is ignored with a ``UserWarning`` (Gymnasium's
    and PettingZoo's checkers probe ``reset`` with made-up options).

    ## Episode End

    *terminated*: lane 0 is clear (``N_0 = 0``) or a collision happened (preset field
    ``terminate_on_collision``). *truncated*: ``T_max = ceil(L / (v_b dt))`` steps (or the preset
    field ``max_steps``). The env truncates by itself; it is registered with
    ``max_episode_steps=None`` (no ``TimeLimit`` wrapper). In the final step ``info["metrics"]``
    holds the docs/model.md §7 episode metrics (:func:`dqjl_marl.core.episode_metrics` as a plain
    dict of
    Python scalars, NaN where undefined): ``clear_time``, ``emv_passing_time`` (the EMV's drive
    completed after the episode, unless ``complete_emv=False``), ``collided``,
    ``n_instructed``, ``return``, ``vehicle_delay``, ``length``, ``n_vehicles``, ``v_b``,
    ``spacing``, ``terminated``, ``truncated``; the same dict stays in :attr:`episode_metrics`
    until the next reset (vector envs merge it into arrays like any nested info dict).
    Calling :meth:`step` after the episode has ended (or before the first reset) raises
    ``RuntimeError``: call :meth:`reset` (gymnasium leaves this undefined; an error is the
    clearest choice).

    Every step's ``info`` has the keys ``action_mask``, ``invalid_action``, ``reward_lane0``,
    ``reward_collision``, ``n_lane0`` (lane-0 vehicles after the step) and ``t`` (steps taken);
    ``reset`` returns the same keys (``invalid_action`` False, components 0).

    ## Arguments

    ```python
    import gymnasium as gym
    import dqjl_marl.envs  # registers dqjl/Central-v0

    env = gym.make("dqjl/Central-v0", preset="paper", render_mode=None, car_following="idm")
    obs, info = env.reset(seed=0, options={"n": 12, "v_b": 5.0})
    ```

    - ``preset``: scenario preset name (``paper``, ``su2020ev_code``, ``multi_agent_dqjl_code``,
      ``realistic``), a YAML path, or a :class:`dqjl_marl.core.Params`.
    - ``render_mode``: ``None``, ``"rgb_array"`` (uint8 road strip of both lanes) or ``"human"``
      (a matplotlib window, shown at every step).
    - ``complete_emv``: simulate the rest of the EMV's drive for ``emv_passing_time`` at episode
      end (default True). False is much cheaper after collisions and truncations (use it for
      training throughput) and leaves NaN when the EMV is not through yet.
    - ``**overrides``: any :class:`dqjl_marl.core.Params` field, validated by
      :func:`dqjl_marl.core.make_params` (a bad value is a ``ConfigError``, a ``ValueError``;
      an unknown keyword is an :class:`UnknownArgumentError`, both a ``ConfigError`` and a
      ``TypeError`` as Python's "unexpected keyword argument", which TorchRL's ``GymEnv``
      relies on: ``torchrl.envs.GymEnv("dqjl/Central-v0")`` works).

    Gymnasium 1.4 has no plugin entry points: the id exists once ``dqjl_marl.envs`` has been
    imported (``import dqjl_marl.envs`` or ``gym.register_envs(dqjl_marl.envs)``), or in one
    call with the module prefix: ``gym.make("dqjl_marl.envs:dqjl/Central-v0")``.
    ``import dqjl_marl`` alone does not import gymnasium.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": list(RENDER_MODES), "render_fps": 5.0}

    def __init__(
        self,
        preset: str | core.Params = "paper",
        render_mode: str | None = None,
        complete_emv: bool = True,
        **overrides: Any,
    ) -> None:
        self.params = env_params("CentralEnv", ("preset", "render_mode", "complete_emv"),
                                 preset, overrides)
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(
                f"render_mode = {render_mode!r} is invalid; valid: None, {', '.join(RENDER_MODES)}"
            )
        self.render_mode = render_mode
        self.complete_emv = bool(complete_emv)
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.params.dt}
        K = self.params.K
        self.K = K
        self.observation_space = central_observation_space(self.params)
        self.action_space = spaces.Discrete(K + 1)
        self.state: core.State | None = None
        self.episode_metrics: dict[str, Any] | None = None
        self._mask = np.ones(K + 1, dtype=bool)
        self._instr = np.zeros((1, K), dtype=bool)
        self._viewer = None

    # Gymnasium API ------------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        key = core.keys_from_generator(self.np_random, 1)
        self.state = initial_state(self.params, key, options)
        self.episode_metrics = None
        self._mask = core.observation.action_mask(self.state)[0]
        obs = core.observation.central(self.state)[0]
        info = {
            "action_mask": self._mask,
            "invalid_action": False,
            "reward_lane0": 0.0,
            "reward_collision": 0.0,
            "n_lane0": int(self.state.n_lane0[0]),
            "t": 0,
        }
        if self.render_mode == "human":
            self._show()
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        state = self.state
        if state is None:
            raise RuntimeError("step() called before reset(); call reset() first")
        if state.terminated[0] or state.truncated[0]:
            raise RuntimeError("step() called after the episode ended; call reset() first")
        a = check_action(action, self.K + 1)
        invalid = not self._mask[a]
        instr = self._instr  # reused all-False buffer; the core never keeps it
        if a < self.K and not invalid:
            instr[0, a] = True
            state, res = core.step(state, instr, self.params)
            instr[0, a] = False
        else:
            state, res = core.step(state, instr, self.params)
        self.state = state
        self._mask = mask = core.observation.action_mask(state)[0]
        obs = core.observation.central(state)[0]
        terminated = bool(res.terminated[0])
        truncated = bool(res.truncated[0])
        comps = res.components
        info = {
            "action_mask": mask,
            "invalid_action": invalid,
            "reward_lane0": float(comps["lane0"][0]),
            "reward_collision": float(comps["collision"][0]),
            "n_lane0": int(res.n_lane0[0]),
            "t": int(state.t[0]),
        }
        if terminated or truncated:
            self.episode_metrics = final_metrics(state, self.params, self.complete_emv)
            info["metrics"] = self.episode_metrics
        if self.render_mode == "human":
            self._show()
        return obs, float(res.reward[0]), terminated, truncated, info

    def action_masks(self) -> np.ndarray:
        """The current ``(K + 1,)`` bool action mask (sb3-contrib MaskablePPO convention)."""
        return self._mask

    # Helpers --------------------------------------------------------------------------------
    def _render_state(self) -> core.State | None:
        return self.state

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_viewer"] = None  # a matplotlib window does not pickle; a new one opens on demand
        return d
