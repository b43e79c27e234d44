"""The yield time indicator ``T*`` (docs/model.md §10): roll the greedy policy out on one
scenario."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from dqjl_marl import core
from dqjl_marl.core.metrics import row
from dqjl_marl.policies import rollout


def _clean(v: Any) -> Any:
    if isinstance(v, float) and math.isnan(v):
        return None
    return v


def yield_indicator(
    run_dir: str | Path,
    n: int | None = 12,
    v_b: float | None = 5.0,
    seed: int = 0,
    scenario_file: str | Path | None = None,
    scenario_index: int = 0,
    checkpoint: str = "best",
) -> dict[str, Any]:
    """``T*`` of the run's greedy policy on a scenario (random with ``n``, ``v_b``, ``seed``, or
    scenario ``scenario_index`` of ``scenario_file``), one entry per vehicle in slot order.

    Returns a JSON-safe dict: ``policy``, ``scenario`` (exact description), ``dt``, ``T_star``
    (instruction step per vehicle, -1 if never), ``vehicles`` (slot, lane, x, length,
    instruction_step, instruction_time_s) and ``metrics`` (docs/model.md §7; NaN as null).
    """
    from dqjl_marl.train.policy import QPolicy, load_model

    model, cfg, params = load_model(run_dir, checkpoint)
    policy = QPolicy(model, name=f"{cfg.variant}@{Path(run_dir).name}")
    keys = core.keys_from_seeds([seed])
    if scenario_file is not None:
        state = core.exact(params, core.load_scenario(scenario_file, scenario_index), keys=keys)
    else:
        state = core.sample(params, keys, n=n, v_b=v_b)
    final, metrics, _ = rollout(params, policy, state, seed=seed)
    m = state.real[0]
    steps = final.instructed_at[0, m].astype(int)
    vehicles = [
        {
            "slot": int(i),
            "lane": int(state.lane[0, i]),
            "x": float(state.x[0, i]),
            "length": float(state.length[0, i]),
            "instruction_step": int(final.instructed_at[0, i]),
            "instruction_time_s": float(final.instructed_at[0, i] * params.dt)
            if final.instructed_at[0, i] >= 0 else -1,
        }
        for i in np.flatnonzero(m)
    ]
    return {
        "policy": policy.name,
        "run": str(run_dir),
        "checkpoint": checkpoint,
        "scenario_preset": params.name,
        "seed": seed,
        "scenario": core.to_exact(state, 0),
        "dt": params.dt,
        "T_star": steps.tolist(),
        "vehicles": vehicles,
        "metrics": {k: _clean(v) for k, v in row(metrics, 0).items()},
    }
