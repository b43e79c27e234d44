"""Numpy-only rule-based policies over the batched core state (SPEC 8).

Never imports torch, gymnasium, pettingzoo, traci or matplotlib.
"""

from __future__ import annotations

from dqjl_marl.policies.rollout import Trajectory, rollout
from dqjl_marl.policies.rules import (
    REGISTRY,
    AllNow,
    NonePolicy,
    Policy,
    RandomPolicy,
    Siren,
    make_policy,
    register,
    to_central_action,
)

__all__ = [
    "REGISTRY",
    "AllNow",
    "NonePolicy",
    "Policy",
    "RandomPolicy",
    "Siren",
    "Trajectory",
    "make_policy",
    "register",
    "rollout",
    "to_central_action",
]
