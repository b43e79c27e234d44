"""dqjl_marl: dynamic queue-jump lanes for emergency vehicles (Su, Shi, Jin, Chow, TRB 2021).

Subpackages: ``core`` (numpy simulator), ``policies`` (rule-based), ``envs`` (Gymnasium,
PettingZoo, TorchRL), ``train``, ``sumo``, ``experiments``, ``report``. Importing this package
imports nothing heavy; ``import dqjl_marl.envs`` registers ``dqjl/Central-v0`` with Gymnasium.
"""

__version__ = "0.1.0"
