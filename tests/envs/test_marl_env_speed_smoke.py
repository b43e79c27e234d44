"""``benchmarks/marl_env_speed.py`` runs end to end (``--quick``; no numbers checked)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "marl_env_speed.py"


def test_marl_env_speed_smoke():
    spec = importlib.util.spec_from_file_location("marl_env_speed", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(["--quick"])
    assert set(res["env"]) >= {"batched_B1", "batched_B8", "pettingzoo_wrapper"}
    assert set(res["learners"]) == set(mod.LEARNERS)
    for r in res["learners"].values():
        assert r["batched"]["collect_frames_per_s"] > 0 and r["pettingzoo"]["env_steps"] > 0
    assert res["vector"]["vector"] > 0 and res["vector"]["core"] > 0
