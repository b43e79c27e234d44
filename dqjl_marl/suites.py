"""Scenario suites: fixed, reproducible sets of scenarios for evaluation (``configs/suites``).

A suite is either a grid over spacing (or ``n``) and background speed with
``scenarios_per_cell`` scenarios per cell, or (all of ``spacing``, ``n``, ``v_b`` null)
``scenarios_per_cell`` draws from the preset's training distribution. Scenario ``i`` of a suite
always has seed ``seed + i``, so the same suite always yields the same scenarios, and any subset
(a shard, a resumed run) can be rebuilt on its own.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dqjl_marl.config import ConfigError, from_mapping, read_yaml, shipped_path
from dqjl_marl.core import keys_from_seeds, make_params, sample
from dqjl_marl.core.params import Params
from dqjl_marl.core.scenario import n_from_spacing
from dqjl_marl.core.state import State


@dataclass(frozen=True)
class Suite:
    """A named, seeded set of scenarios."""

    name: str
    description: str
    preset: str
    """Scenario preset the suite is drawn from (``paper``, ``realistic``, ... or a YAML path)."""
    seed: int
    """Scenario ``i`` has seed ``seed + i``."""
    scenarios_per_cell: int
    spacing: tuple[float, ...] | None
    """Grid over spacing ``L / n`` [m/veh] (rounded to the nearest n); or null."""
    n: tuple[int, ...] | None
    """Grid over vehicle counts (alternative to spacing); or null."""
    v_b: tuple[float, ...] | None
    """Grid over background speed [m/s]; or null."""

    def __post_init__(self) -> None:
        if self.scenarios_per_cell < 1:
            raise ConfigError(
                f"suite {self.name!r}: scenarios_per_cell = {self.scenarios_per_cell} is invalid;"
                " valid: >= 1"
            )
        if self.spacing is not None and self.n is not None:
            raise ConfigError(f"suite {self.name!r}: give spacing or n, not both")
        grid = (self.spacing is not None or self.n is not None, self.v_b is not None)
        if grid[0] != grid[1]:
            raise ConfigError(
                f"suite {self.name!r}: a grid needs both v_b and one of spacing/n (or none of"
                " them for the training distribution)"
            )
        for name in ("spacing", "n", "v_b"):
            vals = getattr(self, name)
            if vals is not None and (not vals or any(not v > 0 for v in vals)):
                raise ConfigError(f"suite {self.name!r}: {name} = {vals} must be non-empty, > 0")

    @property
    def is_grid(self) -> bool:
        return self.v_b is not None

    def params(self) -> Params:
        return make_params(self.preset)

    def cells(self) -> list[dict[str, float | int | None]]:
        """The grid cells (one cell with null entries for a distribution suite)."""
        if not self.is_grid:
            return [{"n": None, "spacing": None, "v_b": None}]
        params = self.params()
        if self.spacing is not None:
            ns = [int(n_from_spacing(params, s)) for s in self.spacing]
            cols = [{"n": n, "spacing": float(s)} for n, s in zip(ns, self.spacing, strict=True)]
        else:
            cols = [{"n": int(n), "spacing": params.road_length / n} for n in self.n]
        return [
            {**c, "v_b": float(v)} for c, v in itertools.product(cols, self.v_b)
        ]

    def __len__(self) -> int:
        return len(self.cells()) * self.scenarios_per_cell

    def items(self) -> list[dict[str, float | int | None]]:
        """One record per scenario: ``index``, ``cell``, ``seed``, ``n``, ``spacing``, ``v_b``."""
        out = []
        for c, cell in enumerate(self.cells()):
            for j in range(self.scenarios_per_cell):
                i = c * self.scenarios_per_cell + j
                out.append({"index": i, "cell": c, "seed": self.seed + i, **cell})
        return out

    def build(self, indices: np.ndarray | list[int] | None = None, params: Params | None = None):
        """The batched initial :class:`State` of the scenarios ``indices`` (default: all)."""
        params = params or self.params()
        items = self.items()
        idx = np.arange(len(items)) if indices is None else np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(items)):
            raise ConfigError(f"suite {self.name!r} has {len(items)} scenarios; bad index in {idx}")
        sel = [items[i] for i in idx]
        keys = keys_from_seeds(np.array([it["seed"] for it in sel], dtype=np.int64))
        if not self.is_grid:
            return sample(params, keys)
        n = np.array([it["n"] for it in sel])
        v_b = np.array([it["v_b"] for it in sel])
        return sample(params, keys, n=n, v_b=v_b)


def suite_path(name: str) -> Path:
    """A shipped suite's YAML file by name, or a YAML path as is
    (:func:`dqjl_marl.config.shipped_path`)."""
    return shipped_path("suites", name, "suite")


def load_suite(name_or_path: str | Path) -> Suite:
    """A shipped suite by name, or a suite YAML file; strict like every config."""
    path = suite_path(str(name_or_path))
    suite = from_mapping(Suite, read_yaml(path), source=str(path))
    K = suite.params().max_vehicles  # fail early on a bad preset
    for cell in suite.cells():  # ... and on a cell that can never be built
        n = cell["n"]
        if n is not None and not 1 <= n <= K:
            raise ConfigError(
                f"suite {suite.name!r} (in {path}): cell n = {n} (spacing {cell['spacing']}"
                f" m/veh) is invalid; valid: 1 <= n <= K = {K}"
            )
    return suite


def batch_state(suite: Suite, indices: np.ndarray | list[int] | None = None) -> State:
    """Alias of :meth:`Suite.build` for readability at call sites."""
    return suite.build(indices)
