"""Registration of ``dqjl/Central-v0``; what ``dqjl_marl`` and ``dqjl_marl.envs`` import."""

from __future__ import annotations

import json
import subprocess
import sys


def fresh(code: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_dqjl_marl_is_light():
    got = fresh(
        "import sys, json, dqjl_marl\n"
        "print(json.dumps([m for m in ('gymnasium', 'pettingzoo', 'torch', 'matplotlib')"
        " if m in sys.modules]))"
    )
    assert got == []


def test_import_envs_registers_without_pettingzoo_or_matplotlib():
    got = fresh(
        "import sys, json, gymnasium as gym, dqjl_marl.envs\n"
        "heavy = [m for m in ('pettingzoo', 'torch', 'matplotlib') if m in sys.modules]\n"
        "print(json.dumps({'heavy': heavy, 'registered': 'dqjl/Central-v0' in gym.registry}))"
    )
    assert got == {"heavy": [], "registered": True}


def test_make_with_module_prefix_in_fresh_interpreter():
    got = fresh(
        "import json, gymnasium as gym\n"
        "env = gym.make('dqjl_marl.envs:dqjl/Central-v0', max_vehicles=8, n_max=8)\n"
        "obs, info = env.reset(seed=0)\n"
        "print(json.dumps(list(obs.shape)))"
    )
    assert got == [8, 6]


def test_lazy_attributes():
    import dqjl_marl.envs as envs

    assert envs.CentralEnv.__name__ == "CentralEnv"
    assert envs.dqjl_v0.parallel_env().metadata["name"] == "dqjl_v0"
