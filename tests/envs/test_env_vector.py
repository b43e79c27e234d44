"""gymnasium.make_vec("dqjl/Central-v0", vectorization_mode="vector_entry_point"): the batched
CentralVectorEnv gives the same episodes as a SyncVectorEnv of single envs, passes Gymnasium
1.4's vector-env checks (metadata, spaces, wrappers) and batches the action masks."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from _envs_util import same
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import dqjl_marl.envs
from dqjl_marl.envs.vector import CentralVectorEnv

ID = dqjl_marl.envs.CENTRAL_ID


def _vec(n: int, **kw) -> CentralVectorEnv:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # make_vec warns on missing autoreset metadata
        return gym.make_vec(ID, num_envs=n, vectorization_mode="vector_entry_point", **kw)


def _masked(rng: np.random.Generator, mask: np.ndarray, p_any: float = 0.1) -> np.ndarray:
    """One random valid action per row; with probability ``p_any`` any action (masked no-op)."""
    a = (rng.random(mask.shape) * mask).argmax(1)
    wild = rng.random(len(a)) < p_any
    return np.where(wild, rng.integers(0, mask.shape[1], len(a)), a)


def test_make_vec_gives_the_batched_vector_env():
    env = _vec(4)
    assert isinstance(env, CentralVectorEnv) and isinstance(env, VectorEnv)
    assert env.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
    assert env.observation_space == batch_space(env.single_observation_space, 4)
    assert env.action_space == batch_space(env.single_action_space, 4)
    obs, info = env.reset(seed=0)
    assert obs in env.observation_space and info["action_mask"].shape == (4, 21)
    np.testing.assert_array_equal(env.action_masks(), info["action_mask"])
    # Gymnasium's vector wrappers accept it (they check the autoreset mode)
    wrapped = gym.wrappers.vector.DictInfoToList(
        gym.wrappers.vector.RecordEpisodeStatistics(env))
    wrapped.reset(seed=0)
    _, _, _, _, infos = wrapped.step(wrapped.action_space.sample())
    assert isinstance(infos, list) and len(infos) == 4 and "action_mask" in infos[0]


@pytest.mark.parametrize(
    ("kw", "options"),
    [({}, None), ({"rho": 0.5}, {"n": 12, "v_b": 5.0}), ({"max_steps": 12}, None)],
)
def test_same_episodes_as_n_single_envs(kw, options):
    n = 5
    venv = _vec(n, **kw)
    senv = gym.make_vec(ID, num_envs=n, vectorization_mode="sync", **kw)
    out_v, out_s = venv.reset(seed=3, options=options), senv.reset(seed=3, options=options)
    assert data_equivalence(out_v[0], out_s[0], exact=True) and same(out_v[1], out_s[1])
    rng = np.random.default_rng(0)
    info, ends = out_v[1], 0
    for _t in range(300):
        a = _masked(rng, info["action_mask"])
        rv, rs = venv.step(a), senv.step(a)
        for x, y in zip(rv[:4], rs[:4], strict=True):
            assert data_equivalence(x, y, exact=True)
        assert same(rv[4], rs[4])  # infos, incl. metrics at episode ends (NaN-aware)
        info = rv[4]
        ends += int((rv[2] | rv[3]).sum())
    assert ends >= n  # autoresets happened along the way
    # a partial reset through options["reset_mask"] (Gymnasium 1.x), seeded per row
    mask = np.array([True, False, True, False, False])
    rv = venv.reset(seed=[11, None, 12, None, None], options={"reset_mask": mask})
    rs = senv.reset(seed=[11, None, 12, None, None], options={"reset_mask": mask.copy()})
    assert data_equivalence(rv[0], rs[0], exact=True) and same(rv[1], rs[1])


def test_masked_actions_are_no_ops_and_bad_actions_raise():
    env = _vec(2)
    _, info = env.reset(seed=0)
    K = env.K
    bad = np.flatnonzero(~info["action_mask"][0])  # a padding slot of row 0
    a = np.array([bad[0], K])
    _, _, _, _, info2 = env.step(a)
    assert info2["invalid_action"].tolist() == [True, False]
    with pytest.raises(ValueError, match="out of range"):
        env.step(np.array([K + 1, 0]))
    with pytest.raises(ValueError, match="2 integers"):
        env.step(np.array([0.5, 0.0]))
