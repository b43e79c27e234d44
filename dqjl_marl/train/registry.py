"""The algorithm registry: every trainable algorithm by name, with its recipe schema and its
trainer, and the functions that dispatch on it (load a recipe or a run's config, train, resume,
load a run's policy).

A recipe or a run's ``config.yaml`` names its algorithm with one key: ``variant`` (the DQN
family: ``dqn``, ``ddqn``, ``dueling``, ``d3qn``), ``learner`` (the multi-agent learners:
``iql``, ``vdn``, ``qmix``, ``mappo``, ``ippo``) or ``algorithm`` (the learning recipes:
``dqfd``, ``marl_dqfd``, ``pqn``). Each :class:`Algorithm` imports its schema and trainer only when
asked, so loading a DQN-family or multi-agent recipe imports no torch. Nothing below this
module imports it: the trainers know nothing of the registry.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from dqjl_marl import runs
from dqjl_marl.config import ConfigError, from_mapping, override, read_yaml, shipped_path
from dqjl_marl.runs import ALGORITHM_KEYS, read_run_config, read_run_mapping

CHECKPOINTS = ("best", "last")
KEYS = ALGORITHM_KEYS
"""The recipe keys that name an algorithm, in the order they are looked up."""


# Lazy imports (function-level, so that tests/test_layers.py sees them) ------------------------
def _dqn_config() -> ModuleType:
    from dqjl_marl.train import dqn_config

    return dqn_config


def _marl_config() -> ModuleType:
    from dqjl_marl.train import marl_config

    return marl_config


def _central_dqn() -> ModuleType:
    from dqjl_marl.train import central_dqn

    return central_dqn


def _marl() -> ModuleType:
    from dqjl_marl.train import marl

    return marl


def _dqfd() -> ModuleType:
    from dqjl_marl.train import dqfd

    return dqfd


def _marl_dqfd() -> ModuleType:
    from dqjl_marl.train import marl_dqfd

    return marl_dqfd


def _pqn() -> ModuleType:
    from dqjl_marl.train import pqn

    return pqn


@dataclass(frozen=True)
class Algorithm:
    """One registered algorithm."""

    name: str
    key: str
    """The recipe key whose value is :attr:`name` (``variant``, ``learner``, ``algorithm``)."""
    recipe: str
    """A shipped recipe of it (``configs/train/<recipe>.yaml``)."""
    _module: Callable[[], ModuleType]
    _schema: Callable[[], type]
    _trainer: Callable[[], type]
    multi_agent: bool = False
    """Decentralized (one policy per vehicle) rather than one central controller."""

    @property
    def schema(self) -> type:
        """The recipe schema (a frozen dataclass)."""
        return self._schema()

    @property
    def trainer(self) -> type:
        """The trainer class (a :class:`~dqjl_marl.train.base.Trainer`)."""
        return self._trainer()

    @property
    def module(self) -> ModuleType:
        """Its family's module: ``train(cfg, run_dir)``, ``resume(run_dir, overrides)``,
        ``load_run_config(run_dir)`` and ``load_policy(run_dir, checkpoint)``."""
        return self._module()


def _dqn(name: str) -> Algorithm:
    return Algorithm(name, "variant", f"paper_{name}", _central_dqn,
                     lambda: _dqn_config().TrainConfig, lambda: _central_dqn().CentralDQNTrainer)


def _multi_agent(name: str, schema: str) -> Algorithm:
    return Algorithm(name, "learner", f"marl_{name}", _marl,
                     lambda: getattr(_marl_config(), schema), lambda: _marl().TRAINERS[name],
                     multi_agent=True)


ALGORITHMS: dict[str, Algorithm] = {a.name: a for a in (
    _dqn("dqn"), _dqn("ddqn"), _dqn("dueling"), _dqn("d3qn"),
    _multi_agent("iql", "IQLConfig"), _multi_agent("vdn", "VDNConfig"),
    _multi_agent("qmix", "QMIXConfig"), _multi_agent("mappo", "PPOConfig"),
    _multi_agent("ippo", "PPOConfig"),
    Algorithm("dqfd", "algorithm", "best_central", _dqfd,
              lambda: _dqfd().DQfDConfig, lambda: _dqfd().DQfDTrainer),
    Algorithm("marl_dqfd", "algorithm", "best_marl", _marl_dqfd,
              lambda: _marl_dqfd().MarlDQfDConfig, lambda: _marl_dqfd().MarlDQfDTrainer,
              multi_agent=True),
    Algorithm("pqn", "algorithm", "pqn", _pqn,
              lambda: _pqn().PQNConfig, lambda: _pqn().PQNTrainer),
)}
"""Every trainable algorithm by name."""


def get(name: str) -> Algorithm:
    """The algorithm ``name``; an unknown one is a ConfigError listing the valid ones."""
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ConfigError(
            f"unknown algorithm {name!r}; valid: {', '.join(ALGORITHMS)}") from None


def algorithm_of(data: Mapping[str, Any], source: str | None = None) -> Algorithm:
    """The algorithm a recipe or run config mapping names (:data:`KEYS`)."""
    where = f" in {source}" if source else ""
    for key in KEYS:
        if key in data:
            alg = ALGORITHMS.get(data[key]) if isinstance(data[key], str) else None
            if alg is None or alg.key != key:
                valid = [a.name for a in ALGORITHMS.values() if a.key == key]
                raise ConfigError(f"config key {key!r} = {data[key]!r}{where} is invalid; "
                                  f"valid: {', '.join(valid)}")
            return alg
    raise ConfigError(f"no algorithm named{where}: a recipe has one of the keys "
                      f"{', '.join(KEYS)}")


# Recipes and run configs ----------------------------------------------------------------------
def recipe_path(name_or_path: str | Path) -> Path:
    """``paper_ddqn`` -> the shipped recipe file; a path is returned as is."""
    return shipped_path("train", name_or_path, "training recipe", or_path=False)


def load_config(name_or_path: str | Path, overrides: dict[str, Any] | None = None):
    """Load a recipe strictly as its algorithm's schema and apply ``key=value`` overrides
    (validated the same way)."""
    path = recipe_path(name_or_path)
    data = read_yaml(path)
    cfg = from_mapping(algorithm_of(data, str(path)).schema, data, source=str(path))
    if overrides:
        cfg = override(cfg, dict(overrides), source="command-line overrides")
    return cfg


def load_run_config(run_dir: str | Path):
    """The resolved config of a run folder, strictly as its algorithm's schema."""
    return read_run_config(run_dir, algorithm_of_run(run_dir).schema)


