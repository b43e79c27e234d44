"""Adapters to third-party MARL frameworks (optional dependencies, imported lazily).

- :mod:`dqjl_marl.integrations.benchmarl`: a BenchMARL task for the PettingZoo env ``dqjl_v0``.
"""
