"""Moved to :mod:`dqjl_marl.suites` (below ``train``, which evaluates on suites); this name is
kept so that existing imports keep working."""

from dqjl_marl.suites import Suite, batch_state, load_suite, suite_path

__all__ = ["Suite", "batch_state", "load_suite", "suite_path"]
