"""Strict YAML/dict -> frozen dataclass loading.

Every config in the project (scenario presets, training recipes, suites) is a frozen dataclass.
This module turns a mapping into such a dataclass and refuses anything it does not understand:
unknown keys, missing keys and values of the wrong type are errors that name the key, the value,
what is valid and the file they came from. It imports only the standard library and PyYAML so
that :mod:`dqjl_marl.core` can use it and stay free of heavy dependencies.

Typer/pydantic could validate too; a 100-line loader keeps ``core`` dependency-free and gives the
exact messages the project wants.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config value, key or file is invalid. The message says which and what is valid."""


def _where(source: str | None) -> str:
    return f" (in {source})" if source else ""


def field_checker(obj: Any, kind: str = "config key"):
    """``need(cond, field, valid)`` for a dataclass's ``__post_init__``: raises a ConfigError
    naming the field, its value and what is valid when ``cond`` is false."""

    def need(cond: bool, field: str, valid: str) -> None:
        if not cond:
            raise ConfigError(
                f"{kind} {field!r} = {getattr(obj, field)!r} is invalid; valid: {valid}"
            )

    return need


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a mapping with the same key twice (PyYAML keeps the last
    one silently)."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False):
    seen: dict[Any, Any] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # ``<<: *base``: its keys may be overridden
            continue
        key = loader.construct_object(key_node, deep=True)
        try:
            dup = key in seen
        except TypeError:  # an unhashable key: the base constructor reports it
            break
        if dup:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping", node.start_mark,
                f"found duplicate key {key!r} (first at line {seen[key].line + 1}); "
                "each key may appear once", key_node.start_mark,
            )
        seen[key] = key_node.start_mark
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_StrictLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping
)


def load_yaml(text: str) -> Any:
    """``yaml.safe_load`` that refuses duplicate mapping keys (a ``yaml.YAMLError``)."""
    return yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass: safe


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping from ``path``; a missing file, a duplicate key or a non-mapping is a
    ConfigError."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = load_yaml(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {path} is not valid YAML: {exc}") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping, got {type(data).__name__}")
    return data


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if origin in (tuple, list):
        return f"list of {_type_name(get_args(tp)[0])}"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _is_numpy_number(value: Any) -> bool:
    """A numpy integer or float scalar (without importing numpy: ``core`` stays light)."""
    return (
        type(value).__module__ == "numpy"
        and getattr(value, "ndim", None) == 0
        and getattr(getattr(value, "dtype", None), "kind", "") in "iuf"
        and hasattr(value, "item")
    )


def coerce(value: Any, tp: Any, key: str, source: str | None = None) -> Any:
    """Check ``value`` against the annotation ``tp`` and return it in canonical form.

    ints are accepted where floats are expected; numpy integer and float scalars as Python
    numbers; bools are never accepted as numbers; NaN and infinite floats are refused; lists
    become tuples (dataclasses stay hashable and frozen).
    """
    if _is_numpy_number(value):
        value = value.item()  # np.float32(5) -> 5.0, np.int64(3) -> 3
    origin = get_origin(tp)
    bad = ConfigError(
        f"config key {key!r}{_where(source)}: got {value!r} ({type(value).__name__}), "
        f"expected {_type_name(tp)}"
    )
    if tp is Any:
        return value
    if origin is Literal:
        if value in get_args(tp) and not isinstance(value, bool):
            return value
        raise bad
    if origin in (typing.Union, types.UnionType):
        for arg in get_args(tp):
            try:
                return coerce(value, arg, key, source)
            except ConfigError:
                continue
        raise bad
    if tp is type(None):
        if value is None:
            return None
        raise bad
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise bad
        (inner, *_rest) = get_args(tp)
        return tuple(coerce(v, inner, f"{key}[{i}]", source) for i, v in enumerate(value))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise bad
        return from_mapping(tp, value, source, prefix=f"{key}.")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return int(value)
        raise bad
    if tp is float:
        if isinstance(value, str):
            # PyYAML reads ``5e-4`` (no dot) as a string; accept numeric text for float fields.
            try:
                value = float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, int | float) and not isinstance(value, bool):
            fv = float(value)
            if not math.isfinite(fv):
                raise ConfigError(
                    f"config key {key!r}{_where(source)}: got {value!r}; NaN and infinite "
                    "values are not allowed (valid: a finite number)"
                )
            return fv
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        raise bad
    if isinstance(tp, type) and isinstance(value, tp):
        return value
    raise bad


