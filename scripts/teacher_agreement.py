"""Where a student of the planner teacher departs from it: the research log's imitation-gap
diagnostic (docs/results_learning.md, "Session 17").

The student (anything ``scripts/policy_probe.py`` takes: a run folder, ``RUN:last``, ``RUN@q``)
drives every ``k``-th ``paper_grid`` scenario under a preset; at every step the planner teacher
(``dqfd.PLANNER_TEACHER``, its own seeded rollouts) is asked what it would do in the student's
state. Each decision (a live row in which ``safe_sequential`` or the pipelined pull-over
instructs somebody) is classed by what each of the two chose: ``nobody``, ``safe`` (the
``safe_sequential`` action), ``next`` (the rearmost instructable lane-0 vehicle, when it differs
from ``safe``) or ``other``; the table counts the pairs (rows: the student, columns: the
teacher), so the off-diagonal cells say whether the student waits where the teacher instructs
(slower) or instructs where it waits (riskier). For a run with a risk head a second table
classes its Q-network's own argmax in the same states (what the mask changed), and a last
table classes a second, independently seeded teacher against the first in the same states (how
consistent the teacher's labels are: the planner decides from 8 noisy rollouts).

    python scripts/teacher_agreement.py realistic 14 runs/s15/r_s0 runs/s15/r_s0@q
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_probe import policy, scenarios

from dqjl_marl import core
from dqjl_marl.policies.rules import to_central_action
from dqjl_marl.train.teachers import (
    demonstrator_actions,
    make_teacher,
    next_lane0_actions,
)

KINDS = ("nobody", "safe", "next", "other")


def kind(action: np.ndarray, safe: np.ndarray, nxt: np.ndarray, K: int) -> np.ndarray:
    """``(B,)`` index into :data:`KINDS` of each row's scalar action."""
    return np.select([action == K, action == safe, action == nxt], [0, 1, 2], 3)


def agreement(preset: str, which: str, spec: str) -> dict[str, np.ndarray]:
    """``(4, 4)`` decision counts (student kind x teacher kind) of ``spec`` (module docstring):
    ``{"student": ..., "q": ..., "teacher": ...}``: ``q`` its Q-network's argmax in the same
    states (zeros for a run without a risk head), ``teacher`` a second teacher's."""
    from dqjl_marl.train.qpolicy import QPolicy
    from dqjl_marl.train.risk_head import RiskMaskedQ

    params = core.load_preset(preset)
    state = scenarios(which, params)
    pol = policy(spec)
    pol.reset(state, params, seed=0)
    model = getattr(pol, "model", None)
    qpol = QPolicy(model.q, name="q") if isinstance(model, RiskMaskedQ) else None
    teacher = make_teacher("planner", np.random.default_rng(12345))
    K = state.n_slots
    second = make_teacher("planner", np.random.default_rng(54321))
    tables = {k: np.zeros((len(KINDS), len(KINDS)), dtype=np.int64)
              for k in ("student", "q", "teacher")}
    for _ in range(int(state.t_max.max()) + 1):
        live = ~(state.terminated | state.truncated)
        if not live.any():
            break
        instr = pol(state, params)
        safe, nxt = demonstrator_actions(state, params), next_lane0_actions(state)
        rows = live & ((safe != K) | (nxt != K))
        if rows.any():
            t = kind(teacher(state, params), safe, nxt, K)[rows]
            s = kind(to_central_action(state, instr), safe, nxt, K)[rows]
            np.add.at(tables["student"], (s, t), 1)
            if qpol is not None:
                np.add.at(tables["q"], (kind(qpol.actions(state), safe, nxt, K)[rows], t), 1)
            np.add.at(tables["teacher"], (kind(second(state, params), safe, nxt, K)[rows], t), 1)
        state, _ = core.step(state, instr, params)
    return tables


def show(label: str, table: np.ndarray) -> None:
    total = table.sum()
    print(f"{label}: {total} decisions, agreement {100 * np.trace(table) / total:.1f}%; rows: "
          "student, columns: teacher [% of all]")
    print("          " + "".join(f"{k:>9s}" for k in KINDS))
    for i, k in enumerate(KINDS):
        print(f"{k:>10s}" + "".join(f"{100 * c / total:9.2f}" for c in table[i]))
    waits = table[0, 1:].sum() / max(table[:, 1:].sum(), 1)
    hurries = table[1:, 0].sum() / max(table[:, 0].sum(), 1)
    print(f"  student waits where the teacher instructs: {100 * waits:.1f}% of the teacher's"
          f" instructions; instructs where it waits: {100 * hurries:.1f}% of its waits",
          flush=True)


def main(preset: str, which: str, specs: list[str]) -> None:
    for spec in specs:
        t0 = time.perf_counter()
        tables = agreement(preset, which, spec)
        print(f"== {spec} ({time.perf_counter() - t0:.0f} s)")
        show("masked student" if tables["q"].any() else "student", tables["student"])
        if tables["q"].any():
            show("its Q-network alone, same states", tables["q"])
        show("a second teacher (rows), same states", tables["teacher"])


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
