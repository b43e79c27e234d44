"""Final evaluation of a trained model on a fixed suite against ``siren`` and ``none``."""

from __future__ import annotations

from typing import Any

import numpy as np

from dqjl_marl import core
from dqjl_marl.core.params import Params
from dqjl_marl.policies import make_policy, rollout
from dqjl_marl.suites import load_suite
from dqjl_marl.train.qpolicy import QPolicy

EVAL_METRICS = ("return", "clear_time", "emv_passing_time", "collided")
"""Reported per policy with mean, 95% CI half-width and count (``collided``: the collision rate;
``clear_time`` over the episodes that cleared lane 0)."""


def summarize(metrics: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    out = {}
    for key in EVAL_METRICS:
        mean, ci, n = core.mean_ci(np.asarray(metrics[key], dtype=np.float64))
        out[key] = {"mean": mean, "ci95": ci, "n": n}
    return out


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
            red, ci, k = core.paired_reduction(per["siren"]["emv_passing_time"],
                                               m["emv_passing_time"])
            result["policies"][name]["emv_time_reduction_vs_siren_pct"] = {
                "mean": red, "ci95": ci, "n": k}
    return result


def evaluate_model(model: Any, params: Params, suite_name: str, n: int, name: str):
    """The greedy masked policy of ``model`` against ``siren`` and ``none``."""
    pols = [QPolicy(model, name=name), make_policy("siren"), make_policy("none")]
    out = evaluate_policies(params, pols, suite_name, n)
    out["model"] = name
    return out


def _cell(d: dict[str, float], digits: int = 1) -> str:
    return core.format_mean_ci(d["mean"], d["ci95"], digits, missing="n/a")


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
        red = s.get("emv_time_reduction_vs_siren_pct")
        lines.append(
            f"| {name} | {_cell(s['return'])} | {_cell(s['clear_time'], 2)} | "
            f"{_cell(s['emv_passing_time'], 2)} | {_cell(s['collided'], 3)} | "
            f"{_cell(red, 1) if red else 'n/a'} |"
        )
    return "\n".join(lines)
