"""The trainer base: what every trainer of :mod:`dqjl_marl.train` does the same way.

:class:`Trainer` holds the training loop (the tqdm bar, the periodic and the Ctrl-C
checkpoints, the divergence guard), the run folder (input checks, the folder lock,
``config.yaml``, the metrics log), the checkpoint writer and its restore, and the end of a run
(learning curve, final evaluation against the rule-based baselines, ``summary.json``). A trainer
(the DQN family's :class:`~dqjl_marl.train.central_dqn.CentralDQNTrainer`, the multi-agent
learners of :mod:`dqjl_marl.train.marl`, the learning recipes) builds its env, model, loss and
buffers in :meth:`Trainer.build`, makes one iteration (collect, then update) in
:meth:`Trainer._collect_and_update`, says what its checkpoint holds beyond the counters
(:meth:`Trainer._learner_state`, :meth:`Trainer._restore_learner`) and which policy the final
evaluation runs (:meth:`Trainer._eval_policy`). :mod:`dqjl_marl.train.registry` names them.

Run folder (``runs/<scenario>__<variant>__s<seed>__<utc>/``): ``config.yaml`` (the resolved
recipe), ``metrics.csv`` (:mod:`~dqjl_marl.train.metrics_log`), ``checkpoints/last.pt`` and
``checkpoints/best.pt`` (atomic; everything needed to resume), ``learning_curve.png``,
``eval.json`` (final held-out evaluation), ``summary.json`` (wall time, counters; ``complete:
true`` once finished), ``tb/`` with ``logger=tensorboard``.
"""

from __future__ import annotations

import collections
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

from dqjl_marl.config import ConfigError, to_dict
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import FIELDS, State
from dqjl_marl.folder_lock import lock_folder
from dqjl_marl.runs import scenario_params
from dqjl_marl.runs import write_atomic as write_text_atomic
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train.metrics_log import MetricsLog
from dqjl_marl.train.seeding import seed_everything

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


