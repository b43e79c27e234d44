"""The centralized DQN-family trainer (docs/model.md §10): reads top to bottom.

env -> model -> loss -> buffer -> collector -> loop. The env is the vectorised numpy
core itself (one :class:`~dqjl_marl.core.State` of ``num_envs`` rows, finished rows replaced by
fresh episodes), the same transition :class:`dqjl_marl.envs.torchrl_env.DQJLTorchEnv` wraps for
TorchRL; stepping it directly skips the tensordict overhead (~0.1 ms per step) that would
otherwise cost as much as the simulator. Exploration is epsilon-greedy over *valid* actions only,
and the greedy action is the masked argmax, as TorchRL's ``QValueModule``/``EGreedyModule`` with
``action_mask_key`` do (``tests/train`` checks both).

The loop, the run folder (``config.yaml``, ``metrics.csv``, ``checkpoints/{last,best}.pt``,
``learning_curve.png``, ``eval.json``, ``summary.json``), resume and the final evaluation are
the trainer base's (:mod:`dqjl_marl.train.base`); this module adds the four variants' env
step, update and checkpoint contents.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.core.state import State
from dqjl_marl.runs import is_complete, read_run_config, scenario_params  # noqa: F401 (re-exported)
from dqjl_marl.runs import write_atomic as write_text_atomic  # noqa: F401 (re-exported)
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.base import (  # noqa: F401 (re-exported: the names trainers used from here)
    WEIGHT_LIMIT,
    Trainer,
    TrainingDiverged,
    TrainingInterrupted,
    check_run_inputs,
    default_run_dir,
    state_to_dict,
)
from dqjl_marl.train.buffer import ReplayBuffer
from dqjl_marl.train.dqn_config import TrainConfig
from dqjl_marl.train.metrics_log import METRIC_COLUMNS, MetricsLog  # noqa: F401 (re-exported)
from dqjl_marl.train.resume import (  # noqa: F401 (re-exported)
    RESUME_LOG,
    RESUME_OVERRIDABLE,
    prepare_resume,
    resume_config,
    resume_with,
)
from dqjl_marl.train.updaters import make_updater, masked_values
from dqjl_marl.train.variants import get_variant


# Factories ------------------------------------------------------------------------------------
def epsilon_at(cfg: TrainConfig, env_steps: int) -> float:
    """Linear decay from eps_start to eps_end over eps_steps env transitions, then flat."""
    frac = min(1.0, env_steps / cfg.eps_steps)
    return cfg.eps_start + (cfg.eps_end - cfg.eps_start) * frac


def greedy_actions(model: Any, obs: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Masked argmax of the action values, ``(B,)`` int64. ``model``: the Q-network, or any
    function of a ``(B, K, 6)`` observation tensor to ``(B, K + 1)`` action values."""
    with torch.no_grad():
        q = model(torch.from_numpy(obs))
        return masked_values(q, torch.from_numpy(mask)).argmax(-1).numpy()


def random_valid_actions(
    rng: np.random.Generator, mask: np.ndarray, u: np.ndarray | None = None
) -> np.ndarray:
    """One uniformly random valid action per row of ``mask`` ``(B, A)`` (``u``: the ``B``
    uniform draws to use, drawn from ``rng`` when not given)."""
    n_valid = mask.sum(axis=1)
    if u is None:
        u = rng.random(len(mask))
    pick = np.minimum((u * n_valid).astype(np.int64), n_valid - 1)
    csum = np.cumsum(mask, axis=1)
    return (csum <= pick[:, None]).sum(axis=1)


def explore(
    model: Any, obs: np.ndarray, mask: np.ndarray, eps: float, rng: np.random.Generator,
) -> np.ndarray:
    """Epsilon-greedy over valid actions (masked actions are never chosen).

    Draws ``2B`` uniforms per call whatever happens (the explore coin, then the pick), so the
    stream does not depend on the network; the random pick is computed only for rows that
    explore and the greedy pass only when some row does not.
    """
    b = len(mask)
    u = rng.random(2 * b)  # == rng.random(b) then rng.random(b)
    explores = u[:b] < eps
    if not explores.any():
        return greedy_actions(model, obs, mask)
    rand = random_valid_actions(rng, mask, u[b:])
    if explores.all():
        return rand
    return np.where(explores, rand, greedy_actions(model, obs, mask))


