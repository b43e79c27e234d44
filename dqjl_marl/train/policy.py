"""Trained runs as core-state policies (the resolver of names and folders: :mod:`.resolve`).

``load_policy(run_dir)`` gives a :class:`~dqjl_marl.policies.Policy` that evaluation, the SUMO
harness and ``dqjl yield-indicator`` use like the rule-based ones: ``policy(state, params)`` ->
``(B, K)`` bool instructions, at most one vehicle per step (the paper's centralized action, the
masked argmax of the Q-values). torch is imported only when a policy is built.
"""

from __future__ import annotations

from pathlib import Path

from dqjl_marl.config import read_yaml
from dqjl_marl.policies.rules import Policy
from dqjl_marl.runs import is_marl_run, read_run_config, scenario_params
from dqjl_marl.train.qpolicy import QPolicy

__all__ = ["CHECKPOINTS", "QPolicy", "load_model", "load_policy"]

CHECKPOINTS = ("best", "last")


def load_model(run_dir: str | Path, checkpoint: str = "best"):
    """``(model, config, params)`` of a run folder's checkpoint ``best`` or ``last``."""
    import torch

    from dqjl_marl.train import checkpoint as ckpt
    from dqjl_marl.train.config import TrainConfig
    from dqjl_marl.train.variants import get_variant

    run_dir = Path(run_dir)
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r} is invalid; valid: {', '.join(CHECKPOINTS)}")
    if not run_dir.is_dir():
        raise ValueError(f"run folder not found: {run_dir}")
    cfg = read_run_config(run_dir, TrainConfig)
    path = run_dir / "checkpoints" / f"{checkpoint}.pt"
    data = ckpt.load(path)
    params = scenario_params(cfg.scenario, cfg.env_overrides)
    torch.set_num_threads(cfg.threads)
    model = get_variant(cfg.variant).network(params, cfg.hidden)
    try:
        model.load_state_dict(data["model"])
    except (KeyError, RuntimeError) as exc:
        raise ckpt.CheckpointError(f"{path}: model does not match the run's config ({exc})") \
            from None
    return model.eval(), cfg, params


def load_policy(run_dir: str | Path, checkpoint: str = "best") -> Policy:
    """The greedy policy of a training run, named ``<variant>@<run-folder>``.

    A multi-agent run (its config has a ``learner`` key) gives a
    :class:`dqjl_marl.train.marl.MarlPolicy` (per-agent observations from the core State, the
    shared network, the yield mask); a centralized one a :class:`QPolicy`.

    Args:
        run_dir: a folder written by ``dqjl train``.
        checkpoint: ``best`` (default) or ``last``.
    """
    cfg_file = Path(run_dir) / "config.yaml"
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r} is invalid; valid: {', '.join(CHECKPOINTS)}")
    if cfg_file.is_file() and is_marl_run(run_dir):
        from dqjl_marl.train.marl import load_marl_policy

        return load_marl_policy(run_dir, checkpoint)
    if cfg_file.is_file() and read_yaml(cfg_file).get("algorithm") == "marl_dqfd":
        from dqjl_marl.train.marl_dqfd import load_policy as load_marl_dqfd_policy

        return load_marl_dqfd_policy(run_dir, checkpoint)
    if cfg_file.is_file() and read_yaml(cfg_file).get("algorithm") == "dqfd":
        from dqjl_marl.train.dqfd import load_model as load_dqfd_model

        model, cfg, _ = load_dqfd_model(run_dir, checkpoint)
        return QPolicy(model, name=f"{cfg.recipe}_{cfg.variant}@{Path(run_dir).name}")
    model, cfg, _ = load_model(run_dir, checkpoint)
    return QPolicy(model, name=f"{cfg.variant}@{Path(run_dir).name}")
