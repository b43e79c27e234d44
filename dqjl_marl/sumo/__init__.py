"""SUMO validation of the DQJL model (docs/model.md §11): the only package that imports SUMO.

``traci``, ``libsumo`` and ``sumolib`` come from the PyPI packages (``eclipse-sumo`` ships the
``sumo`` and ``netconvert`` binaries under ``sumo.SUMO_HOME``); they are imported lazily inside
the functions of this package, so ``import dqjl_marl.sumo`` works without them and a missing
SUMO is a clear :class:`SumoNotAvailable` error on first use.

Modules:
    network: builds the approach / study / exit network with ``netconvert`` into a cache.
    harness: one SUMO episode from a core scenario row, returning ``core.METRICS`` names.
    systems: ``none``, ``siren``, ``rl_replay``, ``rl_closed_loop``, ``bluelight``.
"""

from __future__ import annotations

from dqjl_marl.sumo.network import SumoNotAvailable, build_network, sumo_binary, sumo_version

__all__ = ["SumoNotAvailable", "build_network", "sumo_binary", "sumo_version"]
