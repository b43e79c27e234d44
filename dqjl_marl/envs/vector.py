"""``dqjl/Central-v0`` as a Gymnasium ``VectorEnv`` stepped by the batched core.

``gymnasium.make_vec("dqjl/Central-v0", num_envs=N, vectorization_mode="vector_entry_point")``
(after ``import dqjl_marl.envs``) returns a :class:`CentralVectorEnv`: one
:class:`dqjl_marl.core.State` of ``N`` rows, one vectorised core step per ``step`` (no Python
loop over the envs), and the same episodes, observations, rewards, flags and infos as
``gymnasium.make_vec(..., vectorization_mode="sync")`` (a ``SyncVectorEnv`` of ``N``
:class:`~dqjl_marl.envs.central.CentralEnv`) with the same seeds and actions
(``tests/envs/test_env_vector.py``).

Spaces: ``single_observation_space`` ``Box(K, 6)`` and ``single_action_space``
``Discrete(K + 1)`` as the single env; ``observation_space`` / ``action_space`` are their
batched versions (``Box(N, K, 6)``, ``MultiDiscrete([K + 1] * N)``).

Autoreset: Gymnasium 1.x's default, ``AutoresetMode.NEXT_STEP`` (``metadata["autoreset_mode"]``):
the step after a row terminates or truncates resets that row (its action is ignored, reward 0,
flags False, the reset observation and info). ``reset(options={"reset_mask": mask})`` resets
only the rows of ``mask``.

Seeding: as ``SyncVectorEnv``: ``reset(seed=s)`` seeds row ``i`` with ``s + i`` (a list gives
one seed per row, ``None`` fresh entropy); every row draws its episode keys from its own
Generator, as the single env does from ``np_random``.

Infos (``SyncVectorEnv``'s layout: a ``(N, ...)`` array per key plus a ``_key`` bool mask):
``action_mask`` ``(N, K + 1)`` bool (the batched action masks), ``invalid_action``,
``reward_lane0``, ``reward_collision``, ``n_lane0``, ``t``; in a row's final step
``metrics`` (a dict of ``(N,)`` arrays with ``_metrics`` marking the rows that finished) holds
the docs/model.md §7 episode metrics. :meth:`action_masks` returns the current ``(N, K + 1)``
mask.

Arguments: as :class:`~dqjl_marl.envs.central.CentralEnv` (``preset``, ``complete_emv``,
``**overrides`` such as ``rho``; ``render_mode`` ``None`` or ``"rgb_array"``, one frame per row)
plus ``num_envs``. Reset ``options`` (``n``, ``v_b``, ``spacing``, ``scenario``) apply to every
row being reset, as ``SyncVectorEnv`` passes them to every sub-env.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from dqjl_marl import core
from dqjl_marl.core.metrics import row as metrics_row
from dqjl_marl.envs.central import RENDER_MODES, central_observation_space, road_strip
from dqjl_marl.envs.torchrl_marl import initial_states

_KEY_BLOCK = 64
"""Episode keys drawn per row at a time (one ``integers`` call draws the same numbers as that
many calls of one key each)."""


class CentralVectorEnv(VectorEnv):
    """``N`` centralized DQJL envs stepped as one core batch (see the module docstring)."""

    metadata: dict[str, Any] = {  # noqa: RUF012 (gymnasium's convention)
        "render_modes": ["rgb_array"],
        "render_fps": 5.0,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        preset: str | core.Params = "paper",
        render_mode: str | None = None,
        complete_emv: bool = True,
        **overrides: Any,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r} is invalid; valid: an integer >= 1")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode = {render_mode!r} is invalid; valid: None, rgb_array")
        if render_mode == "human":
            raise ValueError("render_mode 'human' is not supported by the vector env; "
                             "use 'rgb_array' (one frame per row)")
        self.params = core.make_params(preset, **overrides)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.complete_emv = bool(complete_emv)
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.params.dt}
        K = self.K = self.params.K
        self.single_observation_space = central_observation_space(self.params)
        self.single_action_space = spaces.Discrete(K + 1)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.state: core.State | None = None
        self._rngs: list[np.random.Generator] = []
        self._keys = np.zeros((num_envs, _KEY_BLOCK), dtype=np.uint64)
        self._next_key = np.full(num_envs, _KEY_BLOCK)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._mask = np.ones((num_envs, K + 1), dtype=bool)
        self._rows = np.arange(num_envs)

    # keys ------------------------------------------------------------------------------------
    def _draw_keys(self, rows: np.ndarray) -> np.ndarray:
        """The next episode key of each row in ``rows`` (from the row's own Generator)."""
        empty = rows[self._next_key[rows] >= _KEY_BLOCK]
        for i in empty:  # once every _KEY_BLOCK episodes of a row
            self._keys[i] = core.keys_from_generator(self._rngs[i], _KEY_BLOCK)
            self._next_key[i] = 0
        keys = self._keys[rows, self._next_key[rows]]
        self._next_key[rows] += 1
        return keys

    def _seed_rows(self, rows: np.ndarray, seeds: list[int | None]) -> None:
        for i, s in zip(rows.tolist(), seeds, strict=True):
            if s is not None or not self._rngs or self._rngs[i] is None:
                self._rngs[i] = seeding.np_random(s)[0]
                self._next_key[i] = _KEY_BLOCK

    # Gymnasium API -----------------------------------------------------------------------------
    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        N = self.num_envs
        if seed is None:
            seeds: list[int | None] = [None] * N
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(N)]
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"If seeds are passed as a list the length must match "
                                 f"num_envs={N} but got length={len(seeds)}.")
        options = dict(options) if options else {}
        mask = options.pop("reset_mask", None)
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (N,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({N},) "
                                 f"with at least one True value, got {mask!r}")
        if not self._rngs:
            self._rngs = [None] * N  # type: ignore[list-item]
        rows = self._rows if mask is None or self.state is None else np.flatnonzero(mask)
        self._seed_rows(rows, [seeds[i] for i in rows.tolist()])
        fresh = initial_states(self.params, self._draw_keys(rows), options or None)
        if len(rows) == N:
            self.state = fresh
        else:
            self.state = core.replace_rows(self.state, rows, fresh)
        self._autoreset[rows] = False
        self._mask = core.observation.action_mask(self.state)
        obs = core.observation.central(self.state)
        info = self._info(rows, np.zeros(N, dtype=bool), np.zeros(N), np.zeros(N),
                          self.state.n_lane0, self.state.t)
        return obs, info

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        s = self.state
        if s is None:
            raise RuntimeError("step() called before reset(); call reset() first")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,) or a.dtype.kind not in "iu":
            raise ValueError(f"actions must be {self.num_envs} integers in 0..{self.K}, got "
                             f"{actions!r}")
        if a.min() < 0 or a.max() > self.K:
            raise ValueError(f"actions {a.tolist()} out of range; valid: integers in 0..{self.K}")
        reset_rows = np.flatnonzero(self._autoreset)
        invalid = ~self._mask[self._rows, a]
        a = np.where(invalid, self.K, a)  # a masked action is a no-op
        new, res = core.step(s, core.central_instructions(s, a), self.params)
        reward = res.reward.astype(np.float64)
        term, trunc = res.terminated.copy(), res.truncated.copy()
        lane0 = res.components["lane0"].astype(np.float64)
        coll = res.components["collision"].astype(np.float64)
        n0 = res.n_lane0
        done_rows = np.flatnonzero((term | trunc) & ~self._autoreset)  # (not the frozen rows)
        metrics = None
        if len(done_rows):
            metrics = core.episode_metrics(core.take(new, done_rows), self.params,
                                           complete_emv=self.complete_emv)
        if len(reset_rows):  # next-step autoreset: these rows start a new episode instead
            fresh = initial_states(self.params, self._draw_keys(reset_rows), None)
            new = core.replace_rows(new, reset_rows, fresh)
            for arr in (reward, lane0, coll):
                arr[reset_rows] = 0.0
            term[reset_rows] = trunc[reset_rows] = False
            invalid[reset_rows] = False
            n0 = new.n_lane0
        self.state = new
        self._autoreset = term | trunc
        self._mask = core.observation.action_mask(new)
        info = self._info(self._rows, invalid, lane0, coll, n0, new.t)
        if metrics is not None:
            info.update(self._metrics_info(done_rows, metrics))
        return core.observation.central(new), reward, term, trunc, info

    def action_masks(self) -> np.ndarray:
        """The current ``(N, K + 1)`` bool action masks."""
        return self._mask

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode is None or self.state is None:
            return None
        return tuple(road_strip(core.take(self.state, [i]), self.params)
                     for i in range(self.num_envs))

    # infos -----------------------------------------------------------------------------------
    def _info(self, rows, invalid, lane0, coll, n0, t) -> dict[str, Any]:
        """``SyncVectorEnv``'s info layout for the rows ``rows`` (others zero, mask False)."""
        N = self.num_envs
        present = np.zeros(N, dtype=bool)
        present[rows] = True
        info: dict[str, Any] = {}
        for key, value, dtype in (
            ("action_mask", self._mask, bool),
            ("invalid_action", invalid, bool),
            ("reward_lane0", lane0, float),
            ("reward_collision", coll, float),
            ("n_lane0", n0, int),
            ("t", t, int),
        ):
            arr = np.zeros(value.shape, dtype=dtype)
            arr[rows] = value[rows]
            info[key], info[f"_{key}"] = arr, present.copy()
        return info

    def _metrics_info(self, rows: np.ndarray, metrics: dict[str, np.ndarray]) -> dict[str, Any]:
        N = self.num_envs
        present = np.zeros(N, dtype=bool)
        present[rows] = True
        first = metrics_row(metrics, 0)  # the single env's Python types fix the dtypes
        inner: dict[str, Any] = {}
        for key, value in first.items():
            arr = np.zeros(N, dtype=type(value))
            arr[rows] = np.asarray(metrics[key]).astype(type(value))
            inner[key], inner[f"_{key}"] = arr, present.copy()
        return {"metrics": inner, "_metrics": present}
