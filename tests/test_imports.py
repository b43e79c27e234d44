"""The numpy core, the policies and the suites stay free of heavy dependencies."""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("torch", "gymnasium", "pettingzoo", "traci", "libsumo", "sumolib", "matplotlib",
         "tensordict", "torchrl")


def _loaded_after(statement: str) -> list[str]:
    code = (
        f"import sys\n{statement}\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return [m for m in out.stdout.strip().split(",") if m]


@pytest.mark.parametrize(
    "statement",
    [
        "import dqjl_marl",
        "import dqjl_marl.core, dqjl_marl.policies, dqjl_marl.experiments.suites",
        "import dqjl_marl.config",
    ],
)
def test_no_heavy_imports(statement):
    assert _loaded_after(statement) == []


def test_core_usable_after_light_import():
    code = (
        "from dqjl_marl import core, policies\n"
        "p = core.make_params('paper')\n"
        "s = core.sample(p, core.keys_from_seeds([0, 1]), n=5, v_b=5.0)\n"
        "f, m, _ = policies.rollout(p, policies.make_policy('siren'), s)\n"
        "import sys\n"
        f"assert not any(k in sys.modules for k in {HEAVY!r})\n"
        "print(int(f.done.all()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "1"
