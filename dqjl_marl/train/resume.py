"""Resuming a run folder, for every trainer: which config keys a resume may change, the check of
the folder's ``config.yaml`` against the checkpoint's, and :func:`resume_with`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dqjl_marl.config import ConfigError, from_mapping, override, to_dict
from dqjl_marl.folder_lock import lock_folder
from dqjl_marl.runs import read_run_config, with_legacy_defaults
from dqjl_marl.runs import write_atomic as write_text_atomic
from dqjl_marl.train import checkpoint as ckpt

RESUME_OVERRIDABLE = ("episodes", "progress", "eval_episodes", "logger", "threads",
                      "risk_rounds", "q_refit_steps", "q_refit_batch", "risk_ensemble")
"""Config keys a resumed run may change (``dqjl train --resume RUN episodes=4000``), as an
override or by an edit of the run's ``config.yaml``; any other change is an error
(``risk_rounds``, ``risk_ensemble``, ``q_refit_*``: the learning recipe's stages after training,
:mod:`~dqjl_marl.train.risk_rounds`, :mod:`~dqjl_marl.train.q_refit`)."""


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
    stored = from_mapping(schema, with_legacy_defaults(schema, stored_data),
                          source=f"{last} (the config it was trained with)")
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
    # (a batched trainer may end past its own budget: only a changed budget is checked)
    if cfg.episodes != stored.episodes and cfg.episodes < done:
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


def resume_with(trainer: type, schema: type, run_dir: Path,
                overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """:func:`prepare_resume`, then ``trainer(cfg, run_dir, resume=...).run()``, holding the
    run folder's lock throughout (every trainer's ``resume``)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.yaml").is_file():
        raise ValueError(f"{run_dir} is not a training run folder (no config.yaml)")
    with lock_folder(run_dir, "run folder"):
        cfg, has_ckpt = prepare_resume(run_dir, schema, trainer.CHECKPOINT_FORMAT, overrides)
        return trainer(cfg, run_dir, resume=has_ckpt).run()