def algorithm_of_run(run_dir: str | Path) -> Algorithm:
    return algorithm_of(read_run_mapping(run_dir), str(Path(run_dir) / "config.yaml"))


# Train, resume, policies ----------------------------------------------------------------------
def make_trainer(cfg: Any, run_dir: Path | None = None, resume: bool = False):
    """The trainer of ``cfg`` (a loaded recipe), not started."""
    return algorithm_of({k: getattr(cfg, k) for k in KEYS if hasattr(cfg, k)}).trainer(
        cfg, run_dir, resume=resume)


def train(cfg: Any, run_dir: Path | None = None) -> dict[str, Any]:
    """Train ``cfg`` from scratch; returns ``{"summary", "eval"}``."""
    return make_trainer(cfg, run_dir).run()


def resume(run_dir: Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Continue a run folder from its last checkpoint (see
    :func:`~dqjl_marl.train.resume.prepare_resume`), or start it again when it has none."""
    from dqjl_marl.train.resume import resume_with

    alg = algorithm_of_run(run_dir)
    return resume_with(alg.trainer, alg.schema, run_dir, overrides)


def train_or_resume(cfg: Any, run_dir: Path) -> dict[str, Any]:
    """Bring the run folder ``run_dir`` of ``cfg`` to ``cfg.episodes`` episodes by the one rule
    of :func:`dqjl_marl.runs.run_state`: a complete run is skipped, a checkpointed one resumed
    (``episodes`` and ``progress`` from ``cfg``), a partial one set aside and trained afresh, a
    new one trained. Returns its ``summary.json`` (``"skipped": True`` when it was complete).
    ``dqjl variants`` and ``dqjl reproduce`` train every run through here, in-process."""
    run_dir = Path(run_dir)
    state = runs.run_state(run_dir, cfg.episodes)
    if state == "complete":
        return {**runs.read_summary(run_dir), "skipped": True}
    if state == "resumable":
        return resume(run_dir, {"episodes": cfg.episodes, "progress": cfg.progress})["summary"]
    if state == "partial":  # started but never checkpointed: keep it aside, start afresh
        runs.set_aside(run_dir)
    return train(cfg, run_dir)["summary"]


def load_policy(run_dir: str | Path, checkpoint: str = "best"):
    """The greedy policy of a run folder's checkpoint ``best`` or ``last`` (see
    :func:`dqjl_marl.train.policy.load_policy`)."""
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint {checkpoint!r} is invalid; valid: {', '.join(CHECKPOINTS)}")
    if not Path(run_dir).is_dir():
        raise ValueError(f"run folder not found: {run_dir}")
    return algorithm_of_run(run_dir).module.load_policy(run_dir, checkpoint)


def trainer_module(data: Mapping[str, Any]) -> ModuleType:
    """The family module (``train``, ``resume``) of a recipe or run config mapping."""
    return algorithm_of(data).module
