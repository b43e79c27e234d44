"""Policies on every k-th ``paper_grid`` scenario under a preset (docs/results_learning.md,
research log): mean return, collision rate, EMV passing time (over the episodes in which the
EMV gets through), the share of episodes in which it does, and the paired reduction of the EMV
passing time against siren on the same scenarios (over the episodes in which both get through,
as ``dqjl evaluate``'s "vs siren").

    python scripts/policy_probe.py realistic 14 safe_sequential siren planner:belief=reported
    python scripts/policy_probe.py realistic 14 runs/ft/r_s0_a:last
    python scripts/policy_probe.py realistic heldout:500 RUN RUN@tau=0.2 RUN@q

The scenarios: every ``k``-th ``paper_grid`` one (an integer), or ``SUITE:N``, the first ``N``
of a suite. A spec is anything ``dqjl evaluate -p`` takes (a registry name with options, or a
run folder; ``RUN:last`` picks the run's ``last`` checkpoint); for a run with a risk head
(``risk_head: true``), ``@tau=X`` evaluates its network with the risk threshold ``X`` and
``@q`` its Q-network without the risk head (the ablation on the same weights), ``@bias=X`` its
Q-network with ``X`` taken off the nobody action's value (the mask, if any, still applies).
``ens:RUN+RUN+...`` (risk-head runs) is their ensemble: the mean of the Q-values, masked where
the mean predicted collision probability exceeds ``tau`` (the first run's, or ``@tau=X``); a
probe of whether the heads' seed-to-seed noise sets the collision / EMV frontier, not a shipped
policy; ``ensq:`` averages the Q-values only (masked by the first run's risk head), ``ensr:``
the risks only (the first run's Q-values), to tell which half of the ensemble moves the
frontier.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.policies import rollout
from dqjl_marl.suites import load_suite
from dqjl_marl.train.resolve import resolve_policy


def scenarios(which: str, params):
    """Every k-th ``paper_grid`` scenario (``which`` an integer) or the first N of a suite
    (``SUITE:N``)."""
    name, _, n = which.rpartition(":")
    if not name:
        suite = load_suite("paper_grid")
        return suite.build(np.arange(0, len(suite), int(which)), params=params)
    suite = load_suite(name)
    return suite.build(np.arange(min(int(n), len(suite))), params=params)


class _Mean(torch.nn.Module):
    """The mean of several networks' outputs; with ``logit`` the logit of their mean
    sigmoid (the mean predicted probability)."""

    def __init__(self, parts: list, logit: bool) -> None:
        super().__init__()
        self.parts, self.logit = torch.nn.ModuleList(parts), logit
        self.n_slots = parts[0].n_slots
        self.observation = getattr(parts[0], "observation", "central")

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = torch.stack([p(obs) for p in self.parts])
        return torch.logit(torch.sigmoid(out).mean(0), eps=1e-7) if self.logit else out.mean(0)


def ensemble(runs: list[str], part: str = "both"):
    """``ens:RUN+RUN+...``: the risk-masked mean of the runs' networks (module docstring);
    ``part`` ``q`` (``ensq:``) averages the Q-values only (the first run's risk head masks),
    ``risk`` (``ensr:``) the predicted risks only (the first run's Q-values)."""
    from dqjl_marl.train.qpolicy import QPolicy
    from dqjl_marl.train.risk_head import RiskMaskedQ

    models = [getattr(_load(r), "model", None) for r in runs]
    if not all(isinstance(m, RiskMaskedQ) for m in models):
        raise SystemExit(f"ens: {'+'.join(runs)}: every run must have a risk head "
                         "(risk_head: true)")
    q = _Mean([m.q for m in models], False) if part != "risk" else models[0].q
    risk = _Mean([m.risk for m in models], True) if part != "q" else models[0].risk
    return QPolicy(RiskMaskedQ(q, risk, models[0].tau), name="ens")


def _load(spec: str):
    """A registry policy or a run folder's ``best`` (``RUN:last``: its ``last``)."""
    if spec.endswith(":last") and Path(spec[:-5]).is_dir():
        return resolve_policy(spec[:-5] + ":checkpoint=last")
    return resolve_policy(spec)


ENSEMBLES = {"ens": "both", "ensq": "q", "ensr": "risk"}


def policy(spec: str):
    """A policy from a spec (see the module docstring)."""
    from dqjl_marl.train.qpolicy import QPolicy

    spec, _, variant = spec.partition("@")
    head, _, members = spec.partition(":")
    if head in ENSEMBLES:
        pol = ensemble(members.split("+"), ENSEMBLES[head])
    else:
        pol = _load(spec)
    if variant == "q":
        return QPolicy(pol.model.q, name=pol.name + "@q")
    if variant.startswith("tau="):
        pol.model.tau = float(variant[4:])
    elif variant.startswith("bias="):
        from distill_probe import _NobodyBias  # adds its delta to nobody's value

        if hasattr(pol.model, "q"):
            pol.model.q = _NobodyBias(pol.model.q, -float(variant[5:]))
        else:
            pol = QPolicy(_NobodyBias(pol.model, -float(variant[5:])), name=pol.name)
    elif variant:
        raise SystemExit(f"spec suffix @{variant} is invalid; valid: @q, @tau=X, @bias=X")
    return pol


def main(preset: str, which: str, specs: list[str]) -> None:
    params = core.load_preset(preset)
    state = scenarios(which, params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    for spec in specs:
        report(f"{spec:55s}", policy(spec), params, state, siren)


def report(label: str, pol, params, state, siren):
    """Roll ``pol`` out on ``state``, print one line of the probe's columns (``siren``: the
    siren metrics of the same scenarios) and return the final state and the metrics."""
    t = time.perf_counter()
    final, m, _ = rollout(params, pol, state, seed=0)
    e = m["emv_passing_time"]
    red, ci, n = core.paired_reduction(siren["emv_passing_time"], e)
    print(f"{label} return {m['return'].mean():8.1f}  collisions "
          f"{100 * m['collided'].mean():5.1f}%  EMV {np.nanmean(e):6.2f} s  passes "
          f"{100 * np.isfinite(e).mean():5.1f}%  vs siren {red:+5.1f} ± {ci:.1f}% (n = {n})"
          f"  ({time.perf_counter() - t:.0f} s)", flush=True)
    return final, m


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
