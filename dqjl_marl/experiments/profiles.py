"""The ``dqjl reproduce`` profiles (``configs/reproduce/*.yaml``): a strict schema per stage
(every key required, unknown keys are errors naming the key and the file) and
:func:`load_profile`. Split from :mod:`dqjl_marl.experiments.reproduce`, which re-exports it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dqjl_marl.config import ConfigError, field_checker, from_mapping, read_yaml, shipped_path


def _check_overrides(obj: Any, field: str) -> None:
    val = getattr(obj, field)
    if not isinstance(val, dict) or not all(isinstance(k, str) for k in val):
        raise ConfigError(
            f"config key {field!r} = {val!r} is invalid; valid: a mapping of recipe keys to "
            "values (e.g. {episodes: 300})"
        )


@dataclass(frozen=True)
class CentralSpec:
    """The centralized DQN family (``dqjl variants``)."""

    recipe: str
    """Recipe family: ``configs/train/<recipe>_<variant>.yaml`` (``fast`` or ``paper``)."""
    variants: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: int | None
    """Episodes per run (null: the recipe's)."""
    overrides: Any
    """Extra recipe overrides for every run (a mapping; ``{}`` for none)."""

    def __post_init__(self) -> None:
        from dqjl_marl.train.variants import VARIANTS

        need = field_checker(self)
        need(all(v in VARIANTS for v in self.variants), "variants",
             f"a list of {', '.join(VARIANTS)}")
        need(bool(self.seeds) or not self.variants, "seeds", "a non-empty list of ints")
        need(self.episodes is None or self.episodes >= 1, "episodes", "null or >= 1")
        _check_overrides(self, "overrides")


@dataclass(frozen=True)
class LearnerSpec:
    """One decentralized (or any other) recipe trained by ``dqjl train``."""

    recipe: str
    """A shipped recipe name (``marl_iql``) or a recipe YAML path."""
    seeds: tuple[int, ...]
    overrides: Any
    """``key=value`` overrides passed to ``dqjl train`` (a mapping; ``{}`` for none)."""

    def __post_init__(self) -> None:
        field_checker(self)(bool(self.seeds), "seeds", "a non-empty list of ints")
        _check_overrides(self, "overrides")

    def run_name(self, seed: int) -> str:
        """The run folder's name under ``train/learners/``: recipe and seed."""
        return f"{Path(self.recipe).stem}__s{seed}"


@dataclass(frozen=True)
class BestSpec:
    """One of the project's learning recipes (``best_central``, ``best_marl``) trained by
    ``dqjl train`` on one model; its runs lead the report ("Learned controllers"), each
    evaluated on its own training model beside none/siren/safe_sequential."""

    recipe: str
    """A shipped recipe name (``best_central``) or a recipe YAML path."""
    scenario: str
    """The training (and evaluation) model: a scenario preset (``paper``, ``realistic``)."""
    seeds: tuple[int, ...]
    overrides: Any
    """``key=value`` overrides passed to ``dqjl train`` (a mapping; ``{}`` for none)."""
    optional: bool
    """Skip this entry (with a note in the resolved profile) when the recipe is not shipped."""

    def __post_init__(self) -> None:
        need = field_checker(self)
        need(bool(self.seeds), "seeds", "a non-empty list of ints")
        need(bool(self.scenario), "scenario", "a scenario preset name (paper, realistic)")
        _check_overrides(self, "overrides")
        need("scenario" not in self.overrides and "seed" not in self.overrides, "overrides",
             "recipe overrides other than scenario and seed (their own keys)")

    def run_name(self, seed: int) -> str:
        """The run folder's name under ``train/best/``: recipe, model and seed."""
        return f"{Path(self.recipe).stem}__{Path(self.scenario).stem}__s{seed}"


@dataclass(frozen=True)
class EvalSpec:
    """Policies evaluated in the MDP (``dqjl evaluate`` + ``dqjl compare``)."""

    suite: str
    scenarios_per_cell: int | None
    """The first N scenarios of every cell of the suite (null: all)."""
    policies: tuple[str, ...]
    """Policy specs (``siren``, ``planner:n_samples=4,horizon=20``, ...); ``siren`` required."""
    trained: bool
    """Also evaluate every run of the train stage."""
    shard_size: int
    time_space_index: int | None
    """Suite index of the time-space scenario (null: the first of the reference cell)."""

    def __post_init__(self) -> None:
        need = field_checker(self)
        need("siren" in self.policies, "policies", "a list that contains siren (the baseline)")
        from dqjl_marl.policies import REGISTRY  # light: the rule-based policies

        unknown = [p for p in self.policies if p.partition(":")[0] not in REGISTRY]
        need(not unknown, "policies",
             f"registry names with options ({', '.join(sorted(REGISTRY))}); unknown: {unknown}")
        need(self.scenarios_per_cell is None or self.scenarios_per_cell >= 1,
             "scenarios_per_cell", "null or >= 1")
        need(self.shard_size >= 1, "shard_size", ">= 1")


@dataclass(frozen=True)
class SumoStudy:
    """One ``dqjl sensitivity`` study."""

    name: str
    systems: tuple[str, ...]
    policy: str | None
    """Policy of the RL systems: a registry name, a run folder, ``best_trained`` or null."""

    def __post_init__(self) -> None:
        from dqjl_marl.sumo.systems import SYSTEMS

        need = field_checker(self)
        need(bool(self.name) and "/" not in self.name, "name", "a folder name")
        need(bool(self.systems) and all(s in SYSTEMS for s in self.systems), "systems",
             f"a non-empty list of {', '.join(SYSTEMS)}")


@dataclass(frozen=True)
class SumoSpec:
    suite: str
    scenarios_per_cell: int | None
    """The first N scenarios of every cell (null: all)."""
    timeout_s: float
    """Wall-clock limit of one SUMO episode [s]."""
    studies: tuple[SumoStudy, ...]

    def __post_init__(self) -> None:
        need = field_checker(self)
        need(self.scenarios_per_cell is None or self.scenarios_per_cell >= 1,
             "scenarios_per_cell", "null or >= 1")
        need(self.timeout_s > 0, "timeout_s", "> 0")
        names = [s.name for s in self.studies]
        need(len(set(names)) == len(names), "studies", "studies with distinct names")


@dataclass(frozen=True)
class Profile:
    """A reproduction profile (``configs/reproduce/quick.yaml``)."""

    name: str
    description: str
    expected_minutes: float
    """The stated wall time of the whole run on the project's 2-core machine [min]."""
    centralized: CentralSpec
    decentralized: tuple[LearnerSpec, ...]
    best: tuple[BestSpec, ...]
    """The project's learning recipes per model (the report's "Learned controllers")."""
    evaluate: EvalSpec
    sumo: SumoSpec

    def __post_init__(self) -> None:
        need = field_checker(self)
        need(self.expected_minutes > 0, "expected_minutes", "> 0")
        names = [b.run_name(s) for b in self.best for s in b.seeds]
        need(len(set(names)) == len(names), "best",
             "entries whose (recipe, scenario, seed) differ (one run folder each)")


def profile_path(name_or_path: str | Path) -> Path:
    """A shipped profile's YAML file by name, or a YAML path as is."""
    return shipped_path("reproduce", name_or_path, "profile")


def load_profile(name_or_path: str | Path) -> Profile:
    """Load a profile strictly and check that its recipes and suites exist."""
    from dqjl_marl.suites import load_suite
    from dqjl_marl.train.registry import recipe_path

    path = profile_path(name_or_path)
    prof = from_mapping(Profile, read_yaml(path), source=str(path))
    for v in prof.centralized.variants:
        recipe_path(f"{prof.centralized.recipe}_{v}")
    for ls in prof.decentralized:
        if not recipe_path(ls.recipe).is_file():
            raise ConfigError(f"decentralized recipe {ls.recipe!r} (in {path}): file not found")
    kept = []
    for bs in prof.best:
        try:
            found = recipe_path(bs.recipe).is_file()
        except ConfigError:
            found = False
        if found:
            kept.append(bs)
        elif not bs.optional:
            raise ConfigError(f"best recipe {bs.recipe!r} (in {path}): file not found")
    if len(kept) != len(prof.best):  # optional recipes not shipped (yet): left out
        prof = dataclasses.replace(prof, best=tuple(kept))
    load_suite(prof.evaluate.suite)
    load_suite(prof.sumo.suite)
    return prof
