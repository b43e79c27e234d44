"""Research probe: how far would a perfect risk head move the collision / EMV frontier of a
``distill_central`` run's Q-network? (docs/results_learning.md, research log, "Session 13".)

Not a controller: the run's Q-values choose, and the planner teacher's own rollouts (the ones
its risk labels come from: the action, then ``safe_sequential`` for the horizon; ``SAMPLES``
fresh rollouts per check, from the judge's own generator) veto the greedy action while its
collision share exceeds ``TAU``; then the next-best valid action is checked, up to ``TRIES``
actions, and after that nobody is told. It is the mask a risk head that had learned the
teacher's risk exactly would give, so its frontier bounds what any better risk head gains.

    python scripts/oracle_mask.py RUN SCENARIOS TAU[,TAU...] [SAMPLES=64] [TRIES=3] [--no-own]

``SCENARIOS`` as in ``scripts/policy_probe.py``; the run's own masked network at each ``TAU``
is reported on the same scenarios first (unless ``--no-own``), then the oracle-masked
Q-network.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from dqjl_marl import core
from dqjl_marl.core.observation import action_mask, learner_observation
from dqjl_marl.policies import rollout
from dqjl_marl.policies.planner import Planner
from dqjl_marl.policies.rules import Policy
from dqjl_marl.train import dqfd
from dqjl_marl.train.resolve import resolve_policy

sys.path.insert(0, str(Path(__file__).parent))
from policy_probe import policy, report, scenarios


class OracleMasked(Policy):
    """The Q-network's greedy valid action, vetoed by the teacher's rollouts (module
    docstring)."""

    def __init__(self, q, tau: float, samples: int, tries: int) -> None:
        self.q, self.tau, self.samples, self.tries = q.eval(), tau, samples, tries
        self.observe = learner_observation(getattr(q, "observation", "central"))[0]
        self.judge = Planner(**dqfd.PLANNER_TEACHER, seed=1)
        self.name = f"oracle@{tau}"
        self.vetoes = self.checks = 0

    def reset(self, state, params, seed=None) -> None:
        self.judge.reset(state, params, seed=1 if seed is None else seed + 1)

    def __call__(self, state, params):
        K = state.n_slots
        with torch.no_grad():
            q = self.q(torch.from_numpy(self.observe(state))).numpy()
        q = np.where(action_mask(state), q, -np.inf)
        order = np.argsort(-q, axis=1, kind="stable")
        act = np.full(state.batch_size, K)
        todo = ~state.done
        for t in range(self.tries):
            a = order[:, t]
            ask = todo & (a != K) & np.isfinite(q[np.arange(len(a)), a])
            todo &= ask  # the others: nobody next (or no valid action left), so nobody
            if not todo.any():
                break
            rows = np.nonzero(todo)[0]
            instr = np.zeros((rows.size, K), dtype=bool)
            instr[np.arange(rows.size), a[rows]] = True
            risk = self.judge.collision_hits(state, params, rows, instr, self.samples).mean(1)
            self.checks += rows.size
            ok = risk <= self.tau
            self.vetoes += int((~ok).sum())
            act[rows[ok]] = a[rows[ok]]
            todo[rows[ok]] = False
        return core.central_instructions(state, act)


def main(run: str, which: str, taus: str, samples: int, tries: int,
         own: bool = True) -> None:
    torch.set_num_threads(1)
    params = core.load_preset("realistic")
    state = scenarios(which, params)
    _, siren, _ = rollout(params, resolve_policy("siren"), state, seed=0)
    for tau in [float(x) for x in taus.split(",")]:
        if own:
            report(f"{run} own head tau {tau:.3f}", policy(f"{run}@tau={tau}"), params, state,
                   siren)
        pol = OracleMasked(policy(run).model.q, tau, samples, tries)
        report(f"{run} oracle mask tau {tau:.3f} ({samples} rollouts, {tries} tries)", pol,
               params, state, siren)
        print(f"  oracle: {pol.checks} checks, {pol.vetoes} vetoes", flush=True)


if __name__ == "__main__":
    a = [x for x in sys.argv[1:] if x != "--no-own"]
    main(a[0], a[1], a[2], int(a[3]) if len(a) > 3 else 64, int(a[4]) if len(a) > 4 else 3,
         "--no-own" not in sys.argv)
