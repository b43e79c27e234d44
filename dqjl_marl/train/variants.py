"""The DQN family in one registry (docs/model.md §10): a loss flag and a network class per variant.

``dqn``: plain DQN; ``ddqn``: Double DQN (TorchRL ``DQNLoss(double_dqn=True)``, the online
network picks the next action and the target network values it); ``dueling``: the dueling
network; ``d3qn``: both. The CLI, the recipes (``configs/train/*_<variant>.yaml``) and the
parametrised tests all read :data:`VARIANTS`.
"""

from __future__ import annotations

from dataclasses import dataclass

from dqjl_marl.train.networks import DuelingQNetwork, QNetwork


@dataclass(frozen=True)
class Variant:
    """One member of the DQN family."""

    name: str
    double: bool
    """Double DQN target (online argmax, target value)."""
    network: type[QNetwork]
    """Network class (``QNetwork`` or ``DuelingQNetwork``)."""
    label: str
    """Name in figures and tables."""


VARIANTS: dict[str, Variant] = {
    "dqn": Variant("dqn", False, QNetwork, "DQN"),
    "ddqn": Variant("ddqn", True, QNetwork, "Double DQN"),
    "dueling": Variant("dueling", False, DuelingQNetwork, "Dueling DQN"),
    "d3qn": Variant("d3qn", True, DuelingQNetwork, "Double Dueling DQN (3DQN)"),
}


def get_variant(name: str) -> Variant:
    """The variant ``name``; an unknown name is a ValueError listing the valid ones."""
    try:
        return VARIANTS[name]
    except KeyError:
        raise ValueError(
            f"unknown variant {name!r}; valid: {', '.join(VARIANTS)}"
        ) from None
