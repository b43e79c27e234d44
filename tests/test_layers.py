"""Imports flow one way through the layers of docs/architecture.md, and no module cycle exists.

Every ``import``/``from ... import`` of every module of ``dqjl_marl`` is read with ``ast``,
function-level (lazy) imports included, because a lazy import is still a dependency. A module
may import its own layer and the layers below it, never one above; and the module graph has no
cycle (package ``__init__`` re-exports included).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "dqjl_marl"

#: Layer of each module prefix, bottom (0) to top; the longest matching prefix decides.
LAYERS: dict[str, int] = {
    "dqjl_marl": 0,  # the package __init__ (imports nothing)
    "dqjl_marl.config": 0,
    "dqjl_marl.folder_lock": 0,
    "dqjl_marl.core": 1,
    "dqjl_marl.runs": 2,  # run folders: files only
    "dqjl_marl.suites": 2,
    "dqjl_marl.policies": 3,
    "dqjl_marl.envs": 4,
    "dqjl_marl.sumo": 4,  # is handed Policy objects; never imports train
    "dqjl_marl.report": 5,  # figures and reports from files; used by train, experiments, commands
    "dqjl_marl.train": 6,
    "dqjl_marl.integrations": 6,
    "dqjl_marl.experiments": 7,
    "dqjl_marl.commands": 8,
    "dqjl_marl.cli": 9,
}
NAMES = {0: "config", 1: "core", 2: "runs/suites", 3: "policies", 4: "envs/sumo", 5: "report",
         6: "train", 7: "experiments", 8: "commands", 9: "cli"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _imports(name: str, path: Path, modules: set[str]) -> set[str]:
    """The ``dqjl_marl`` modules that ``name`` imports (resolved to existing modules)."""
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            subs = [f"{mod}.{a.name}" for a in node.names]
            # ``from pkg import submodule`` depends on the submodule, not on pkg's __init__
            targets = subs if all(s in modules for s in subs) else [mod, *subs]
        for t in targets:
            if t.startswith("dqjl_marl"):
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    found.add(t)
    return found


def layer_of(name: str) -> int:
    best = max((p for p in LAYERS if name == p or name.startswith(p + ".")), key=len)
    return LAYERS[best]


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: _imports(name, path, set(mods)) for name, path in mods.items()}


def test_every_module_has_a_layer():
    for name in _modules():
        assert layer_of(name) >= 0


def test_no_upward_import():
    bad = []
    for name, deps in sorted(_graph().items()):
        for dep in sorted(deps):
            if dep == "dqjl_marl":
                continue  # ``from dqjl_marl import core``: the target is the submodule
            if layer_of(dep) > layer_of(name):
                bad.append(f"{name} ({NAMES[layer_of(name)]}) imports {dep} "
                           f"({NAMES[layer_of(dep)]})")
    assert not bad, "imports that run upward:\n" + "\n".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


#: Cycles known to be removed by work in progress, each with its reason. The modules of a cycle
#: must all be listed here for it to pass; delete the entry once the cycle is gone.
KNOWN_CYCLES: dict[frozenset[str], str] = {}


def test_no_import_cycle():
    # A package __init__ importing its own submodules (re-exports) is not a cycle of the design;
    # edges from a submodule to its package's __init__ are kept, edges into "dqjl_marl" dropped.
    graph = {k: {d for d in v if d != "dqjl_marl"} for k, v in _graph().items()}
    cycles = [c for c in _cycles(graph)
              if not any(set(c) <= known for known in KNOWN_CYCLES)]
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"a"}}, [["a", "b"]]),
    ({"a": {"b"}, "b": set()}, []),
])
def test_cycle_finder(graph, expected):
    assert _cycles(graph) == expected


def test_upward_import_is_caught(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from dqjl_marl.experiments import executor\n")
    deps = _imports("dqjl_marl.train.m", src, {"dqjl_marl.experiments.executor"})
    assert deps == {"dqjl_marl.experiments.executor"}
    assert layer_of("dqjl_marl.experiments.executor") > layer_of("dqjl_marl.train.m")
