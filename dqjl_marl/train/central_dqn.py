"""The centralized DQN-family trainer (docs/model.md §10): reads top to bottom.

env -> model -> loss -> buffer -> collector -> logger -> loop. The env is the vectorised numpy
core itself (one :class:`~dqjl_marl.core.State` of ``num_envs`` rows, finished rows replaced by
fresh episodes), the same transition :class:`dqjl_marl.envs.torchrl_env.DQJLTorchEnv` wraps for
TorchRL; stepping it directly skips the tensordict overhead (~0.1 ms per step) that would
otherwise cost as much as the simulator. Exploration is epsilon-greedy over *valid* actions only,
and the greedy action is the masked argmax, as TorchRL's ``QValueModule``/``EGreedyModule`` with
``action_mask_key`` do (``tests/train`` checks both).

Run folder (``runs/<scenario>__<variant>__s<seed>__<utc>/``):

- ``config.yaml``: the resolved recipe.
- ``metrics.csv``: one file with a ``kind`` column. ``kind=episode`` rows (one per finished
  episode): ``episode, env_step, update, return, length [steps], clear_time [s], collided,
  epsilon``; ``kind=update`` rows (every ``loss_log_every`` gradient steps): ``episode, env_step,
  update, epsilon, loss`` (mean loss over those steps). Every row has ``wall_s``: seconds of
  training wall time since the run started (continuing across resume; the only column that
  differs between a resumed and an uninterrupted run).
- ``checkpoints/last.pt`` and ``checkpoints/best.pt`` (atomic; everything needed to resume).
- ``learning_curve.png``, ``eval.json`` (final held-out evaluation), ``summary.json`` (wall
  time, counters; ``complete: true`` once finished), ``tb/`` with ``logger=tensorboard``.
"""

from __future__ import annotations

import collections
import csv
import datetime as _dt
import json
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from dqjl_marl import core
from dqjl_marl.config import ConfigError, from_mapping, override, to_dict
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import FIELDS, State
from dqjl_marl.folder_lock import lock_folder
from dqjl_marl.runs import is_complete, read_run_config, scenario_params  # noqa: F401 (re-exported)
from dqjl_marl.runs import write_atomic as write_text_atomic
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.buffer import ReplayBuffer
from dqjl_marl.train.config import TrainConfig
from dqjl_marl.train.seeding import seed_everything
from dqjl_marl.train.updaters import make_updater, masked_values
from dqjl_marl.train.variants import get_variant

METRIC_COLUMNS = (
    "kind", "episode", "env_step", "update", "return", "length", "clear_time", "collided",
    "epsilon", "loss", "wall_s",
)
RESUME_OVERRIDABLE = ("episodes", "progress", "eval_episodes", "logger", "threads")
"""Config keys a resumed run may change (``dqjl train --resume RUN episodes=4000``), as an
override or by an edit of the run's ``config.yaml``; any other change is an error."""
WEIGHT_LIMIT = 1e6
"""A learned weight above this in absolute value (or a NaN/inf one) stops training: the
networks of these recipes (inputs scaled to about [0, 1], returns of about -10^4) keep their
weights within a few hundred."""


class TrainingDiverged(ValueError):
    """A non-finite loss or exploding weights: training stopped, the run is not complete."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training; the ``last`` checkpoint was written first."""

    def __init__(self, run_dir: Path) -> None:
        super().__init__(f"interrupted; checkpoint saved in {run_dir}")
        self.run_dir = run_dir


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