def ignored_keys(cls: type) -> frozenset[str]:
    """The keys a schema accepts and ignores: its ``IGNORED_KEYS`` class attribute (none unless
    it has one). A schema that was split keeps loading the files written before the split (a
    run folder's ``config.yaml``, a checkpoint's config) this way; the keys have no effect."""
    return frozenset(getattr(cls, "IGNORED_KEYS", ()))


def from_mapping(
    cls: type[T], data: Mapping[str, Any], source: str | None = None, prefix: str = ""
) -> T:
    """Build dataclass ``cls`` from ``data``: every field required, no unknown keys.

    Keys in ``cls.IGNORED_KEYS`` (a schema's keys of an older version that no longer have an
    effect, see :func:`ignored_keys`) are accepted and dropped."""
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    ignored = ignored_keys(cls)
    data = {k: v for k, v in data.items() if k not in ignored}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown config key(s) {', '.join(prefix + u for u in unknown)}{_where(source)}; "
            f"valid keys: {', '.join(names)}"
        )
    missing = [n for n in names if n not in data]
    if missing:
        raise ConfigError(
            f"missing config key(s) {', '.join(prefix + m for m in missing)}{_where(source)}"
        )
    kwargs = {n: coerce(data[n], hints[n], prefix + n, source) for n in names}
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        if source and source not in str(exc):
            raise ConfigError(f"{exc}{_where(source)}") from exc
        raise


def override(
    obj: T, updates: Mapping[str, Any], source: str = "overrides", prefix: str = ""
) -> T:
    """Return ``obj`` (a dataclass) with ``updates`` applied, validated like a file.

    Dotted keys (``optim.lr``) reach into nested dataclasses; errors name the full dotted key.
    Keys the schema ignores (:func:`ignored_keys`) are dropped.
    """
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj) if f.init]
    ignored = ignored_keys(type(obj))
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in updates.items():
        head, _, tail = key.partition(".")
        if head in ignored:
            continue
        if head not in names:
            raise ConfigError(
                f"unknown config key {prefix + key!r} ({source}); valid keys: {', '.join(names)}"
            )
        if tail:
            nested.setdefault(head, {})[tail] = value
        else:
            flat[head] = coerce(value, hints[head], prefix + key, source)
    for head, sub in nested.items():
        inner = flat.get(head, getattr(obj, head))
        if not dataclasses.is_dataclass(inner):
            raise ConfigError(f"config key {prefix + head!r} ({source}) has no sub-keys")
        flat[head] = override(inner, dict(sub), source, prefix=f"{prefix}{head}.")
    return dataclasses.replace(obj, **flat)


def to_dict(obj: Any) -> Any:
    """A dataclass as plain YAML-safe data (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    return obj


def parse_value(text: str) -> Any:
    """Parse a ``key=value`` command-line value with YAML rules (``1e-3``, ``true``, ``[1, 2]``)."""
    try:
        return load_yaml(text)
    except yaml.YAMLError:
        return text


def parse_overrides(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["a=1", "b.c=x"]`` -> ``{"a": 1, "b.c": "x"}``; a malformed item is a ConfigError."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r} must look like key=value")
        out[key.strip()] = parse_value(value)
    return out


def config_dir() -> Path:
    """The directory that holds the shipped configs (``scenarios/``, ``train/``, ``suites/``)."""
    return Path(__file__).resolve().parent / "configs"


def shipped_path(folder: str, name_or_path: str | Path, what: str,
                 or_path: bool = True) -> Path:
    """A config file by its shipped name, ``configs/<folder>/<name>.yaml``, or, for a text
    that ends in ``.yaml``/``.yml`` or holds a ``/``, that path as is. An unknown name is a
    ConfigError naming ``what`` and listing the shipped names (``(or a YAML path)`` after them
    with ``or_path``). The one resolver of suites, training recipes and reproduce profiles."""
    text = str(name_or_path)
    if text.endswith((".yaml", ".yml")) or "/" in text:
        return Path(text)
    path = config_dir() / folder / f"{text}.yaml"
    if not path.is_file():
        avail = sorted(p.stem for p in (config_dir() / folder).glob("*.yaml"))
        raise ConfigError(f"unknown {what} {text!r}; available: {', '.join(avail)}"
                          + (" (or a YAML path)" if or_path else ""))
    return path

