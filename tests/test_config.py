"""Strict config loading (dqjl_marl.config) and the scenario presets (docs/model.md §9)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from dqjl_marl import core
from dqjl_marl.config import (
    ConfigError,
    coerce,
    config_dir,
    from_mapping,
    override,
    parse_overrides,
    read_yaml,
    to_dict,
)
from dqjl_marl.core.params import preset_path

# Presets -----------------------------------------------------------------------------------


def test_all_presets_load():
    assert set(core.PRESETS) == {p.stem for p in (config_dir() / "scenarios").glob("*.yaml")}
    for name in core.PRESETS:
        p = core.load_preset(name)
        assert p.name == name
        assert p == core.make_params(name)


def test_paper_preset_values():
    p = core.make_params("paper")
    assert (p.road_length, p.dt, p.K, p.safety_gap) == (150.0, 0.2, 20, 0.2)
    assert (p.decel_noise_lane0, p.decel_noise_lane1) == (0.8, 0.5)
    assert (p.collision_reward, p.lane0_reward) == (-2000.0, -1.0)
    assert (p.initial_gap, p.reaction_mean) == (2.0, 2.3)
    assert (p.length_min, p.length_max) == (4.0, 5.5)
    assert (p.decel_mean, p.decel_std, p.decel_min, p.decel_max) == (3.5, 1.0, 1.0, 6.0)
    assert (p.n_min, p.n_max, p.speed_min, p.speed_max) == (4, 20, 2.0, 9.0)
    assert p.max_steps is None and p.terminate_on_collision
    assert p.car_following == "none" and not p.pullover_requires_gap
    assert (p.emv_max_speed, p.emv_length) == (10.0, 6.5)
    assert (p.emv_accel, p.emv_decel, p.emv_min_gap, p.emv_headway) == (2.5, 4.5, 2.0, 1.0)
    assert (p.idm_accel, p.idm_min_gap, p.idm_headway, p.idm_max_decel) == (1.5, 1.0, 1.0, 9.0)
    assert p.siren_range == 25.0
    assert p.n_actions == 21 and p.reaction_p == pytest.approx(0.2 / 2.3)


def test_other_presets_values():
    su = core.make_params("su2020ev_code")
    assert (su.road_length, su.dt, su.K) == (100.0, 0.25, 15)
    assert (su.decel_noise_lane0, su.decel_noise_lane1) == (0.5, 0.3)
    ma = core.make_params("multi_agent_dqjl_code")
    assert (ma.road_length, ma.dt, ma.K, ma.pullover_requires_gap) == (200.0, 0.5, 18, True)
    re = core.make_params("realistic")
    paper = core.make_params("paper")
    assert re.car_following == "idm" and re.pullover_requires_gap
    assert dataclasses.replace(re, name="paper", car_following="none",
                               pullover_requires_gap=False) == paper


def test_every_preset_key_is_commented():
    for name in core.PRESETS:
        for line in preset_path(name).read_text().splitlines():
            if line and not line.startswith(("#", " ")) and ":" in line:
                key = line.split(":")[0]
                if key not in ("name", "length_max", "decel_std", "decel_min", "decel_max",
                               "n_max", "speed_max"):  # continuation lines of a commented pair
                    assert "#" in line, f"{name}: {key} has no comment"


def test_unknown_preset():
    with pytest.raises(ConfigError, match=r"unknown scenario preset 'nope'.*paper"):
        core.make_params("nope")


def _write_preset(tmp_path: Path, **edit) -> Path:
    data = read_yaml(preset_path("paper"))
    for k, v in edit.items():
        if v is ...:
            data.pop(k)
        else:
            data[k] = v
    path = tmp_path / "custom.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_load_preset_from_path(tmp_path):
    path = _write_preset(tmp_path, road_length=120.0, name="custom")
    p = core.load_preset(str(path))
    assert p.road_length == 120.0 and p.name == "custom"
    assert core.load_params(path) == p


@pytest.mark.parametrize(
    "edit, match",
    [
        ({"bogus": 1}, "unknown config key.*bogus"),
        ({"dt": ...}, "missing config key.*dt"),
        ({"dt": "fast"}, "'dt'.*expected float"),
        ({"dt": float("nan")}, "'dt'.*NaN"),
        ({"dt": -0.1}, "'dt'.*> 0"),
        ({"dt": True}, "'dt'.*expected float"),
        ({"max_vehicles": 20.5}, "'max_vehicles'.*expected int"),
        ({"max_vehicles": 0}, "'max_vehicles'"),
        ({"max_vehicles": 65}, "'max_vehicles'"),
        ({"car_following": "krauss"}, "'car_following'"),
        ({"pullover_requires_gap": "yes"}, "'pullover_requires_gap'.*expected bool"),
        ({"max_steps": 0}, "'max_steps'"),
        ({"max_steps": 2.5}, "'max_steps'"),
        ({"n_max": 30}, "'n_max'"),
        ({"road_length": float("inf")}, "'road_length'"),
        ({"initial_gap": 0.1}, "'initial_gap'"),
        ({"reaction_mean": 0.1}, "'reaction_mean'"),
        ({"speed_min": 0.0}, "'speed_min'"),
        ({"siren_range": -1.0}, "'siren_range'"),
    ],
)
def test_strict_loading_errors_name_key_and_file(tmp_path, edit, match):
    path = _write_preset(tmp_path, **edit)
    with pytest.raises(ConfigError, match=match) as exc:
        core.load_preset(str(path))
    assert str(path) in str(exc.value)


def test_bad_yaml_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        read_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1,\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        read_yaml(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must hold a mapping"):
        read_yaml(lst)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert read_yaml(empty) == {}


def test_overrides_validated():
    p = core.make_params("paper", dt=0.1, car_following="idm", max_steps=5)
    assert (p.dt, p.car_following, p.max_steps) == (0.1, "idm", 5)
    assert core.make_params("paper", road_length=100).road_length == 100.0  # int -> float
    assert core.make_params(p) is p
    with pytest.raises(ConfigError, match="unknown config key 'bogus'"):
        core.make_params("paper", bogus=1)
    with pytest.raises(ConfigError, match="'dt'"):
        core.make_params("paper", dt="x")
    with pytest.raises(ConfigError, match="'dt'"):
        core.make_params("paper", dt=-1.0)
    with pytest.raises(ConfigError, match="NaN"):
        core.make_params("paper", siren_range=math.nan)
    with pytest.raises(ConfigError, match="'car_following'"):
        core.make_params("paper", car_following="IDM")
    with pytest.raises(ConfigError, match="no sub-keys"):
        core.make_params("paper", **{"dt.x": 1})


def test_params_frozen_and_t_max():
    p = core.make_params("paper")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.dt = 0.1  # type: ignore[misc]
    assert int(p.t_max(5.0)) == 150
    assert core.make_params("paper", max_steps=9).t_max([5.0, 2.0]).tolist() == [9, 9]
    assert hash(p) == hash(core.make_params("paper"))


def test_parse_overrides():
    got = parse_overrides(["dt=0.1", "car_following=idm", "max_steps=null", "lr=5e-4",
                           "flag=true", "xs=[1, 2]", "name=a=b", " spaced = 3"])
    assert got == {"dt": 0.1, "car_following": "idm", "max_steps": None, "lr": "5e-4",
                   "flag": True, "xs": [1, 2], "name": "a=b", "spaced": 3}
    # numeric text like 5e-4 is accepted where a float is expected
    assert core.make_params("paper", **{"dt": parse_overrides(["dt=2e-1"])["dt"]}).dt == 0.2
    for bad in ("dt", "=3", ""):
        with pytest.raises(ConfigError, match="key=value"):
            parse_overrides([bad])
    assert parse_overrides([]) == {}


# The generic loader ------------------------------------------------------------------------


@dataclass(frozen=True)
class Inner:
    lr: float
    steps: int


@dataclass(frozen=True)
class Outer:
    name: str
    sizes: tuple[int, ...]
    inner: Inner
    maybe: float | None


def test_from_mapping_nested_and_tuples():
    o = from_mapping(Outer, {"name": "a", "sizes": [1, 2], "inner": {"lr": 1, "steps": 3},
                             "maybe": None}, source="x.yaml")
    assert o == Outer("a", (1, 2), Inner(1.0, 3), None)
    assert to_dict(o) == {"name": "a", "sizes": [1, 2], "inner": {"lr": 1.0, "steps": 3},
                          "maybe": None}
    with pytest.raises(ConfigError, match=r"inner\.bogus.*x\.yaml"):
        from_mapping(Outer, {"name": "a", "sizes": [], "inner": {"lr": 1, "steps": 3,
                                                                  "bogus": 0}, "maybe": 1.0},
                     source="x.yaml")
    with pytest.raises(ConfigError, match=r"sizes\[1\]"):
        from_mapping(Outer, {"name": "a", "sizes": [1, "b"], "inner": {"lr": 1, "steps": 3},
                             "maybe": 1.0})
    with pytest.raises(ConfigError, match="'sizes'"):
        from_mapping(Outer, {"name": "a", "sizes": 3, "inner": {"lr": 1, "steps": 3},
                             "maybe": 1.0})
    with pytest.raises(ConfigError, match="'inner'"):
        from_mapping(Outer, {"name": "a", "sizes": [], "inner": 5, "maybe": 1.0})
    with pytest.raises(ConfigError, match="'name'"):
        from_mapping(Outer, {"name": 5, "sizes": [], "inner": {"lr": 1, "steps": 3},
                             "maybe": 1.0})
    o2 = override(o, {"inner.lr": 0.5, "maybe": 2})
    assert o2.inner.lr == 0.5 and o2.maybe == 2.0 and o2.inner.steps == 3
    with pytest.raises(ConfigError, match=r"inner\.steps"):
        override(o, {"inner.steps": "many"})


def test_coerce_rules():
    assert coerce(3, float, "k") == 3.0 and isinstance(coerce(3, float, "k"), float)
    assert coerce("1e-3", float, "k") == 1e-3
    for bad, tp in ((True, float), (True, int), (1.0, int), (1, bool), ("x", float), (1, str),
                    ("nan", float)):
        with pytest.raises(ConfigError, match="'k'"):
            coerce(bad, tp, "k")


def test_override_nested_unknown_key_named_in_full():
    o = from_mapping(Outer, {"name": "a", "sizes": [], "inner": {"lr": 1, "steps": 3},
                             "maybe": None})
    with pytest.raises(ConfigError, match=r"'inner\.bogus'"):
        override(o, {"inner.bogus": 1})
    with pytest.raises(ConfigError, match=r"'name' .*has no sub-keys"):
        override(o, {"name.x": 1})
