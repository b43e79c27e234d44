"""Numpy-only rule-based policies over the batched core state (docs/model.md §8).

Never imports torch, gymnasium, pettingzoo, traci or matplotlib.
"""

from __future__ import annotations

from dqjl_marl.policies.planner import Planner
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
from dqjl_marl.policies.safe_sequential import SafeSequential, safe_instructions
from dqjl_marl.policies.shield import Shield, make_shield

register("safe_sequential", SafeSequential)
register("planner", Planner)

__all__ = [
    "REGISTRY",
    "AllNow",
    "NonePolicy",
    "Planner",
    "Policy",
    "RandomPolicy",
    "SafeSequential",
    "Shield",
    "Siren",
    "Trajectory",
    "make_policy",
    "make_shield",
    "register",
    "rollout",
    "safe_instructions",
    "to_central_action",
]