# The trainer ----------------------------------------------------------------------------------
class CentralDQNTrainer(Trainer):
    """Train one variant of the centralized DQN family on one recipe.

    Args:
        cfg: the recipe.
        run_dir: the run folder (created); ``None`` picks :func:`default_run_dir`.
        resume: continue from ``run_dir/checkpoints/last.pt``.
    """

    CHECKPOINT_FORMAT = ckpt.FORMAT

    def build(self) -> None:
        cfg = self.cfg
        variant = get_variant(cfg.variant)

        # env: the batched core, episode keys from a seeded Generator --------------------------
        self.reset_rng = self.seeds.generator("reset")
        self.state = self._fresh_states()

        # model ---------------------------------------------------------------------------------
        self.model = variant.network(self.params, cfg.hidden)

        # loss (+ target network, optimizer) -------------------------------------------------
        self.updater = make_updater(self.model, cfg)
        # The acting network's values: the updater's module-free forward where it has one.
        self.q_values = getattr(self.updater, "q_values", self.model)

        # buffer --------------------------------------------------------------------------------
        self.buffer = ReplayBuffer(
            cfg.buffer_size, (self.params.K, core.observation.CENTRAL_DIM),
            self.params.n_actions, seed=cfg.seed,
        )

        # collector: epsilon-greedy over valid actions ----------------------------------------
        self.explore_rng = self.seeds.generator("explore")
        self._obs: tuple[np.ndarray, np.ndarray] | None = None  # (obs, mask) of self.state

    def _fresh_states(self) -> State:
        keys = core.keys_from_generator(self.reset_rng, self.cfg.num_envs)
        return core.sample(self.params, keys)

    def epsilon(self) -> float:
        return epsilon_at(self.cfg, self.env_steps)

    # --- one iteration ------------------------------------------------------------------------
    def _collect_and_update(self) -> None:
        """One batched env step (epsilon-greedy), store it, reset finished rows, then update."""
        cfg, p = self.cfg, self.params
        t_collect = time.perf_counter()
        s = self.state
        if self._obs is None:
            self._obs = core.observation.central(s), core.observation.action_mask(s)
        obs, mask = self._obs
        eps = epsilon_at(cfg, self.env_steps)
        actions = explore(self.q_values, obs, mask, eps, self.explore_rng)
        s2, res = core.step(s, core.central_instructions(s, actions), p)
        obs2, mask2 = core.observation.central(s2), core.observation.action_mask(s2)
        self.buffer.add(obs, actions, res.reward, obs2, mask2, res.terminated)
        self.env_steps += cfg.num_envs
        done = s2.done
        if done.any():
            self._log_finished(s2, eps)
            s2 = core.where(done, self._fresh_states(), s2)
            obs2, mask2 = core.observation.central(s2), core.observation.action_mask(s2)
        self.state, self._obs = s2, (obs2, mask2)
        t_update = time.perf_counter()
        self.collect_s += t_update - t_collect
        if self.env_steps >= cfg.learning_starts:
            for _ in range(cfg.updates_per_step):
                self._log_loss(self.updater.update(self.buffer.sample(cfg.batch_size)), eps)
        self.update_s += time.perf_counter() - t_update

    # --- checkpoints --------------------------------------------------------------------------
    def _learner_state(self) -> dict[str, Any]:
        return {
            "model": self.model.state_dict(),
            "updater": self.updater.state_dict(),
            "buffer": self.buffer.state_dict(),
            "env_state": ckpt.to_plain(state_to_dict(self.state)),  # tensors
            "rng": {
                "reset": self.reset_rng.bit_generator.state,
                "explore": self.explore_rng.bit_generator.state,
                "torch": torch.get_rng_state(),
            },
        }

    def _restore_learner(self, data: dict[str, Any]) -> None:
        """Model, updater, replay, env state and random generators of a checkpoint."""
        self.model.load_state_dict(data["model"])
        self.updater.load_state_dict(data["updater"])
        self.buffer.load_state_dict(data["buffer"])
        self.state = State(**{k: ckpt.as_numpy(v) for k, v in data["env_state"].items()})
        self._obs = None
        self.reset_rng.bit_generator.state = data["rng"]["reset"]
        self.explore_rng.bit_generator.state = data["rng"]["explore"]
        torch.set_rng_state(data["rng"]["torch"])

    # --- the end ----------------------------------------------------------------------------
    def _eval_policy(self, name: str):
        from dqjl_marl.train.qpolicy import QPolicy

        self.model.eval()
        return QPolicy(self.model, name=name)


# Entry points ---------------------------------------------------------------------------------
def load_run_config(run_dir: Path) -> TrainConfig:
    """The resolved config of a centralized run folder (strict)."""
    return read_run_config(run_dir, TrainConfig)


def load_model(run_dir: str | Path, checkpoint: str = "best"):
    """``(model, config, params)`` of a DQN-family run folder's checkpoint ``best`` or
    ``last``."""
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    path = run_dir / "checkpoints" / f"{checkpoint}.pt"
    data = ckpt.load(path)
    params = scenario_params(cfg.scenario, cfg.env_overrides)
    torch.set_num_threads(cfg.threads)
    model = get_variant(cfg.variant).network(params, cfg.hidden)
    return ckpt.load_weights(model, data, path), cfg, params


def load_policy(run_dir: str | Path, checkpoint: str = "best"):
    """The greedy :class:`~dqjl_marl.train.qpolicy.QPolicy` of a run, named
    ``<variant>@<run-folder>``."""
    from dqjl_marl.train.qpolicy import QPolicy

    model, cfg, _ = load_model(run_dir, checkpoint)
    return QPolicy(model, name=f"{cfg.variant}@{Path(run_dir).name}")


def train(cfg: TrainConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Train from scratch; returns ``{"summary", "eval"}``."""
    return CentralDQNTrainer(cfg, run_dir).run()


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue ``run_dir`` from its last checkpoint (optionally with a larger budget; see
    :func:`~dqjl_marl.train.resume.prepare_resume`), or start it again when it has none yet."""
    return resume_with(CentralDQNTrainer, TrainConfig, run_dir, overrides)