def default_run_dir(cfg: Any, params: Params) -> Path:
    """``<out_dir>/<scenario>__<variant>__s<seed>__<utc>`` (a suffix if it exists)."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    base = Path(cfg.out_dir) / f"{params.name}__{cfg.variant}__s{cfg.seed}__{stamp}"
    path, i = base, 1
    while path.exists():
        path, i = Path(f"{base}-{i}"), i + 1
    return path


def state_to_dict(state: State) -> dict[str, np.ndarray]:
    return {f: getattr(state, f).copy() for f in FIELDS}


def checked_suite(cfg: Any, suite_key: str, size_key: str, low: int):
    """The suite named by ``cfg.<suite_key>``, checked to hold ``cfg.<size_key>`` scenarios
    (the final evaluation's, a validation's); a ConfigError names the key, its value and what
    is valid (``low .. len(suite)`` for the size)."""
    from dqjl_marl.suites import load_suite

    name, n = getattr(cfg, suite_key), getattr(cfg, size_key)
    try:
        suite = load_suite(name)
    except ConfigError as exc:
        raise ConfigError(f"config key {suite_key!r} = {name!r}: {exc}") from None
    if n > len(suite):
        raise ConfigError(
            f"config key {size_key!r} = {n} is invalid; valid: {low} .. "
            f"{len(suite)} (suite {suite.name!r} has {len(suite)} scenarios)"
        )
    return suite


def check_run_inputs(cfg: Any, run_dir: Path | None = None) -> None:
    """Every input the run will need, checked before its first step (a ConfigError naming the
    key): the scenario (already built by the trainer), the final evaluation's suite and size,
    and the output paths (``out_dir``, the run folder)."""
    if cfg.eval_episodes > 0:
        checked_suite(cfg, "eval_suite", "eval_episodes", 0)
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


class Trainer:
    """Train one algorithm on one recipe (see the module docstring for what a subclass adds).

    Args:
        cfg: the recipe.
        run_dir: the run folder (created); ``None`` picks :func:`default_run_dir`.
        resume: continue from ``run_dir/checkpoints/last.pt``.
    """

    CHECKPOINT_FORMAT: str = ckpt.FORMAT
    """The format tag of the trainer's checkpoints."""
    EVAL_BASELINES: tuple[str, ...] = ("siren", "none")
    """Rule-based policies the final evaluation runs beside the trained one."""

    def __init__(self, cfg: Any, run_dir: Path | None = None, resume: bool = False) -> None:
        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.seeds = seed_everything(cfg.seed)
        self.params = scenario_params(cfg.scenario, cfg.env_overrides)
        self._init_counters()
        self.build()
        self._open_run_folder(run_dir, resume)

    # --- what a trainer adds ----------------------------------------------------------------
    def build(self) -> None:
        """Env, model, loss and buffers, in the order that draws the seeded streams."""
        raise NotImplementedError

    def _collect_and_update(self) -> None:
        """One iteration of the loop: collect env steps, then update."""
        raise NotImplementedError

    def _learner_state(self) -> dict[str, Any]:
        """What a checkpoint holds beyond the config and the counters."""
        raise NotImplementedError

    def _restore_learner(self, data: dict[str, Any]) -> None:
        """Restore :meth:`_learner_state` from a checkpoint."""
        raise NotImplementedError

    def _eval_policy(self, name: str):
        """The trained greedy policy that the final evaluation runs, named ``name``."""
        raise NotImplementedError

    @property
    def n_updates(self) -> int:
        """Gradient steps so far (the updater's count)."""
        return self.updater.n_updates

    def epsilon(self) -> float:
        """The exploration rate now (NaN for learners without one)."""
        return float("nan")

    def _weights(self):
        """The learned parameters the divergence guard watches."""
        return self.model.parameters()

    # --- counters and run folder --------------------------------------------------------------
    def _init_counters(self) -> None:
        self.env_steps = 0
        self.episodes_done = 0
        self.loss_sum, self.loss_n = 0.0, 0
        self.recent: collections.deque[float] = collections.deque(maxlen=self.cfg.best_window)
        self.best_score = -math.inf
        self.wall_s = 0.0
        # Collection (policy, env step, replay insert, resets) and update time of this process
        # (not carried across --resume): benchmarks/train_speed.py reads them from summary.json.
        self.collect_s = self.update_s = 0.0
        self._t0 = time.perf_counter()
        self._stop = False

    def _open_run_folder(self, run_dir: Path | None, resume: bool) -> None:
        """Check every input that the loop or the final evaluation will use, lock the run
        folder against a second writer, restore the checkpoint (``resume``), write
        ``config.yaml`` and open the logger."""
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

    # --- loop -------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """Train until ``cfg.episodes`` episodes have finished; then evaluate and plot."""
        def postfix() -> dict[str, str]:
            out = {"ret100": f"{np.mean(self.recent):.0f}"}
            eps = self.epsilon()
            if not math.isnan(eps):
                out["eps"] = f"{eps:.3f}"
            return out

        return self._train_loop(self._collect_and_update,
                                f"{self.cfg.recipe}_{self.cfg.variant}", postfix)

    def _train_loop(self, step: Any, desc: str, postfix: Any) -> dict[str, Any]:
        """Call ``step()`` until ``cfg.episodes`` episodes have finished, with the tqdm bar,
        the periodic and the Ctrl-C checkpoints; then :meth:`finish`."""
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
                    self._checkpoint_now()
                    next_ckpt = (self.episodes_done // cfg.checkpoint_every + 1) * \
                        cfg.checkpoint_every
                if self._stop:
                    self._checkpoint_now()
                    raise TrainingInterrupted(self.run_dir)
            self._checkpoint_now()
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

    def _checkpoint_now(self) -> None:
        self._tick()
        self._check_weights()
        self.save_checkpoint()

    # --- episodes and losses ------------------------------------------------------------------
    def _episode_end(self, m: dict[str, Any], eps: float) -> None:
        """Count and log one finished episode (its metrics ``m``: return, length, clear_time,
        collided)."""
        row = {"return": float(m["return"]), "length": int(m["length"]),
               "clear_time": float(m["clear_time"]), "collided": bool(m["collided"])}
        self.episodes_done += 1
        self.recent.append(row["return"])
        self.log.episode(self.episodes_done, self.env_steps, self.n_updates, row, eps,
                         self._wall())

    def _log_finished(self, s2: State, eps: float) -> None:
        """Count and log every row of ``s2`` (the batched core) whose episode ended in this
        step."""
        for i in np.flatnonzero(s2.done):
            self._episode_end({"return": s2.ep_return[i], "length": s2.t[i],
                               "clear_time": s2.clear_time[i], "collided": s2.collided[i]}, eps)

    def _log_loss(self, loss: float, eps: float, every: int | None = None) -> None:
        """Add one gradient step's loss; every ``every`` (default ``cfg.loss_log_every``)
        gradient steps write their mean."""
        self.loss_sum += loss
        self.loss_n += 1
        if self.n_updates % (self.cfg.loss_log_every if every is None else every):
            return
        self.log.loss(self.episodes_done, self.env_steps, self.n_updates, eps,
                      self.loss_sum / self.loss_n, self._wall())
        self.loss_sum, self.loss_n = 0.0, 0

    # --- divergence guard ---------------------------------------------------------------------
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

    # --- wall clock and Ctrl-C ----------------------------------------------------------------
    def _tick(self) -> None:
        """Add the wall time since the last tick to ``wall_s``."""
        now = time.perf_counter()
        self.wall_s += now - self._t0
        self._t0 = now

    def _wall(self) -> float:
        return self.wall_s + time.perf_counter() - self._t0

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
    def _counters(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps, "episodes_done": self.episodes_done,
            "loss_sum": self.loss_sum, "loss_n": self.loss_n,
            "recent": list(self.recent), "best_score": self.best_score,
            "wall_s": self.wall_s,
        }

    def _payload(self, metrics_offset: int) -> dict[str, Any]:
        return {"config": to_dict(self.cfg), **self._learner_state(),
                "counters": self._counters(), "metrics_offset": metrics_offset}

    def save_checkpoint(self) -> None:
        """Write ``last`` (and ``best`` when the recent training score improved)."""
        self._save_scored(float(np.mean(self.recent)) if self.recent else -math.inf)

    def _save_scored(self, score: float) -> None:
        """Write ``last``, and ``best`` too when ``score`` beats ``best_score``.

        ``best`` is written first: ``last`` records the improved ``best_score``, so a kill
        between the two files must not leave a ``last`` whose better model ``best`` lacks (a
        resume from the older ``last`` writes the same ``best`` again)."""
        offset = self.log.flush()
        last, best = self.ckpt_dir / "last.pt", self.ckpt_dir / "best.pt"
        improved = score > self.best_score
        if improved:
            self.best_score = score
        if improved or not best.exists():
            ckpt.save(best, self._payload(offset), self.CHECKPOINT_FORMAT)
            ckpt.copy(best, last)
        else:
            ckpt.save(last, self._payload(offset), self.CHECKPOINT_FORMAT)

    def _restore(self, data: dict[str, Any]) -> int:
        """Load a checkpoint; returns the ``metrics.csv`` byte offset it was written at."""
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

    # --- the end ----------------------------------------------------------------------------
    def _eval_name(self) -> str:
        """The trained policy's name in ``eval.json``."""
        return f"{self.cfg.variant}@{self.run_dir.name}"

    def _summary_extra(self) -> dict[str, Any]:
        """Keys of ``summary.json`` after ``variant`` that only this trainer writes."""
        return {}

    def finish(self) -> dict[str, Any]:
        """Learning curve, final evaluation (``eval.json``) and ``summary.json``."""
        from dqjl_marl.policies import make_policy
        from dqjl_marl.train.evaluate import evaluate_policies, format_table
        from dqjl_marl.train.plots import learning_curve

        cfg = self.cfg
        self.log.close()
        label = f"{cfg.recipe}_{cfg.variant} ({self.params.name}, seed {cfg.seed})"
        learning_curve(self.run_dir / "metrics.csv", self.run_dir / "learning_curve.png", label)
        result = None
        if cfg.eval_episodes > 0:
            name = self._eval_name()
            pols = [self._eval_policy(name), *(make_policy(p) for p in self.EVAL_BASELINES)]
            result = evaluate_policies(self.params, pols, cfg.eval_suite, cfg.eval_episodes)
            result["model"] = name
            write_text_atomic(self.run_dir / "eval.json", json.dumps(result, indent=2))
            result["table"] = format_table(result)
        summary = {
            "complete": True,
            "run_dir": str(self.run_dir),
            "recipe": cfg.recipe,
            "variant": cfg.variant,
            **self._summary_extra(),
            "scenario": self.params.name,
            "seed": cfg.seed,
            "episodes": self.episodes_done,
            "env_steps": self.env_steps,
            "updates": self.n_updates,
            "wall_s": self.wall_s,
            "collect_s": self.collect_s,
            "update_s": self.update_s,
            "train_score_last100": float(np.mean(list(self.recent)[-100:]))
            if self.recent else None,
        }
        write_text_atomic(self.run_dir / "summary.json", json.dumps(summary, indent=2))
        return {"summary": summary, "eval": result}
