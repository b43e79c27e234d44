"""Modules with one job: no module over 500 lines and no function over 80 lines without a
stated reason.

A module over the limit states why in its docstring (a paragraph starting "Why it is long:");
the functions over the limit are listed below, each with its reason. A new long module or
function fails this test until it is split or its reason is written down.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dqjl_marl"
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80

#: Long modules whose split is another piece of work in progress.
PENDING_MODULES: dict[str, str] = {}

#: ``module:function`` over the limit, and why it stays whole.
LONG_FUNCTIONS = {
    "dqjl_marl/commands/simulate.py:run_simulation":
        "one command's pipeline (scenario, policy, rollout, files, figure), a few lines a step",
    "dqjl_marl/core/dynamics.py:step":
        "seven calls (docs/model.md §4) and the 28 fields of the new State",
    "dqjl_marl/core/observation.py:_local_many":
        "one vectorised pass over the neighbours of both lanes (split, it would search twice)",
    "dqjl_marl/core/scenario.py:sample":
        "every draw of docs/model.md §2 in its order, one vectorised pass",
    "dqjl_marl/core/scenario.py:_check_exact":
        "one check per rule of an exact scenario, each naming the key",
    "dqjl_marl/envs/parallel.py:step": "PettingZoo's step contract, one branch per case",
    "dqjl_marl/envs/render.py:time_space_diagram": "one figure and its documented options",
    "dqjl_marl/envs/torchrl_marl.py:__init__": "TorchRL's specs of the batched multi-agent env",
    "dqjl_marl/experiments/reproduce.py:run_reproduce":
        "the stage loop and its resume rules in one place",
    "dqjl_marl/experiments/sensitivity.py:run_study": "argument checks, resume and dispatch",
    "dqjl_marl/experiments/sensitivity_summary.py:summarize": "one pass over the study's rows",
    "dqjl_marl/experiments/sumo_pool.py:run_with_pool": "the pool's event loop",
    "dqjl_marl/experiments/variants.py:summarize_comparison": "the figure and its two tables",
    "dqjl_marl/integrations/benchmarl.py:_benchmarl_classes":
        "BenchMARL's classes, defined inside one function because BenchMARL is imported lazily",
}


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def test_no_long_module_without_a_reason():
    bad = []
    for p in _modules():
        rel = p.relative_to(ROOT).as_posix()
        text = p.read_text(encoding="utf-8")
        n = text.count("\n")
        if n <= MAX_MODULE_LINES or rel in PENDING_MODULES:
            continue
        doc = ast.get_docstring(ast.parse(text)) or ""
        if "Why it is long:" not in doc:
            bad.append(f"{rel}: {n} lines")
    assert not bad, "modules over 500 lines with no reason in their docstring:\n" + "\n".join(bad)


def test_no_long_function_without_a_reason():
    bad = []
    for p in _modules():
        rel = p.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES and f"{rel}:{node.name}" not in LONG_FUNCTIONS:
                    bad.append(f"{rel}:{node.name}: {n} lines")
    assert not bad, "functions over 80 lines with no stated reason:\n" + "\n".join(bad)
