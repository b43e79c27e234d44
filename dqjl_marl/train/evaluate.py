"""Final evaluation of a trained model on a fixed suite against ``siren`` and ``none``
(``eval.json``).

Its records are those of ``dqjl evaluate``'s ``summary.json``: ``{"mean", "ci", "n"}`` per
metric (:func:`dqjl_marl.runs.stat_record`) and the paired EMV reduction against siren under
:data:`dqjl_marl.runs.REDUCTION_KEY` (:func:`dqjl_marl.runs.reduction_record`). It rolls the
first ``n`` scenarios out in one batch, in-process, on the run's own training model (which
may carry ``env_overrides``), rather than through :func:`dqjl_marl.experiments.evaluate.evaluate`
(sharded worker processes over a suite's preset, a layer above this one); ``dqjl evaluate RUN``
gives the per-scenario rows. Files written before the records were unified (``ci95``,
``emv_time_reduction_vs_siren_pct``) are read in this form by :func:`dqjl_marl.runs.read_eval`."""

from __future__ import annotations

from typing import Any

import numpy as np

from dqjl_marl import core
from dqjl_marl.core.params import Params
from dqjl_marl.policies import make_policy, rollout
from dqjl_marl.runs import REDUCTION_KEY, reduction_record, stat_record
from dqjl_marl.suites import load_suite
from dqjl_marl.train.qpolicy import QPolicy

EVAL_METRICS = ("return", "clear_time", "emv_passing_time", "collided")
"""Reported per policy with mean, 95% CI half-width and count (``collided``: the collision rate;
``clear_time`` over the episodes that cleared lane 0)."""


def summarize(metrics: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    return {key: stat_record(np.asarray(metrics[key], dtype=np.float64)) for key in EVAL_METRICS}


def evaluate_policies(
    params: Params, policies: list[Any], suite_name: str, n: int
) -> dict[str, Any]:
    """Roll every policy out on the same first ``n`` scenarios of the suite (with ``params``)."""
    suite = load_suite(suite_name)
    n = min(n, len(suite))
    state = suite.build(np.arange(n), params=params)
    result: dict[str, Any] = {"suite": suite.name, "scenario": params.name, "n": n,
                              "policies": {}}
    per: dict[str, dict[str, np.ndarray]] = {}
    for pol in policies:
        _, m, _ = rollout(params, pol, state, seed=0)
        per[pol.name] = m
        result["policies"][pol.name] = summarize(m)
    if "siren" in per:
        for name, m in per.items():
            result["policies"][name][REDUCTION_KEY] = reduction_record(
                per["siren"]["emv_passing_time"], m["emv_passing_time"])
    return result


def evaluate_model(model: Any, params: Params, suite_name: str, n: int, name: str):
    """The greedy masked policy of ``model`` against ``siren`` and ``none``."""
    pols = [QPolicy(model, name=name), make_policy("siren"), make_policy("none")]
    out = evaluate_policies(params, pols, suite_name, n)
    out["model"] = name
    return out


def _cell(d: dict[str, float] | None, digits: int = 1) -> str:
    return core.format_mean_ci(d["mean"], d["ci"], digits, missing="n/a") if d else "n/a"


def format_table(result: dict[str, Any]) -> str:
    """A Markdown table of :func:`evaluate_policies` output."""
    lines = [
        f"Final evaluation: {result['n']} scenarios of suite {result['suite']!r} "
        f"(dynamics: {result['scenario']}), mean ± 95% CI",
        "",
        "| policy | return | clear time [s] | EMV passing time [s] | collision rate | "
        "EMV time vs siren [%] |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in result["policies"].items():
        lines.append(
            f"| {name} | {_cell(s['return'])} | {_cell(s['clear_time'], 2)} | "
            f"{_cell(s['emv_passing_time'], 2)} | {_cell(s['collided'], 3)} | "
            f"{_cell(s.get(REDUCTION_KEY), 1)} |"
        )
    return "\n".join(lines)
