"""Trained centralized Q-networks as core-state policies (numpy in, numpy out).

``load_policy(run_dir)`` gives a :class:`dqjl_marl.policies.Policy` that evaluation, the SUMO
harness and ``dqjl yield-indicator`` use like the rule-based ones: ``policy(state, params)`` ->
``(B, K)`` bool instructions, at most one vehicle per step (the paper's centralized action, the
masked argmax of the Q-values). torch is imported only when a policy is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl.core.dynamics import central_instructions
from dqjl_marl.core.observation import action_mask, central
from dqjl_marl.core.params import Params
from dqjl_marl.core.state import State
from dqjl_marl.policies.rules import Policy

CHECKPOINTS = ("best", "last")


class QPolicy(Policy):
    """Greedy masked policy of a Q-network.

    Args:
        model: a :class:`~dqjl_marl.train.networks.QNetwork` (``(B, K, 6) -> (B, K + 1)``).
        name: shown in tables, e.g. ``ddqn@<run-folder>``.
    """

    def __init__(self, model: Any, name: str = "qnet") -> None:
        self.model = model.eval()
        self.name = name
        self.n_slots = int(model.n_slots)

    def actions(self, state: State) -> np.ndarray:
        """``(B,)`` centralized actions (``K`` = instruct nobody)."""
        import torch

        if state.n_slots != self.n_slots:
            raise ValueError(
                f"policy {self.name} was trained with K = {self.n_slots} slots; "
                f"the state has {state.n_slots}"
            )
        with torch.no_grad():
            q = self.model(torch.from_numpy(central(state)))
            mask = torch.from_numpy(action_mask(state))
            q = torch.where(mask, q, torch.finfo(q.dtype).min)
            return q.argmax(-1).numpy()

    def __call__(self, state: State, params: Params) -> np.ndarray:
        return central_instructions(state, self.actions(state))


def load_model(run_dir: str | Path, checkpoint: str = "best"):
    """``(model, config, params)`` of a run folder's checkpoint ``best`` or ``last``."""
    import torch

    from dqjl_marl.train import checkpoint as ckpt
    from dqjl_marl.train.central_dqn import load_run_config, scenario_params
    from dqjl_marl.train.variants import get_variant

    run_dir = Path(run_dir)
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r} is invalid; valid: {', '.join(CHECKPOINTS)}")
    if not run_dir.is_dir():
        raise ValueError(f"run folder not found: {run_dir}")
    cfg = load_run_config(run_dir)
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
    from dqjl_marl.config import read_yaml
    from dqjl_marl.train.marl_config import is_marl_mapping

    cfg_file = Path(run_dir) / "config.yaml"
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r} is invalid; valid: {', '.join(CHECKPOINTS)}")
    if cfg_file.is_file() and is_marl_mapping(read_yaml(cfg_file)):
        from dqjl_marl.train.marl import load_marl_policy

        return load_marl_policy(run_dir, checkpoint)
    model, cfg, _ = load_model(run_dir, checkpoint)
    return QPolicy(model, name=f"{cfg.variant}@{Path(run_dir).name}")
