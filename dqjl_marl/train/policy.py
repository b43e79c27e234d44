"""Trained runs as core-state policies (the resolver of names and folders: :mod:`.resolve`).

``load_policy(run_dir)`` gives a :class:`~dqjl_marl.policies.Policy` that evaluation, the SUMO
harness and ``dqjl yield-indicator`` use like the rule-based ones: ``policy(state, params)`` ->
``(B, K)`` bool instructions (a centralized run: at most one vehicle per step, the masked argmax
of the Q-values). torch is imported only when a policy is built.
"""

from __future__ import annotations

from pathlib import Path

from dqjl_marl.policies.rules import Policy
from dqjl_marl.train.qpolicy import QPolicy
from dqjl_marl.train.registry import CHECKPOINTS

__all__ = ["CHECKPOINTS", "QPolicy", "load_model", "load_policy"]


def load_model(run_dir: str | Path, checkpoint: str = "best"):
    """``(model, config, params)`` of a DQN-family run folder's checkpoint ``best`` or
    ``last``."""
    from dqjl_marl.train.central_dqn import load_model as load_dqn_model

    run_dir = Path(run_dir)
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r} is invalid; valid: {', '.join(CHECKPOINTS)}")
    if not run_dir.is_dir():
        raise ValueError(f"run folder not found: {run_dir}")
    return load_dqn_model(run_dir, checkpoint)


def load_policy(run_dir: str | Path, checkpoint: str = "best") -> Policy:
    """The greedy policy of a training run, as its algorithm loads it
    (:func:`dqjl_marl.train.registry.load_policy`): a DQN-family or ``dqfd`` run gives a
    :class:`QPolicy` (``<variant>@<run-folder>``, ``<recipe>_dqfd@...``), a multi-agent run a
    :class:`dqjl_marl.train.marl_common.MarlPolicy` (per-agent observations from the core State,
    the shared network, the yield mask; ``<learner>@...``), a ``marl_dqfd`` run an
    :class:`~dqjl_marl.train.agent_networks.AgentQPolicy`.

    Args:
        run_dir: a folder written by ``dqjl train``.
        checkpoint: ``best`` (default) or ``last``.
    """
    from dqjl_marl.train.registry import load_policy as load

    return load(run_dir, checkpoint)
