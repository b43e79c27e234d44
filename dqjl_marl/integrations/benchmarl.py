"""A BenchMARL task for the PettingZoo env ``dqjl_v0``, so BenchMARL's algorithms run on DQJL.

BenchMARL's custom-task recipe is a :class:`benchmarl.environments.TaskClass` (how to build the
TorchRL env and read its specs) plus a :class:`benchmarl.environments.Task` enum naming the
tasks; this module provides both, for one task ``DQJL`` configured by
``dqjl_marl/configs/benchmarl/dqjl.yaml``::

    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig
    from dqjl_marl.integrations.benchmarl import DQJLTask

    experiment = Experiment(
        task=DQJLTask.DQJL.get_from_yaml(),
        algorithm_config=MappoConfig.get_from_yaml(),
        model_config=MlpConfig.get_from_yaml(),
        critic_model_config=MlpConfig.get_from_yaml(),
        seed=0,
        config=ExperimentConfig.get_from_yaml(),
    )
    experiment.run()

BenchMARL is an optional dependency: this module imports without it, and the framework-free
parts (:func:`load_task_config`, :func:`make_env`, :func:`max_steps` and the spec functions)
work with TorchRL alone. ``DQJLTask`` and ``DQJLTaskClass`` import BenchMARL on first access
and raise an ``ImportError`` that says why when it is missing or cannot be imported.

Compatibility (checked 2026-12; waiting for an upstream release): BenchMARL 1.5.1 declares
``torchrl~=0.10``, so pip installs it beside TorchRL 0.14 (this project's pin), but it then fails
at import: it imports ``torchrl.collectors.SyncDataCollector``, which is gone from TorchRL 0.13
on. BenchMARL 1.5.2 declares ``torchrl<0.12`` and does not resolve against ``constraints.txt``.
The task is written against BenchMARL 1.5.2's ``TaskClass`` API (which the spec functions mirror
from its PettingZoo task class) and is exercised by ``tests/test_benchmarl.py`` whenever an
importable BenchMARL is present. BenchMARL tasks wrap batched TorchRL envs with agent groups
(VMAS-style); :class:`dqjl_marl.envs.DQJLMultiAgentEnv` is that shape (``batch_size=[B]``,
group ``vehicle``, per-agent masks, global ``state``) and is the env to wrap once a release
supports TorchRL 0.14.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from dqjl_marl import core
from dqjl_marl.config import ConfigError, config_dir, field_checker, from_mapping, read_yaml

if TYPE_CHECKING:  # pragma: no cover - typing only
    from torchrl.data import Composite
    from torchrl.envs import EnvBase, PettingZooWrapper, Transform

ENV_NAME = "dqjl"
"""BenchMARL environment name (``TaskClass.env_name()``)."""
GROUP = "vehicle"
"""The one agent group: PettingZooWrapper groups ``vehicle_<i>`` by the name before ``_``."""
TASK_YAML = config_dir() / "benchmarl" / "dqjl.yaml"
"""The shipped task config."""

# ``DQJLTask`` and ``DQJLTaskClass`` are public too, built on first access (module __getattr__).
__all__ = [
    "ENV_NAME",
    "GROUP",
    "TASK_YAML",
    "TaskConfig",
    "action_mask_spec",
    "action_spec",
    "env_transforms",
    "info_spec",
    "load_task_config",
    "make_env",
    "max_steps",
    "observation_spec",
    "state_spec",
]


@dataclasses.dataclass(frozen=True)
class TaskConfig:
    """The task config (``dqjl.yaml``): keyword arguments of ``dqjl_v0.parallel_env``.

    Attributes:
        preset: scenario preset name or preset YAML path.
        observation: ``"local"`` or ``"global"``.
        reward: ``"team"`` or ``"individual"``.
        max_yields_per_step: ``None`` or an integer >= 0.
        max_cycles: ``None`` (the preset's ``T_max``) or an integer >= 1.
        overrides: mapping of :class:`~dqjl_marl.core.Params` field overrides.
    """

    preset: str
    observation: Literal["local", "global"]
    reward: Literal["team", "individual"]
    max_yields_per_step: int | None
    max_cycles: int | None
    overrides: Any

    def __post_init__(self) -> None:
        need = field_checker(self)
        need(
            self.max_yields_per_step is None or self.max_yields_per_step >= 0,
            "max_yields_per_step",
            "null or an integer >= 0",
        )
        need(self.max_cycles is None or self.max_cycles >= 1, "max_cycles", "null or >= 1")
        need(
            isinstance(self.overrides, Mapping) and all(isinstance(k, str) for k in self.overrides),
            "overrides",
            "a mapping of Params field names to values, e.g. {n_max: 10}",
        )


def load_task_config(path: str | Path | None = None, **updates: Any) -> dict[str, Any]:
    """Read and validate a task config; return it as the plain dict BenchMARL stores.

    Args:
        path: a YAML file; ``None`` reads the shipped :data:`TASK_YAML`.
        **updates: keys replacing the file's values (validated the same way).

    Returns:
        ``{"preset", "observation", "reward", "max_yields_per_step", "max_cycles",
        "overrides"}``; ``overrides`` is a plain dict.

    Raises:
        ConfigError: unknown or missing key, a bad value (the message names the key), or
            Params overrides that :func:`dqjl_marl.core.make_params` rejects.
    """
    source = str(path or TASK_YAML)
    data = {**read_yaml(path or TASK_YAML), **updates}
    cfg = from_mapping(TaskConfig, data, source=source)
    out = dataclasses.asdict(cfg)
    out["overrides"] = dict(cfg.overrides)
    try:
        core.make_params(cfg.preset, **out["overrides"])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"task config {source}: preset/overrides are invalid: {exc}") from exc
    return out


def _checked(config: Mapping[str, Any]) -> dict[str, Any]:
    """``config`` validated as :class:`TaskConfig` (BenchMARL may hand over any dict)."""
    cfg = from_mapping(TaskConfig, dict(config), source="BenchMARL task config")
    out = dataclasses.asdict(cfg)
    out["overrides"] = dict(cfg.overrides)
    return out


def make_env(
    config: Mapping[str, Any] | None = None,
    seed: int | None = None,
    device: Any = "cpu",
) -> PettingZooWrapper:
    """The TorchRL env BenchMARL trains on: ``dqjl_v0`` in TorchRL's ``PettingZooWrapper``.

    ``categorical_actions=True`` (integer 0/1 actions), ``use_mask=True`` (the per-agent
    ``("vehicle", "mask")`` of agents still taking part, and ``("vehicle", "action_mask")``
    from the env's infos), ``done_on_any=False`` (the episode ends when every agent is done;
    vehicles depart one by one) and ``return_state=True`` (``"state"``: the ``K x 6`` matrix).

    Args:
        config: a task config dict (:func:`load_task_config`); ``None`` reads the shipped one.
        seed: seeds the env's first reset (later resets continue its random stream).
        device: TorchRL device of the env's tensors.
    """
    import warnings

    from torchrl.envs import PettingZooWrapper

    from dqjl_marl.envs import dqjl_v0

    cfg = load_task_config() if config is None else _checked(config)
    overrides = cfg.pop("overrides")
    with warnings.catch_warnings():
        # TorchRL warns that it is tested against an older PettingZoo; the wrapper is tested
        # with this env in tests/envs/test_env_torchrl.py.
        warnings.filterwarnings("ignore", "PettingZoo in TorchRL is tested")
        return PettingZooWrapper(
            dqjl_v0.parallel_env(**cfg, **overrides),
            categorical_actions=True,
            use_mask=True,
            done_on_any=False,
            return_state=True,
            seed=seed,
            device=device,
        )


def max_steps(config: Mapping[str, Any]) -> int:
    """Longest possible episode [steps]: ``max_cycles``, else the preset's step limit.

    Without ``max_steps`` in the preset the limit depends on the background speed
    (``ceil(L / (v_b dt))``), so this is the limit at the slowest training speed.
    """
    cfg = _checked(config)
    params = core.make_params(cfg["preset"], **cfg["overrides"])
    limit = int(params.t_max(params.speed_min))
    return limit if cfg["max_cycles"] is None else min(limit, int(cfg["max_cycles"]))


def _group_keys(env: EnvBase, keep: str) -> Composite:
    """The observation spec with only ``(group, keep)`` left in each group, no ``state``."""
    spec = env.observation_spec.clone()
    for group in env.group_map:
        group_spec = spec[group]
        for key in list(group_spec.keys()):
            if key != keep:
                del group_spec[key]
        if group_spec.is_empty():
            del spec[group]
    if "state" in spec.keys():
        del spec["state"]
    return spec


# The spec functions mirror BenchMARL 1.5.2's PettingZooClass (benchmarl/environments/
# pettingzoo/common.py), whose env is the same TorchRL wrapper.
def observation_spec(env: EnvBase) -> Composite:
    """``("vehicle", "observation")`` only (no mask, action mask, info or state)."""
    return _group_keys(env, "observation")


def action_mask_spec(env: EnvBase) -> Composite | None:
    """``("vehicle", "action_mask")``: which of {continue, yield} each agent may choose."""
    spec = _group_keys(env, "action_mask")
    return None if spec.is_empty() else spec


def info_spec(env: EnvBase) -> Composite | None:
    """``("vehicle", "info")``: the env's per-agent info (reward components, ``t``, ...)."""
    spec = _group_keys(env, "info")
    return None if spec.is_empty() else spec


def state_spec(env: EnvBase) -> Composite | None:
    """``"state"``: the centralized ``K x 6`` matrix, for critics and mixers."""
    from torchrl.data import Composite

    if "state" in env.observation_spec.keys():
        return Composite({"state": env.observation_spec["state"].clone()})
    return None


def action_spec(env: EnvBase) -> Composite:
    """``("vehicle", "action")``: ``Categorical(2)`` per agent."""
    return env.full_action_spec


def env_transforms(env: EnvBase) -> list[Transform]:
    """Flatten ``"state"`` from ``(K, 6)`` to ``(6K,)``.

    BenchMARL's MLP critics and mixers (MAPPO, MASAC, QMIX) take a state with one feature
    dimension; TorchRL's ``FlattenObservation`` does it (and updates the spec).
    """
    from torchrl.envs import FlattenObservation

    if "state" not in env.observation_spec.keys():
        return []
    return [FlattenObservation(first_dim=-2, last_dim=-1, in_keys=["state"])]


@functools.cache
def _benchmarl_classes() -> tuple[type, type]:
    """Build ``(DQJLTaskClass, DQJLTask)`` on top of BenchMARL (imported here, lazily)."""
    try:
        from benchmarl.environments import Task, TaskClass
    except Exception as exc:  # ImportError, or a BenchMARL that fails against this TorchRL
        raise ImportError(
            "BenchMARL is needed for DQJLTask/DQJLTaskClass but cannot be imported "
            f"({type(exc).__name__}: {exc}). BenchMARL <= 1.5.2 requires torchrl<0.12 and this "
            "project pins torchrl 0.14.1; see dqjl_marl/integrations/benchmarl.py."
        ) from exc

    class DQJLTaskClass(TaskClass):
        """BenchMARL ``TaskClass`` for ``dqjl_v0`` (see the module docstring)."""

        def get_env_fun(
            self,
            num_envs: int,
            continuous_actions: bool,
            seed: int | None,
            device: Any,
        ) -> Callable[[], EnvBase]:
            # Not vectorised: BenchMARL wraps the env in a SerialEnv/ParallelEnv of num_envs.
            config = _checked(self.config)
            return lambda: make_env(config, seed=seed, device=device)

        def supports_continuous_actions(self) -> bool:
            return False

        def supports_discrete_actions(self) -> bool:
            return True

        def has_render(self, env: EnvBase) -> bool:
            # The env renders rgb_array frames, but the TorchRL wrapper does not forward
            # render(); BenchMARL would call it at every evaluation step.
            return False

        def max_steps(self, env: EnvBase) -> int:
            return max_steps(self.config)

        def group_map(self, env: EnvBase) -> dict[str, list[str]]:
            return env.group_map

        def observation_spec(self, env: EnvBase) -> Composite:
            return observation_spec(env)

        def action_mask_spec(self, env: EnvBase) -> Composite | None:
            return action_mask_spec(env)

        def info_spec(self, env: EnvBase) -> Composite | None:
            return info_spec(env)

        def state_spec(self, env: EnvBase) -> Composite | None:
            return state_spec(env)

        def action_spec(self, env: EnvBase) -> Composite:
            return action_spec(env)

        def get_env_transforms(self, env: EnvBase) -> list[Transform]:
            return env_transforms(env)

        @staticmethod
        def env_name() -> str:
            return ENV_NAME

    class DQJLTask(Task):
        """BenchMARL ``Task`` enum of the DQJL tasks (one: ``DQJL``)."""

        DQJL = None

        @staticmethod
        def associated_class() -> type:
            return DQJLTaskClass

        def get_from_yaml(self, path: str | None = None) -> TaskClass:
            """The task with the config at ``path`` (default: the shipped ``dqjl.yaml``)."""
            return self.get_task(config=load_task_config(path))

    # Module-level names for pickle (BenchMARL pickles the task into its experiment folder):
    # pickle finds them through this module's ``__getattr__``, which returns these objects.
    for cls in (DQJLTaskClass, DQJLTask):
        cls.__qualname__ = cls.__name__
        cls.__module__ = __name__
    return DQJLTaskClass, DQJLTask


def __getattr__(name: str) -> Any:
    """``DQJLTaskClass`` and ``DQJLTask`` are built (importing BenchMARL) on first access."""
    if name in ("DQJLTaskClass", "DQJLTask"):
        task_class, task = _benchmarl_classes()
        return task_class if name == "DQJLTaskClass" else task
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
