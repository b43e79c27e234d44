"""The BenchMARL task for dqjl_v0 (dqjl_marl/integrations/benchmarl.py).

The framework-free parts (config, env, specs, transforms) always run. The Experiment test runs
BenchMARL's MAPPO for one tiny iteration when BenchMARL can be imported; no BenchMARL release
(<= 1.5.2, torchrl<0.12) imports against this project's TorchRL 0.14.1, so there it skips.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from dqjl_marl.config import ConfigError
from dqjl_marl.integrations import benchmarl as bm

K = 20  # slots of the paper preset


def _benchmarl_or_skip():
    try:
        import benchmarl
        from benchmarl.experiment import Experiment  # noqa: F401
    except Exception as exc:  # ImportError, or a BenchMARL that breaks on this TorchRL
        import torchrl

        pytest.skip(
            f"BenchMARL cannot be imported with torchrl {torchrl.__version__} "
            f"({type(exc).__name__}: {exc}); BenchMARL <= 1.5.2 requires torchrl<0.12"
        )
    return benchmarl


def test_shipped_task_config_loads_and_rejects_bad_keys():
    cfg = bm.load_task_config()
    assert cfg == {
        "preset": "paper",
        "observation": "local",
        "reward": "team",
        "max_yields_per_step": None,
        "max_cycles": None,
        "overrides": {},
    }
    with pytest.raises(ConfigError, match=r"unknown config key.*colour"):
        bm.load_task_config(colour="red")
    with pytest.raises(ConfigError, match="observation"):
        bm.load_task_config(observation="pixels")
    with pytest.raises(ConfigError, match="max_cycles"):
        bm.load_task_config(max_cycles=0)
    with pytest.raises(ConfigError, match="overrides"):
        bm.load_task_config(overrides={"no_such_param": 1})


def test_make_env_specs_and_transforms():
    env = bm.make_env(bm.load_task_config(max_cycles=10), seed=0)
    check_env_specs(env, seed=0)
    assert env.group_map == {bm.GROUP: [f"vehicle_{i}" for i in range(K)]}
    assert set(bm.observation_spec(env)[bm.GROUP].keys()) == {"observation"}
    assert "state" not in bm.observation_spec(env).keys()
    assert bm.action_mask_spec(env)[bm.GROUP, "action_mask"].shape == (K, 2)
    assert bm.state_spec(env)["state"].shape == (K, 6)
    assert bm.info_spec(env)[bm.GROUP, "info"].shape == (K,)
    assert bm.action_spec(env)[bm.GROUP, "action"].shape == (K,)
    # BenchMARL's MLP critics need a flat state: the task's transform gives 6K features
    tenv = TransformedEnv(env, *bm.env_transforms(env))
    assert tenv.observation_spec["state"].shape == (6 * K,)
    td = tenv.rollout(12, break_when_any_done=True)
    assert td["next", "state"].shape[-1] == 6 * K
    assert td.shape[0] <= 10  # max_cycles truncates


def test_max_steps():
    assert bm.max_steps(bm.load_task_config(max_cycles=7)) == 7
    # paper preset: ceil(L / (v_min dt)) at the slowest training speed
    from dqjl_marl import core

    p = core.make_params("paper")
    assert bm.max_steps(bm.load_task_config()) == int(p.t_max(p.speed_min))


def test_task_classes_need_benchmarl():
    try:
        import benchmarl.environments  # noqa: F401
    except Exception:
        with pytest.raises(ImportError, match="torchrl"):
            bm.DQJLTask  # noqa: B018
    else:
        assert bm.DQJLTask.DQJL.get_from_yaml().config == bm.load_task_config()


@pytest.mark.benchmarl
def test_benchmarl_experiment_one_iteration(tmp_path):
    _benchmarl_or_skip()
    from benchmarl.algorithms import MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models import MlpConfig

    torch.set_num_threads(1)
    cfg = ExperimentConfig.get_from_yaml()
    cfg.loggers = []
    cfg.render = False
    cfg.create_json = False
    cfg.checkpoint_at_end = False
    cfg.max_n_frames = None
    cfg.max_n_iters = 1
    cfg.on_policy_collected_frames_per_batch = 40
    cfg.on_policy_n_envs_per_worker = 2
    cfg.on_policy_minibatch_size = 20
    cfg.on_policy_n_minibatch_iters = 1
    cfg.evaluation_episodes = 1
    cfg.evaluation_interval = 40
    cfg.save_folder = str(tmp_path)
    task = bm.DQJLTask.DQJL.get_from_yaml()
    task.config["max_cycles"] = 20
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        experiment = Experiment(
            task=task,
            algorithm_config=MappoConfig.get_from_yaml(),
            model_config=MlpConfig.get_from_yaml(),
            critic_model_config=MlpConfig.get_from_yaml(),
            seed=0,
            config=cfg,
        )
        experiment.run()
    assert experiment.n_iters_performed == 1
    assert experiment.total_frames == 40
