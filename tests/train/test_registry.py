"""The algorithm registry: every registered algorithm trains, resumes and loads as a policy
through it (tiny budgets); recipes carry exactly their schema's keys; runs written when one
schema covered the five multi-agent learners still load and resume."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from dqjl_marl import core
from dqjl_marl.config import ConfigError, config_dir, read_yaml, to_dict
from dqjl_marl.train import checkpoint as ckpt
from dqjl_marl.train import registry
from dqjl_marl.train.marl_config import ALL_KEYS, SCHEMAS

#: Tiny settings; each algorithm takes the keys its schema has.
TINY = {
    "episodes": 2, "eval_episodes": 2, "checkpoint_every": 1, "progress": False,
    "num_envs": 4, "buffer_size": 512, "batch_size": 8, "learning_starts": 16,
    "eps_steps": 200, "loss_log_every": 5, "train_every": 2, "episodes_per_batch": 1,
    "ppo_epochs": 1, "minibatch_size": 64, "demo_transitions": 40, "pretrain_updates": 2,
    "embed_dim": 8, "val_episodes": 2,
}


def _keys(schema: type) -> set[str]:
    return {f.name for f in dataclasses.fields(schema)}


def _tiny(alg: registry.Algorithm, **kw):
    keys = _keys(alg.schema)
    return registry.load_config(alg.recipe, {k: v for k, v in {**TINY, **kw}.items()
                                             if k in keys})


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """One finished tiny run per registered algorithm: 2 episodes, then resumed to 3."""
    base = tmp_path_factory.mktemp("registry")
    out = {}
    for name, alg in registry.ALGORITHMS.items():
        run = base / name
        first = registry.train(_tiny(alg, out_dir=str(base)), run)["summary"]
        assert first["complete"] and first["episodes"] >= 2
        out[name] = run
    return out


def test_every_shipped_recipe_names_a_registered_algorithm_and_has_exactly_its_keys():
    names = set()
    for path in sorted((config_dir() / "train").glob("*.yaml")):
        data = read_yaml(path)
        alg = registry.algorithm_of(data, str(path))
        names.add(alg.name)
        assert set(data) == _keys(alg.schema), path.name  # no key of another algorithm
        assert type(registry.load_config(path)) is alg.schema
    assert names == set(registry.ALGORITHMS)
    for alg in registry.ALGORITHMS.values():
        assert registry.recipe_path(alg.recipe).is_file()
        assert registry.get(alg.name) is alg


@pytest.mark.parametrize("name", list(registry.ALGORITHMS))
def test_every_algorithm_trains_resumes_and_loads_as_a_policy(runs, name):
    alg, run = registry.ALGORITHMS[name], runs[name]
    cfg = registry.load_run_config(run)
    assert type(cfg) is alg.schema and cfg.episodes == 2
    assert registry.trainer_module(to_dict(cfg)) is alg.module
    out = registry.resume(run, {"episodes": 3})
    assert out["summary"]["complete"] and out["summary"]["episodes"] >= 3
    assert registry.load_run_config(run).episodes == 3
    params = core.make_params(cfg.scenario)
    state = core.sample(params, core.keys_from_generator(np.random.default_rng(0), 3))
    for checkpoint in ("best", "last"):
        pol = registry.load_policy(run, checkpoint)
        assert pol.name.endswith(f"@{run.name}")
        instr = pol(state, params)
        assert instr.shape == (3, params.K) and instr.dtype == bool
    with pytest.raises(ValueError, match="checkpoint"):
        registry.load_policy(run, "middle")


def test_unknown_algorithm_names_the_key():
    with pytest.raises(ConfigError, match=r"'learner' = 'rainbow'.*valid: iql, vdn"):
        registry.algorithm_of({"learner": "rainbow"})
    with pytest.raises(ConfigError, match="'variant' = 'iql'"):
        registry.algorithm_of({"variant": "iql"})
    with pytest.raises(ConfigError, match="no algorithm"):
        registry.algorithm_of({"seed": 0})
    with pytest.raises(ConfigError, match=r"'learner'.*'vdn'.*expected 'qmix'"):
        registry.load_config("marl_qmix", {"learner": "vdn"})


def _old_mapping(learner: str) -> dict:
    """A recipe of ``learner`` as written when one schema covered the five learners: its keys
    and those of the other family (values from the other shipped recipes)."""
    data: dict = {}
    for other in ("iql", "qmix", "mappo"):
        data.update(read_yaml(registry.recipe_path(f"marl_{other}")))
    data.update(read_yaml(registry.recipe_path(f"marl_{learner}")))
    assert set(data) == ALL_KEYS
    return data


@pytest.mark.parametrize("learner", list(SCHEMAS))
def test_old_recipes_and_overrides_of_other_learners_keys_load_and_do_nothing(tmp_path,
                                                                              learner):
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump(_old_mapping(learner)))
    new = registry.load_config(f"marl_{learner}")
    assert registry.load_config(path) == new
    other = "buffer_size" if learner in ("mappo", "ippo") else "ppo_epochs"
    assert registry.load_config(f"marl_{learner}", {other: 3}) == new
    with pytest.raises(ConfigError, match="update_impl"):  # not a multi-agent key
        registry.load_config(f"marl_{learner}", {"update_impl": "fast"})


@pytest.mark.parametrize("name", ["iql", "mappo"])
def test_old_multi_agent_run_folders_load_resume_and_give_their_policy(runs, tmp_path, name):
    """A run folder whose config.yaml and checkpoints carry the keys of every learner."""
    run = tmp_path / "old"
    shutil.copytree(runs[name], run)
    cfg = registry.load_run_config(run)
    old = {**_old_mapping(name), **to_dict(cfg)}
    (run / "config.yaml").write_text(yaml.safe_dump(old, sort_keys=False))
    for p in (run / "checkpoints").glob("*.pt"):
        data = ckpt.load(p, ckpt.MARL_FORMAT)
        data["config"] = {**old, **data["config"]}
        ckpt.save(p, data, ckpt.MARL_FORMAT)
    assert registry.load_run_config(run) == cfg
    assert registry.load_policy(run).name == f"{name}@old"
    done = cfg.episodes
    out = registry.resume(run, {"episodes": done + 1})
    assert out["summary"]["episodes"] >= done + 1
    assert set(read_yaml(run / "config.yaml")) == _keys(type(cfg))  # rewritten as the schema


def test_loading_a_dqn_or_multi_agent_recipe_imports_no_torch():
    import subprocess
    import sys

    code = ("import sys; from dqjl_marl.train.config import load_config; "
            "[load_config(r) for r in ('paper_ddqn', 'marl_qmix', 'marl_mappo')]; "
            "assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
