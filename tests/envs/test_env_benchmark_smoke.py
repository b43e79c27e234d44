"""``benchmarks/core_throughput.py`` runs end to end (tiny durations; no numbers checked)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "core_throughput.py"


def test_core_throughput_smoke(capsys):
    spec = importlib.util.spec_from_file_location("core_throughput", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    result = mod.main(["--seconds", "0.02", "--warmup", "0", "--batch", "1", "8"])
    figures = result["figures"]
    assert set(figures) == {
        "core_B1",
        "core_B8",
        "gym_raw",
        "gym_raw_no_emv_completion",
        "gym_make",
        "pettingzoo_parallel",
    }
    assert all(v > 0 for v in figures.values())
    assert capsys.readouterr().out.strip().splitlines()[-1].startswith("{")
