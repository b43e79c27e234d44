"""Native batched multi-agent TorchRL environment over the vectorised core (VMAS-style).

Description:
    The decentralized DQJL problem of :class:`dqjl_marl.envs.parallel.DQJLParallelEnv` (one
    agent per vehicle, docs/model.md §3, §5, §6) as a TorchRL ``EnvBase`` with
    ``batch_size=[B]``: one
    :class:`dqjl_marl.core.State` of ``B`` rows is stepped at once, so ``B`` environments cost
    one vectorised core step (no Python loop over environments or vehicles). The keys are those
    of TorchRL's ``PettingZooWrapper`` over the PettingZoo env (``categorical_actions=True,
    use_mask=True, done_on_any=False, return_state=True``), so code written for one runs on the
    other; with the same episode keys and actions both give the same trajectories
    (``tests/envs/test_env_torchrl_marl.py``).

Agents:
    One group ``vehicle`` of the ``K`` vehicle slots (``K = 20`` in ``paper``). A slot's agent is
    *live* while it holds a connected real vehicle on the segment: ``("vehicle", "mask")``
    ``(B, K)`` bool is False for padding slots, departed vehicles and unconnected vehicles
    (``rho < 1``; they yield by the siren rule).

Action Space:
    ``("vehicle", "action")``: ``Categorical(2)`` per agent, ``(B, K)`` int64: 0 continue,
    1 yield (irreversible). Actions of agents that are not live are ignored; a masked yield is a
    no-op. ``max_yields_per_step`` keeps only the most downstream requests per row.

Observation Space:
    ``("vehicle", "observation")``: ``(B, K, 20)`` float32 local features
    (:data:`dqjl_marl.core.observation.LOCAL_FEATURES`, ``observation="local"``) or
    ``(B, K, 7K)`` (``"global"``: flattened centralized matrix + one-hot slot), exactly the
    PettingZoo env's per-agent observations (:mod:`dqjl_marl.core.observation`); rows of agents
    that are not live carry what the core gives (zeros for padding) and are to be masked out.
    ``("vehicle", "action_mask")``: ``(B, K, 2)`` bool, yield allowed while the vehicle can be
    instructed. ``("vehicle", "mask")``: the live agents. ``"state"``: ``(B, K, 6)`` float32,
    the centralized matrix ``[x, y, v, z, b*, l]`` for mixers and centralized critics.

Rewards:
    ``("vehicle", "reward")`` ``(B, K, 1)``: ``reward="team"`` gives every agent that was live
    at the start of the step the reward of docs/model.md §5 (``-N_0``, or the collision reward);
    ``"individual"`` its own lane-0 / collision part (as the PettingZoo env). Agents that were
    not live get 0.

Starting State:
    Random scenarios of the preset's training distribution (``rho`` and every other
    :class:`~dqjl_marl.core.Params` field are keyword overrides), or the reset options of the
    other envs: ``options={"n": 12, "v_b": 5.0}`` / ``{"spacing": ..., "v_b": ...}`` /
    ``{"scenario": {...}}`` (one exact scenario for every row, or a list of ``B``), given to the
    constructor (every reset) or to ``reset(options=...)`` (that reset). Episode keys come
    from a numpy Generator seeded by ``set_seed`` (default ``seed``); ``reset(keys=...)``
    sets them explicitly (one uint64 key per row being reset, as
    :func:`dqjl_marl.core.keys_from_generator` draws them), which is how a row replays the
    PettingZoo env's episode of the same key. An episode in which no vehicle is connected
    (``rho < 1``) has no agent and no decision: its row draws the next key instead (the
    PettingZoo env returns empty dicts for it).

Episode End:
    A departing vehicle's agent gets ``("vehicle", "terminated")`` True in that step (its last
    observation and reward), then its ``mask`` is False. The row ends (root ``done``) when lane
    0 is clear or on a collision (root and every live agent ``terminated``), at ``T_max`` or
    after ``max_cycles`` steps (``truncated``; an agent departing in that step terminates), or
    when its last live agent departs (``rho < 1``: the row is then run to its end at once with
    no instructions, as the PettingZoo env does, so that :attr:`state` holds the whole
    episode's metrics; root ``terminated``). Agents that were not live in the step have all
    three flags True (as ``PettingZooWrapper``). Finished rows are reset by ``reset()`` with a
    root ``_reset`` mask (``step_and_maybe_reset``, ``rollout`` and collectors do this); only
    they get fresh episodes.

Arguments:
    params: scenario preset name, YAML path or :class:`~dqjl_marl.core.Params` (default paper).
    batch_size: number of environments ``B``.
    seed: seed of the episode-key generator.
    observation: ``"local"`` or ``"global"``.
    reward: ``"team"`` or ``"individual"``.
    max_yields_per_step: ``None`` or an integer >= 0.
    max_cycles: ``None`` (only ``T_max``) or a step limit >= 1.
    options: reset options applied at every reset (``None``: the training distribution).
    device: torch device of the outputs (the simulation runs in numpy on the CPU).
    **overrides: :class:`~dqjl_marl.core.Params` fields, e.g. ``rho=0.5``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dqjl_marl import core
from dqjl_marl.core.dynamics import collisions
from dqjl_marl.core.observation import CENTRAL_DIM
from dqjl_marl.core.params import Params
from dqjl_marl.envs.central import initial_state

GROUP = "vehicle"
OBSERVATIONS = ("local", "global")
REWARDS = ("team", "individual")


def initial_states(
    params: Params, keys: np.ndarray, options: Mapping[str, Any] | None
) -> core.State:
    """``len(keys)`` initial states for the reset ``options`` of the other envs
    (:func:`dqjl_marl.envs.central.initial_state`), batched: ``{"scenario": m}`` puts the one
    exact scenario ``m`` in every row, ``{"scenario": [m_0, ..., m_{n-1}]}`` one per row."""
    if options and isinstance(options, Mapping) and "scenario" in options:
        scen = options["scenario"]
        if not isinstance(scen, Mapping) and isinstance(scen, list | tuple):
            if len(scen) != len(keys):
                raise ValueError(
                    f"reset option 'scenario' is a list of {len(scen)} scenarios for "
                    f"{len(keys)} rows; give one mapping or one per row being reset"
                )
            initial_state(params, keys[:1], {**options, "scenario": scen[0]})  # validates
            return core.exact(params, list(scen), keys=keys)
        if len(keys) > 1:
            initial_state(params, keys[:1], options)  # validates the options
            return core.exact(params, [scen] * len(keys), keys=keys)
    return initial_state(params, keys, options)


class DQJLMultiAgentEnv(EnvBase):
    """Batched decentralized DQJL env for TorchRL (see the module docstring)."""

    def __init__(
        self,
        params: str | Params = "paper",
        batch_size: int = 1,
        seed: int = 0,
        observation: str = "local",
        reward: str = "team",
        max_yields_per_step: int | None = None,
        max_cycles: int | None = None,
        options: Mapping[str, Any] | None = None,
        device: str | torch.device = "cpu",
        **overrides: Any,
    ) -> None:
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise ValueError(f"batch_size = {batch_size!r} is invalid; valid: an integer >= 1")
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
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        self.params = core.make_params(params, **overrides)
        self.observation = observation
        self.reward = reward
        self.max_yields_per_step = max_yields_per_step
        self.max_cycles = max_cycles
        self.options = dict(options) if options else None
        B, K = batch_size, self.params.K
        self.K = K
        self.n_agents = K
        self.group_map = {GROUP: [f"vehicle_{i}" for i in range(K)]}
        D = (core.observation.LOCAL_DIM if observation == "local"
             else core.observation.global_dim(K))
        dev = device
        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    observation=Unbounded((B, K, D), dtype=torch.float32, device=dev),
                    action_mask=Binary(n=2, shape=(B, K, 2), dtype=torch.bool, device=dev),
                    mask=Categorical(2, shape=(B, K), dtype=torch.bool, device=dev),
                    shape=(B, K), device=dev,
                ),
                "state": Unbounded((B, K, CENTRAL_DIM), dtype=torch.float32, device=dev),
            },
            shape=(B,), device=dev,
        )
        self.action_spec = Composite(
            {GROUP: Composite(action=Categorical(2, shape=(B, K), dtype=torch.int64, device=dev),
                              shape=(B, K), device=dev)},
            shape=(B,), device=dev,
        )
        self.reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded((B, K, 1), dtype=torch.float32, device=dev),
                              shape=(B, K), device=dev)},
            shape=(B,), device=dev,
        )
        flag = Categorical(2, shape=(B, 1), dtype=torch.bool, device=dev)
        aflag = Categorical(2, shape=(B, K, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(
            {
                "done": flag.clone(), "terminated": flag.clone(), "truncated": flag.clone(),
                GROUP: Composite(done=aflag.clone(), terminated=aflag.clone(),
                                 truncated=aflag.clone(), shape=(B, K), device=dev),
            },
            shape=(B,), device=dev,
        )
        if self.options is not None:  # fail at construction, not at the first reset
            initial_states(self.params, core.rng.keys_from_seeds([0]), self.options)
        self._rng = np.random.default_rng(seed)
        self.state: core.State | None = None
        """The core state of the ``B`` rows (after a step: finished rows hold their final state
        until the next reset)."""
        self._live = np.zeros((B, K), dtype=bool)
        self._set_seed(seed)

    # --- helpers --------------------------------------------------------------------------
    def live(self, state: core.State) -> np.ndarray:
        """``(B, K)`` live agents of ``state``: connected real vehicles on the segment."""
        return state.real & state.connected & ~state.departed

    def _observe(self, state: core.State) -> np.ndarray:
        if self.observation == "local":
            return core.observation.local(state, self.params)
        return core.observation.global_(state)

    def _fresh(self, n: int, keys: np.ndarray | None, options) -> core.State:
        """``n`` fresh episodes with at least one agent each (no-agent draws are redrawn)."""
        if keys is None:
            keys = core.keys_from_generator(self._rng, n)
        else:
            keys = np.asarray(keys, dtype=np.uint64).reshape(-1)
            if keys.shape != (n,):
                raise ValueError(f"keys must have shape ({n},) (one per row reset), "
                                 f"got {keys.shape}")
        fresh = initial_states(self.params, keys, options)
        if self.params.rho < 1.0:
            for _ in range(10_000):
                empty = ~self.live(fresh).any(axis=1)
                if not empty.any():
                    break
                rows = np.flatnonzero(empty)
                sub = initial_states(self.params, core.keys_from_generator(self._rng, len(rows)),
                                     _row_options(options, rows))
                fresh = core.replace_rows(fresh, rows, sub)
            else:  # pragma: no cover - only with rho ~ 0
                raise ValueError(f"rho = {self.params.rho}: no episode with a connected vehicle")
        return fresh

    def _output(
        self,
        s: core.State,
        live: np.ndarray,
        final: core.State | None = None,
        rows: np.ndarray | None = None,
        sub: core.State | None = None,
    ) -> dict[str, Any]:
        """Observations and masks of ``s``; ``"state"`` of ``final`` (default ``s``: they
        differ only in a step after which a row is run out, as in the PettingZoo env). With
        ``rows``, observation and state only of those rows (``sub``: their states), zeros
        elsewhere (a partial reset)."""
        dev = self.device
        can = core.observation.instructable(s)
        amask = np.ones((*can.shape, 2), dtype=bool)
        amask[..., 1] = can
        amask_t = torch.from_numpy(amask)
        self.full_action_spec[GROUP, "action"].update_mask(amask_t)
        if rows is None:
            obs = self._observe(s)
            central = core.observation.central(s if final is None else final)
        else:
            spec = self.observation_spec
            obs = np.zeros(spec[GROUP, "observation"].shape, dtype=np.float32)
            central = np.zeros(spec["state"].shape, dtype=np.float32)
            if sub is not None:
                obs[rows] = self._observe(sub)
                central[rows] = core.observation.central(sub)
        return {
            GROUP: {
                "observation": torch.from_numpy(obs).to(dev),
                "action_mask": amask_t.to(dev),
                "mask": torch.from_numpy(live).to(dev),
            },
            "state": torch.from_numpy(central).to(dev),
        }

    def _td(self, out: dict[str, Any]) -> TensorDictBase:
        """The output tensordict; the group is a sub-tensordict of batch ``(B, K)``."""
        group = TensorDict(out.pop(GROUP), batch_size=(*self.batch_size, self.K),
                           device=self.device)
        return TensorDict({**out, GROUP: group}, batch_size=self.batch_size, device=self.device)

    # --- EnvBase API ------------------------------------------------------------------------
    def _reset(
        self,
        tensordict: TensorDictBase | None = None,
        keys: np.ndarray | None = None,
        options: Mapping[str, Any] | None = None,
        **kwargs: Any,
    ) -> TensorDictBase:
        if kwargs:
            raise TypeError(f"unknown reset argument(s) {sorted(kwargs)}; valid: keys, options")
        B = int(self.batch_size[0])
        opts = self.options if options is None else dict(options)
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1).cpu().numpy().astype(bool)
        dev = self.device
        if self.state is None or mask is None or mask.all():
            self.state = self._fresh(B, keys, opts)
            self._live = self.live(self.state)
            out = self._output(self.state, self._live)
        else:
            # TorchRL keeps the rows without ``_reset`` from its input tensordict: only the reset
            # rows' observations are computed (the others are left zero here)
            rows = np.flatnonzero(mask)
            sub = self._fresh(len(rows), keys, _row_options(opts, rows)) if len(rows) else None
            if sub is not None:
                self.state = core.replace_rows(self.state, rows, sub)
            self._live = self.live(self.state)
            out = self._output(self.state, self._live, rows=rows, sub=sub)
        f1 = torch.zeros((B, 1), dtype=torch.bool, device=dev)
        fk = torch.zeros((B, self.K, 1), dtype=torch.bool, device=dev)
        out.update(done=f1, terminated=f1.clone(), truncated=f1.clone())
        out[GROUP].update(done=fk, terminated=fk.clone(), truncated=fk.clone())
        return self._td(out)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        p, s, live = self.params, self.state, self._live
        a = tensordict.get((GROUP, "action"))
        if a.ndim == 3:  # one-hot input
            a = a.argmax(-1)
        req = a.reshape(s.x.shape).cpu().numpy() == 1
        instr = req & live & ~s.z  # yields of live agents that can still yield
        if self.max_yields_per_step is not None:
            instr = core.limit_yields(s, instr, self.max_yields_per_step)
        new, res = core.step(s, instr, p)
        term, trunc = res.terminated, res.truncated
        if self.max_cycles is not None:
            over = ~(term | trunc) & (new.t >= self.max_cycles)
            if over.any():
                trunc = trunc | over
                new = new.replace(truncated=new.truncated | over)
        departing = new.departed & live
        live_now = live & ~departing
        row_done = term | trunc
        # rewards of the agents live at the start of the step
        if self.reward == "team":
            r = np.where(live, res.reward[:, None], 0.0)
        else:
            r = np.where(live, self._individual(new, res.collision), 0.0)
        runout = ~row_done & ~live_now.any(axis=1)  # rho < 1: only unconnected vehicles left
        final = new
        if runout.any():
            final = self._run_out(new, np.flatnonzero(runout))
            term = term | runout
        row_done = term | trunc
        self.state = final
        live_now &= ~row_done[:, None]
        self._live = live_now
        # per-agent flags: live agents terminate on departure or with their row, truncate with
        # it; agents that were not live have all three flags True (as PettingZooWrapper)
        a_term = ~live | departing | term[:, None]
        a_trunc = ~live | (trunc[:, None] & ~departing)
        out = self._output(new, live_now, final)
        dev = self.device
        t1 = torch.from_numpy(term[:, None]).to(dev)
        tr1 = torch.from_numpy((trunc & ~term)[:, None]).to(dev)
        out.update(done=t1 | tr1, terminated=t1, truncated=tr1)
        at = torch.from_numpy(a_term[..., None]).to(dev)
        atr = torch.from_numpy(a_trunc[..., None]).to(dev)
        out[GROUP].update(
            reward=torch.from_numpy(r.astype(np.float32)[..., None]).to(dev),
            done=at | atr, terminated=at, truncated=atr,
        )
        return self._td(out)

    def _reset_proc_data(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        """TorchRL's processing of :meth:`_reset`'s output; a partial reset is merged row-wise.

        ``EnvBase`` merges a partial reset (root ``_reset`` mask) with ``torch.where`` over every
        entry and every row (~1.3 ms a step at ``B = 1024``, where ~40 rows finish a step).
        Here each entry of ``tensordict`` is copied and only the reset rows are written (from
        ``tensordict_reset``, 0 for entries it lacks, as TorchRL pads): the same tensordict,
        entries replaced, not written in place (they are shared with the step's ``"next"``).
        TorchRL's ``ParallelEnv`` overrides this method too. Anything else (no or a full
        ``_reset``, dtypes that ``torch.where`` would promote, non-tensor or lazy entries)
        takes ``EnvBase``'s path; ``tests/envs/test_env_torchrl_marl.py`` compares the two.
        """
        rows = self._reset_rows(tensordict, tensordict_reset)
        if rows is None:
            return super()._reset_proc_data(tensordict, tensordict_reset)
        self._complete_done(self.full_done_spec, tensordict_reset)  # as EnvBase
        self._reset_check_done(tensordict, tensordict_reset)
        for key in self.reset_keys:  # then torchrl.envs.utils._update_during_reset's work
            tensordict.pop(key, None)
        fresh = dict(tensordict_reset.items(include_nested=True, leaves_only=True))
        for key, old in list(tensordict.items(include_nested=True, leaves_only=True)):
            src = fresh.pop(key, None)
            tensordict.set(key, old.index_fill(0, rows, 0) if src is None
                           else old.index_copy(0, rows, src.index_select(0, rows)))
        for key, src in fresh.items():  # entries only the reset has: zero in the other rows
            new = torch.zeros_like(src).index_copy_(0, rows, src.index_select(0, rows))
            tensordict.set(key, new)
        return tensordict

    def _reset_rows(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> torch.Tensor | None:
        """The reset rows of a partial reset that :meth:`_reset_proc_data` merges, else None."""
        if tensordict is None or type(tensordict) is not TensorDict or tensordict.is_locked:
            return None
        reset = tensordict.get("_reset", None)
        if not isinstance(reset, torch.Tensor) or reset.dtype != torch.bool \
                or reset.shape != (*self.batch_size, 1) or bool(reset.all()):
            return None
        old = {}
        for td, leaves in ((tensordict, old), (tensordict_reset, None)):
            for key, value in td.items(include_nested=True):
                if isinstance(value, torch.Tensor):
                    if leaves is not None:
                        leaves[key] = value
                    elif key in old and (old[key].dtype != value.dtype
                                         or old[key].shape != value.shape):
                        return None  # torch.where would promote or broadcast
                elif type(value) is not TensorDict:
                    return None  # lazy stacks, non-tensor data, ...
        return torch.nonzero(reset.reshape(-1)).squeeze(-1)

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)

    # --- state access (checkpoints, trainers) -------------------------------------------------
    def set_core_state(self, state: core.State) -> TensorDictBase:
        """Continue from ``state`` (e.g. a checkpoint's); returns the current observation
        tensordict (as ``reset`` would, without drawing new episodes)."""
        if state.x.shape != (int(self.batch_size[0]), self.K):
            raise ValueError(f"state has shape {state.x.shape}; this env needs "
                             f"({int(self.batch_size[0])}, {self.K})")
        self.state = state
        self._live = self.live(state) & ~state.done[:, None]
        out = self._output(state, self._live)
        dev, B = self.device, int(self.batch_size[0])
        done = torch.from_numpy(state.done[:, None].copy()).to(dev)
        out.update(done=done, terminated=torch.from_numpy(state.terminated[:, None].copy()),
                   truncated=torch.from_numpy((state.truncated & ~state.terminated)[:, None]))
        fk = torch.zeros((B, self.K, 1), dtype=torch.bool, device=dev)
        out[GROUP].update(done=fk, terminated=fk.clone(), truncated=fk.clone())
        return self._td(out)

    @property
    def rng(self) -> np.random.Generator:
        """The episode-key generator (its ``bit_generator.state`` goes into checkpoints)."""
        return self._rng

    # --- helpers ----------------------------------------------------------------------------
    def _run_out(self, state: core.State, rows: np.ndarray) -> core.State:
        """Rows ``rows`` advanced to their episode's end with no instructions (vectorised over
        the rows; the siren rule still moves unconnected vehicles)."""
        sub = core.take(state, rows)
        while not sub.done.all():
            if self.max_cycles is not None:
                over = ~sub.done & (sub.t >= self.max_cycles)
                if over.any():
                    sub = sub.replace(truncated=sub.truncated | over)
                    continue
            sub, _ = core.step(sub, core.no_instructions(sub), self.params)
        return core.replace_rows(state, rows, sub)

    def _individual(self, new: core.State, collision: np.ndarray) -> np.ndarray:
        """``(B, K)`` individual rewards: own lane-0 part, or the collision reward if crashed."""
        p = self.params
        in0 = new.active & (new.lane == 0)
        reward = np.where(in0, p.lane0_reward, 0.0)
        if collision.any():
            _, crashed = collisions(
                new.order, new.x, new.length, new.lane, new.active, p.safety_gap
            )
            if crashed is not None:
                reward = np.where(crashed & collision[:, None], p.collision_reward, reward)
        return reward


def _row_options(options: Mapping[str, Any] | None, rows: np.ndarray):
    """The reset options of the rows ``rows`` (a per-row scenario list is indexed)."""
    if options and isinstance(options.get("scenario"), list | tuple):
        scen = options["scenario"]
        return {**options, "scenario": [scen[i] for i in rows]} if len(scen) != len(rows) \
            else options
    return options
