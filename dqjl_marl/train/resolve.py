"""The one "registry name or run folder -> Policy" of the package.

``dqjl simulate``, ``dqjl evaluate``, ``dqjl sumo`` and the SUMO study resolve their ``--policy``
here; the SUMO systems (:mod:`dqjl_marl.sumo.systems`) are handed the resulting object. Trained
runs are loaded by :func:`dqjl_marl.train.policy.load_policy`, imported only when a folder is
given (it imports torch).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dqjl_marl.config import ConfigError, parse_value
from dqjl_marl.policies.rules import Policy
from dqjl_marl.train.registry import CHECKPOINTS


def parse_policy_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``"planner:n_samples=4,horizon=20"`` -> ``("planner", {"n_samples": 4, "horizon": 20})``.

    A run directory (an existing folder) is returned as ``(path, {})``.
    """
    if Path(spec).is_dir():
        return spec, {}
    name, _, rest = spec.partition(":")
    kwargs: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise ConfigError(
                f"policy option {item!r} in {spec!r} must look like key=value"
                " (e.g. planner:n_samples=8,horizon=40)"
            )
        kwargs[key.strip()] = parse_value(val)
    return name, kwargs


def _unknown(name: str) -> ConfigError:
    from dqjl_marl.policies import REGISTRY

    return ConfigError(f"unknown policy {name!r}; available: {', '.join(sorted(REGISTRY))}, or "
                       "a trained run directory")


def run_spec(spec: str) -> tuple[str, str | None] | None:
    """``(folder, checkpoint)`` of a spec that names a trained run: ``RUN`` -> ``(RUN, None)``
    (the caller's default, ``best``), ``RUN:checkpoint=last`` -> ``(RUN, "last")``; ``None``
    when ``spec`` names a registry policy (which wins over a folder of the same name) or no
    existing folder (a typo).

    Raises:
        ConfigError: a run folder with an option other than ``checkpoint``, or a checkpoint
            other than ``best`` / ``last``.
    """
    from dqjl_marl.policies import REGISTRY

    if spec in REGISTRY:  # a registry name wins over a folder of the same name
        return None
    if Path(spec).is_dir():
        return spec, None
    name, kwargs = parse_policy_spec(spec)
    if name in REGISTRY or not Path(name).is_dir():
        return None
    extra = sorted(set(kwargs) - {"checkpoint"})
    if extra:
        raise ConfigError(f"policy option {extra[0]!r} in {spec!r}: a trained run folder takes "
                          f"only checkpoint={'|'.join(CHECKPOINTS)}")
    checkpoint = kwargs.get("checkpoint")
    if checkpoint is not None and str(checkpoint) not in CHECKPOINTS:
        raise ConfigError(f"checkpoint {checkpoint!r} in {spec!r} is invalid; valid: "
                          f"{', '.join(CHECKPOINTS)}")
    return name, None if checkpoint is None else str(checkpoint)


def check_policy_spec(spec: str) -> None:
    """Raise :func:`resolve_policy`'s error for a ``spec`` that is neither a registry name nor
    a folder (or a folder with bad options), loading nothing (for callers that resolve it
    later, e.g. in worker processes, so that a typo stops them before they write anything)."""
    from dqjl_marl.policies import REGISTRY

    if str(spec) in REGISTRY or run_spec(str(spec)) is not None:
        return
    name = parse_policy_spec(str(spec))[0]
    if name not in REGISTRY:
        raise _unknown(name)


def resolve_policy(spec: str | Path | Policy, shield: str | None = None,
                   checkpoint: str = "best") -> Policy:
    """The one "registry name or run folder -> Policy" of the package.

    ``spec``: a :class:`~dqjl_marl.policies.Policy` (returned as is), a registry name with
    optional ``:key=value,...`` options (``planner:n_samples=8``), or a folder written by
    ``dqjl train`` (:func:`load_policy`, checkpoint ``checkpoint``, or the one the spec names:
    ``RUN:checkpoint=last``). Wrapped in a shield
    (``rule``, ``rollout:0.05``) when ``shield`` is given. ``dqjl simulate``, ``dqjl evaluate``
    and the SUMO study resolve their ``--policy`` here; the SUMO systems are handed the result.

    Raises:
        ConfigError: an unknown name that is not a run folder either, or bad options.
    """
    from dqjl_marl.policies import REGISTRY, make_policy, make_shield

    if isinstance(spec, Policy):
        policy = spec
    elif str(spec) in REGISTRY:  # a registry name wins over a folder of the same name
        policy = make_policy(str(spec))
    elif (run := run_spec(str(spec))) is not None:
        name, chosen = run
        checkpoint = chosen or checkpoint
        try:
            from dqjl_marl.train.policy import load_policy  # torch, when a run is loaded
        except ImportError as exc:
            raise ConfigError(
                f"policy {name!r} is a folder, but loading trained-run policies needs the "
                f"training module dqjl_marl.train.policy, which cannot be imported ({exc})"
            ) from None
        policy = load_policy(name) if checkpoint == "best" else load_policy(name, checkpoint)
    else:
        name, kwargs = parse_policy_spec(str(spec))
        if name not in REGISTRY:
            raise _unknown(name)
        try:
            policy = make_policy(name, **kwargs)
        except TypeError as exc:
            raise ConfigError(f"bad options for policy {name!r} in {spec!r}: {exc}") from None
    if shield:
        policy = make_shield(policy, shield)
    return policy