def default_run_dir(cfg: TrainConfig, params: Params) -> Path:
    """``<out_dir>/<scenario>__<variant>__s<seed>__<utc>`` (a suffix if it exists)."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    base = Path(cfg.out_dir) / f"{params.name}__{cfg.variant}__s{cfg.seed}__{stamp}"
    path, i = base, 1
    while path.exists():
        path, i = Path(f"{base}-{i}"), i + 1
    return path


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return str(v)


def state_to_dict(state: State) -> dict[str, np.ndarray]:
    return {f: getattr(state, f).copy() for f in FIELDS}


class MetricsLog:
    """``metrics.csv`` (and TensorBoard events with ``logger=tensorboard``)."""

    def __init__(self, run_dir: Path, tensorboard: bool, truncate_at: int | None) -> None:
        self.path = run_dir / "metrics.csv"
        if truncate_at is None:
            self.file = self.path.open("w", newline="")
            self.file.write(",".join(METRIC_COLUMNS) + "\n")
        else:
            # Resume: drop rows written after the checkpoint, so a resumed run's file is the
            # same as an uninterrupted one's.
            self.file = self.path.open("r+", newline="")
            self.file.truncate(truncate_at)
            self.file.seek(truncate_at)
        self.writer = csv.writer(self.file, lineterminator="\n")
        self.bad_loss: tuple[int, float] | None = None
        """``(update, loss)`` of the first non-finite loss logged (the trainers stop on it)."""
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:  # pragma: no cover - optional dependency
                raise ConfigError(
                    "logger=tensorboard needs the tensorboard package "
                    "(pip install dqjl_marl[tensorboard]); use logger=csv"
                ) from exc
            self.tb = SummaryWriter(str(run_dir / "tb"))

    def episode(
        self, ep: int, env_step: int, upd: int, m: dict[str, Any], eps: float, wall_s: float
    ) -> None:
        self.writer.writerow([_fmt(v) for v in (
            "episode", ep, env_step, upd, m["return"], m["length"], m["clear_time"],
            int(m["collided"]), eps, float("nan"), round(wall_s, 3))])
        if self.tb is not None:
            self.tb.add_scalar("episode/return", m["return"], ep)
            self.tb.add_scalar("episode/length", m["length"], ep)
            self.tb.add_scalar("episode/collided", float(m["collided"]), ep)
            if not math.isnan(m["clear_time"]):
                self.tb.add_scalar("episode/clear_time", m["clear_time"], ep)
            if not math.isnan(eps):
                self.tb.add_scalar("train/epsilon", eps, ep)

    def loss(
        self, ep: int, env_step: int, upd: int, eps: float, loss: float, wall_s: float
    ) -> None:
        nan = float("nan")
        if self.bad_loss is None and not math.isfinite(loss):
            self.bad_loss = (upd, loss)
        self.writer.writerow([_fmt(v) for v in (
            "update", ep, env_step, upd, nan, nan, nan, "", eps, loss, round(wall_s, 3))])
        if self.tb is not None:
            self.tb.add_scalar("train/loss", loss, upd)

    def flush(self) -> int:
        self.file.flush()
        if self.tb is not None:
            self.tb.flush()
        return self.file.tell()

    def close(self) -> None:
        self.file.close()
        if self.tb is not None:
            self.tb.close()


# The trainer ----------------------------------------------------------------------------------
class CentralDQNTrainer:
    """Train one variant of the centralized DQN family on one recipe.

    Args:
        cfg: the recipe.
        run_dir: the run folder (created); ``None`` picks :func:`default_run_dir`.
        resume: continue from ``run_dir/checkpoints/last.pt``.
    """

    CHECKPOINT_FORMAT = ckpt.FORMAT

    def __init__(self, cfg: TrainConfig, run_dir: Path | None = None, resume: bool = False):
        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        seeds = seed_everything(cfg.seed)
        variant = get_variant(cfg.variant)

        # env: the batched core, episode keys from a seeded Generator --------------------------
        self.params = scenario_params(cfg.scenario, cfg.env_overrides)
        self.reset_rng = seeds.generator("reset")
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
        self.explore_rng = seeds.generator("explore")
        self._obs: tuple[np.ndarray, np.ndarray] | None = None  # (obs, mask) of self.state

        # counters ------------------------------------------------------------------------------
        self.env_steps = 0
        self.episodes_done = 0
        self.loss_sum, self.loss_n = 0.0, 0
        self.recent: collections.deque[float] = collections.deque(maxlen=cfg.best_window)
        self.best_score = -math.inf
        self.wall_s = 0.0
        # Collection (policy, env step, replay insert, resets) and update time of this process
        # (not carried across --resume): benchmarks/train_speed.py reads them from summary.json.
        self.collect_s = self.update_s = 0.0
        self._t0 = time.perf_counter()
        self._stop = False

        # run folder and logger --------------------------------------------------------------
        self._open_run_folder(run_dir, resume)

    def _open_run_folder(self, run_dir: Path | None, resume: bool) -> None:
        """Check every input that the loop or the final evaluation will use, lock the run
        folder against a second writer, restore the checkpoint (``resume``), write
        ``config.yaml`` and open the logger. Shared with the multi-agent trainer."""
        cfg = self.cfg
        self.run_dir = Path(run_dir) if run_dir is not None else default_run_dir(cfg, self.params)
        check_run_inputs(cfg, self.run_dir)
        self.ckpt_dir = self.run_dir / "checkpoints"
        self._lock = lock_folder(self.run_dir, "run folder")
        try:
            truncate_at = None
            if resume:
                truncate_at = self._restore(ckpt.load(self.ckpt_dir / "last.pt",
                                                      self.CHECKPOINT_FORMAT))
            elif (self.run_dir / "metrics.csv").exists():
                raise ValueError(f"run folder {self.run_dir} already holds a run; use --resume")
            write_text_atomic(
                self.run_dir / "config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False)
            )
            self.log = MetricsLog(self.run_dir, cfg.logger == "tensorboard", truncate_at)
        except BaseException:
            self._lock.release()
            raise

    # --- env helpers ----------------------------------------------------------------------------
    def _fresh_states(self) -> State:
        keys = core.keys_from_generator(self.reset_rng, self.cfg.num_envs)
        return core.sample(self.params, keys)

    # --- loop -----------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Train until ``cfg.episodes`` episodes have finished; then evaluate and plot."""
        cfg = self.cfg

        def postfix() -> dict[str, str]:
            return {"ret100": f"{np.mean(self.recent):.0f}",
                    "eps": f"{epsilon_at(cfg, self.env_steps):.3f}"}

        return self._train_loop(self._collect_and_update, f"{cfg.recipe}_{cfg.variant}",
                                postfix)

    def _train_loop(self, step: Any, desc: str, postfix: Any) -> dict[str, Any]:
        """Call ``step()`` until ``cfg.episodes`` episodes have finished, with the tqdm bar,
        the periodic and the Ctrl-C checkpoints; then :meth:`finish`. Shared by the
        multi-agent trainer (``train/marl.py``), which has the same counters."""
        cfg = self.cfg
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.episodes, initial=min(self.episodes_done, cfg.episodes),
                       desc=f"{desc} s{cfg.seed}", unit="ep", mininterval=1.0)
        old_handler = self._install_sigint()
        self._t0 = time.perf_counter()
        next_ckpt = (self.episodes_done // cfg.checkpoint_every + 1) * cfg.checkpoint_every
        try:
            while self.episodes_done < cfg.episodes:
                n_before = self.episodes_done
                step()
                if self.log.bad_loss is not None or not math.isfinite(self.loss_sum):
                    self._diverged("a non-finite loss")
                if bar is not None and self.episodes_done != n_before:
                    bar.set_postfix(postfix(), refresh=False)
                    bar.update(min(self.episodes_done, cfg.episodes) - min(n_before, cfg.episodes))
                if self.episodes_done >= next_ckpt and self.episodes_done < cfg.episodes:
                    self._tick()
                    self._check_weights()
                    self.save_checkpoint()
                    next_ckpt = (self.episodes_done // cfg.checkpoint_every + 1) * \
                        cfg.checkpoint_every
                if self._stop:
                    self._tick()
                    self._check_weights()
                    self.save_checkpoint()
                    raise TrainingInterrupted(self.run_dir)
            self._tick()
            self._check_weights()
            self.save_checkpoint()
        except BaseException:
            self._lock.release()
            raise
        finally:
            if bar is not None:
                bar.close()
            self._restore_sigint(old_handler)
            self.log.flush()
        try:
            return self.finish()
        finally:
            self._lock.release()

    # --- divergence guard ---------------------------------------------------------------------
    def _weights(self):
        """The learned parameters the divergence guard watches."""
        return self.model.parameters()

    def _check_weights(self) -> None:
        """Stop with :class:`TrainingDiverged` on a NaN, infinite or exploding weight (checked
        before every checkpoint, so no checkpoint ever holds one)."""
        with torch.no_grad():
            for p in self._weights():
                if not bool(torch.isfinite(p).all()):
                    self._diverged("a non-finite weight")
                if float(p.abs().max()) > WEIGHT_LIMIT:
                    self._diverged(f"a weight above {WEIGHT_LIMIT:g} in absolute value")

    def _diverged(self, what: str) -> None:
        """Record the failure in ``summary.json`` (``complete: false``) and stop. The last good
        checkpoint is kept; ``metrics.csv`` keeps the rows up to the failure."""
        cfg = self.cfg
        bad = self.log.bad_loss
        where = (f"at gradient step {bad[0]} (loss {bad[1]!r})" if bad is not None
                 else f"after {self.episodes_done} episodes")
        msg = (f"training diverged {where}: {what}. The run in {self.run_dir} is not complete; "
               f"lower lr (now {cfg.lr:g}) or set grad_clip (now {cfg.grad_clip}) and start a "
               "new run")
        self.log.flush()
        summary = {"complete": False, "failed": msg, "run_dir": str(self.run_dir),
                   "episodes": self.episodes_done, "env_steps": self.env_steps}
        write_text_atomic(self.run_dir / "summary.json", json.dumps(summary, indent=2))
        raise TrainingDiverged(msg)

    def _tick(self) -> None:
        """Add the wall time since the last tick to ``wall_s``."""
        now = time.perf_counter()
        self.wall_s += now - self._t0
        self._t0 = now

    def _wall(self) -> float:
        return self.wall_s + time.perf_counter() - self._t0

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
                self.loss_sum += self.updater.update(self.buffer.sample(cfg.batch_size))
                self.loss_n += 1
                if self.updater.n_updates % cfg.loss_log_every == 0:
                    self.log.loss(self.episodes_done, self.env_steps, self.updater.n_updates,
                                  eps, self.loss_sum / self.loss_n, self._wall())
                    self.loss_sum, self.loss_n = 0.0, 0
        self.update_s += time.perf_counter() - t_update

    def _log_finished(self, s2: State, eps: float) -> None:
        """Count and log every row of ``s2`` whose episode ended in this step (all trainers
        that step the batched core share it)."""
        for i in np.flatnonzero(s2.done):
            m = {"return": float(s2.ep_return[i]), "length": int(s2.t[i]),
                 "clear_time": float(s2.clear_time[i]), "collided": bool(s2.collided[i])}
            self.episodes_done += 1
            self.recent.append(m["return"])
            self.log.episode(self.episodes_done, self.env_steps, self.updater.n_updates,
                             m, eps, self._wall())

    # --- Ctrl-C -------------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ask the loop to checkpoint and stop at the end of the current step."""
        self._stop = True

    def _install_sigint(self):
        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum, frame):
            self.request_stop()

        return signal.signal(signal.SIGINT, handler)

    @staticmethod
    def _restore_sigint(old) -> None:
        if old is not None:
            signal.signal(signal.SIGINT, old)

    # --- checkpoints --------------------------------------------------------------------------
    def _payload(self, metrics_offset: int) -> dict[str, Any]:
        return {
            "config": to_dict(self.cfg),
            "model": self.model.state_dict(),
            "updater": self.updater.state_dict(),
            "buffer": self.buffer.state_dict(),
            "env_state": ckpt.to_plain(state_to_dict(self.state)),  # tensors
            "rng": {
                "reset": self.reset_rng.bit_generator.state,
                "explore": self.explore_rng.bit_generator.state,
                "torch": torch.get_rng_state(),
            },
            "counters": {
                "env_steps": self.env_steps, "episodes_done": self.episodes_done,
                "loss_sum": self.loss_sum, "loss_n": self.loss_n,
                "recent": list(self.recent), "best_score": self.best_score,
                "wall_s": self.wall_s,
            },
            "metrics_offset": metrics_offset,
        }

    def save_checkpoint(self) -> None:
        """Write ``last`` (and ``best`` when the recent training score improved).

        ``best`` is written first: ``last`` records the improved ``best_score``, so a kill
        between the two files must not leave a ``last`` whose better model ``best`` lacks (a
        resume from the older ``last`` writes the same ``best`` again)."""
        offset = self.log.flush()
        last, best = self.ckpt_dir / "last.pt", self.ckpt_dir / "best.pt"
        score = float(np.mean(self.recent)) if self.recent else -math.inf
        improved = score > self.best_score
        if improved:
            self.best_score = score
        if improved or not best.exists():
            ckpt.save(best, self._payload(offset), self.CHECKPOINT_FORMAT)
            ckpt.copy(best, last)
        else:
            ckpt.save(last, self._payload(offset), self.CHECKPOINT_FORMAT)

    def _restore(self, data: dict[str, Any]) -> int:
        """Load a checkpoint; returns the ``metrics.csv`` byte offset it was written at.
        Shared with the multi-agent trainer, which has its own :meth:`_restore_learner`."""
        try:
            self._restore_learner(data)
            c = data["counters"]
            self.env_steps, self.episodes_done = int(c["env_steps"]), int(c["episodes_done"])
            self.loss_sum, self.loss_n = float(c["loss_sum"]), int(c["loss_n"])
            self.recent.extend(c["recent"])
            self.best_score, self.wall_s = float(c["best_score"]), float(c["wall_s"])
            offset = int(data["metrics_offset"])
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            raise ckpt.CheckpointError(
                f"checkpoint in {self.ckpt_dir} does not match this run's config or is "
                f"incomplete ({type(exc).__name__}: {exc})"
            ) from None
        metrics = self.run_dir / "metrics.csv"
        if not metrics.is_file() or metrics.stat().st_size < offset:
            raise ckpt.CheckpointError(
                f"{metrics} is missing or shorter than the checkpoint expects ({offset} bytes)"
            )
        return offset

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
    def finish(self) -> dict[str, Any]:
        """Learning curve, final evaluation (``eval.json``) and ``summary.json``."""
        from dqjl_marl.train.evaluate import evaluate_model, format_table
        from dqjl_marl.train.plots import learning_curve

        self.log.close()
        label = f"{self.cfg.recipe}_{self.cfg.variant} ({self.params.name}, seed {self.cfg.seed})"
        learning_curve(self.run_dir / "metrics.csv", self.run_dir / "learning_curve.png", label)
        result = None
        if self.cfg.eval_episodes > 0:
            self.model.eval()
            result = evaluate_model(
                self.model, self.params, self.cfg.eval_suite, self.cfg.eval_episodes,
                name=f"{self.cfg.variant}@{self.run_dir.name}",
            )
            write_text_atomic(self.run_dir / "eval.json", json.dumps(result, indent=2))
            result["table"] = format_table(result)
        summary = {
            "complete": True,
            "run_dir": str(self.run_dir),
            "recipe": self.cfg.recipe,
            "variant": self.cfg.variant,
            "scenario": self.params.name,
            "seed": self.cfg.seed,
            "episodes": self.episodes_done,
            "env_steps": self.env_steps,
            "updates": self.updater.n_updates,
            "wall_s": self.wall_s,
            "collect_s": self.collect_s,
            "update_s": self.update_s,
            "train_score_last100": float(np.mean(list(self.recent)[-100:]))
            if self.recent else None,
        }
        write_text_atomic(self.run_dir / "summary.json", json.dumps(summary, indent=2))
        return {"summary": summary, "eval": result}


# Entry points ---------------------------------------------------------------------------------
def check_run_inputs(cfg: Any, run_dir: Path | None = None) -> None:
    """Every input the run will need, checked before its first step (a ConfigError naming the
    key): the scenario (already built by the trainer), the final evaluation's suite and size,
    and the output paths (``out_dir``, the run folder)."""
    from dqjl_marl.suites import load_suite

    if cfg.eval_episodes > 0:
        try:
            suite = load_suite(cfg.eval_suite)
        except ConfigError as exc:
            raise ConfigError(f"config key 'eval_suite' = {cfg.eval_suite!r}: {exc}") from None
        if cfg.eval_episodes > len(suite):
            raise ConfigError(
                f"config key 'eval_episodes' = {cfg.eval_episodes} is invalid; valid: 0 .. "
                f"{len(suite)} (suite {suite.name!r} has {len(suite)} scenarios)"
            )
    out = Path(cfg.out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"config key 'out_dir' = {cfg.out_dir!r} is a file; valid: a folder")
    if run_dir is not None:
        run_dir = Path(run_dir)
        if run_dir.exists() and not run_dir.is_dir():
            raise ConfigError(f"run folder {str(run_dir)!r} is a file; valid: a folder")
        for parent in run_dir.parents:
            if parent.exists() and not parent.is_dir():
                raise ConfigError(
                    f"run folder {str(run_dir)!r} is inside {str(parent)!r}, which is a file"
                )


def load_run_config(run_dir: Path) -> TrainConfig:
    """The resolved config of a centralized run folder (strict)."""
    return read_run_config(run_dir, TrainConfig)


def resume_config(cfg, overrides: dict[str, Any] | None):
    """``cfg`` with the ``overrides`` a resumed run may take (:data:`RESUME_OVERRIDABLE`);
    any other key is a ConfigError."""
    if not overrides:
        return cfg
    bad = sorted(set(overrides) - set(RESUME_OVERRIDABLE))
    if bad:
        raise ConfigError(
            f"config key(s) {', '.join(bad)} cannot change on resume; "
            f"allowed: {', '.join(RESUME_OVERRIDABLE)}"
        )
    return override(cfg, overrides, source="resume overrides")


RESUME_LOG = "resumes.json"
"""A run folder's record of the resumes that changed its config: a list of ``{"episode",
"changed": {key: [old, new]}}``."""


def prepare_resume(run_dir: Path, schema: type, fmt: str,
                   overrides: dict[str, Any] | None = None) -> tuple[Any, bool]:
    """The config to resume ``run_dir`` with, and whether there is a checkpoint to resume from.

    The checkpoint's stored config is the truth; the folder's ``config.yaml`` (which a user may
    have edited) and the ``overrides`` are compared with it: a change of a key that a resume
    can honour (:data:`RESUME_OVERRIDABLE`; ``episodes`` no lower than the episodes done) is
    applied and recorded in :data:`RESUME_LOG`, any other change is a ConfigError naming the
    key, both values and where the new one came from. A run killed before its first
    checkpoint has nothing to resume: it starts again from scratch in the same folder (the
    partial ``metrics.csv`` is replaced).
    """
    run_dir = Path(run_dir)
    folder_cfg = read_run_config(run_dir, schema)
    last = run_dir / "checkpoints" / "last.pt"
    if not last.is_file():
        cfg = resume_config(folder_cfg, overrides)
        if (run_dir / "metrics.csv").exists():
            (run_dir / "metrics.csv").unlink()
        return cfg, False
    data = ckpt.load(last, fmt)
    stored_data = dict(data.get("config") or {})
    stored_data.setdefault("env_overrides", {})
    stored = from_mapping(schema, stored_data, source=f"{last} (the config it was trained with)")
    old, new = to_dict(stored), to_dict(folder_cfg)
    changed = {k: ("config.yaml", new[k]) for k in old if new[k] != old[k]}
    for k, v in (overrides or {}).items():
        changed[k] = ("the command line", v)
    bad = [k for k in changed if k.partition(".")[0] not in RESUME_OVERRIDABLE]
    if bad:
        detail = "; ".join(
            f"{k}: {old.get(k.partition('.')[0])!r} in the checkpoint, {changed[k][1]!r} in "
            f"{changed[k][0]}" for k in bad
        )
        raise ConfigError(
            f"config key(s) {', '.join(bad)} cannot change on resume ({detail}); allowed: "
            f"{', '.join(RESUME_OVERRIDABLE)}. Undo the edit of {run_dir / 'config.yaml'} or "
            "start a new run"
        )
    cfg = override(stored, {k: v for k, (_, v) in changed.items()}, source="resume")
    done = int(data["counters"]["episodes_done"])
    if cfg.episodes < done:
        src = changed.get("episodes", ("",))[0]
        raise ConfigError(
            f"config key 'episodes' = {cfg.episodes} (from {src}) is invalid on resume: the "
            f"run has already trained {done} episodes; valid: >= {done}"
        )
    diff = {k: [old[k], v] for k, v in to_dict(cfg).items() if v != old[k]}
    if diff:
        log_path = run_dir / RESUME_LOG
        history = json.loads(log_path.read_text()) if log_path.is_file() else []
        history.append({"episode": done, "changed": diff})
        write_text_atomic(log_path, json.dumps(history, indent=2))
    return cfg, True


def train(cfg: TrainConfig, run_dir: Path | None = None) -> dict[str, Any]:
    """Train from scratch; returns ``{"summary", "eval"}``."""
    return CentralDQNTrainer(cfg, run_dir).run()


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue ``run_dir`` from its last checkpoint (optionally with a larger budget; see
    :func:`prepare_resume`), or start it again when it has none yet."""
    return resume_with(CentralDQNTrainer, TrainConfig, run_dir, overrides)


def resume_with(trainer: type, schema: type, run_dir: Path,
                overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """:func:`prepare_resume`, then ``trainer(cfg, run_dir, resume=...).run()``, holding the
    run folder's lock throughout (both trainers' ``resume``)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise ValueError(f"{run_dir} is not a training run folder (no config.yaml)")
    with lock_folder(run_dir, "run folder"):
        cfg, has_ckpt = prepare_resume(run_dir, schema, trainer.CHECKPOINT_FORMAT, overrides)
        return trainer(cfg, run_dir, resume=has_ckpt).run()
